"""Shared vocabulary of the chip register maps: one register write of an initialisation sequence."""

from __future__ import annotations

from typing import NamedTuple


class RegWrite(NamedTuple):
    """One register write of an initialisation sequence, with the datasheet reason.

    :param reg: register address.
    :param value: byte written (0..255).
    :param reason: why, with the datasheet section or driver it comes from.
    :param delay_s: seconds to wait after the write before the next bus access.
    """

    reg: int
    value: int
    reason: str
    delay_s: float = 0.0


def to_pairs(seq: list[RegWrite]) -> list[tuple[int, int]]:
    """``[(reg, value), ...]`` of a sequence, for comparisons with what a device received."""
    return [(w.reg, w.value) for w in seq]
