"""A register-level HMC5883L: modes, output rate, RDY/LOCK, X,Z,Y big-endian data, -4096 overflow."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from drivers.chips import hmc5883l as h
from drivers.fakes.bus import FakeI2CDevice, as_source

#: a plausible mid-latitude field in the chip's axes, microtesla
DEFAULT_FIELD_UT = (20.0, 5.0, -42.0)
_DATA = range(h.DATA_X_H, h.DATA_X_H + 6)


class FakeHMC5883L(FakeI2CDevice):
    """An HMC5883L on the fake bus.

    Power-on state: CRA 0x10, CRB 0x20, MODE 0x01 (single measurement, no measurement taken until
    MODE is written). Continuous mode measures at the DO rate (first result after 2/f_DO); single
    mode measures once after 6 ms and goes idle (MODE reads 0x03). The first measurement after a CRB
    change still uses the previous gain (datasheet p.13). Once a data register is read, new results
    are held (LOCK) until all six are read; RDY clears when data is read.

    :param source: the field, a callable ``source(t)`` or an iterable of samples, each X, Y, Z in
        microtesla (``units="si"``) or counts (``units="counts"``).
    :param identity: the three bytes at 0x0A..0x0C ("H43" for the genuine part).
    :ivar measurements: how many measurements were taken.
    """

    def __init__(self, address: int = h.ADDRESS, *, source: Callable[[float], Any] | Iterable | None = None,
                 units: str = "si", identity: bytes = h.IDENTITY,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(address, clock)
        if units not in ("si", "counts"):
            raise ValueError(f"units must be 'si' or 'counts', got {units!r}")
        if len(identity) != 3:
            raise ValueError(f"identity must be 3 bytes, got {identity!r}")
        self.units = units
        self.identity = bytes(identity)
        self.source = as_source(source, DEFAULT_FIELD_UT if units == "si" else (0, 0, 0))
        self.measurements = 0
        self._overflow_pending = 0
        for reg, value in h.RESET_VALUES.items():
            self.regs[reg] = value
        self.regs[h.ID_A:h.ID_A + 3] = self.identity
        self._gain_in_effect = (self.regs[h.CRB] >> h.GN_SHIFT) & 7
        self._next_t: float | None = None
        self._single_pending = False
        self._locked = False
        self._pending: bytes | None = None
        self._data_read: set[int] = set()

    def inject_overflow(self, count: int = 1) -> None:
        """Make the next ``count`` measurements read -4096 on every axis."""
        self._overflow_pending += count

    @property
    def rate_hz(self) -> float | None:
        return h.DATA_RATE_HZ.get((self.regs[h.CRA] >> h.DO_SHIFT) & 7)

    def update(self) -> None:
        if self._next_t is None:
            return
        now = self.clock()
        if self._single_pending:
            if self._next_t <= now:
                self._measure(self._next_t)
                self._single_pending = False
                self._next_t = None
                self.regs[h.MODE] = (self.regs[h.MODE] & ~h.MD_MASK) | 0x03  # idle
            return
        rate = self.rate_hz
        if rate is None:
            return
        period = 1.0 / rate
        if self._next_t <= now:
            due = int((now - self._next_t) // period) + 1
            if due > 2:  # only the last results are observable
                self.measurements += due - 2
                self._next_t += (due - 2) * period
        while self._next_t <= now:
            self._measure(self._next_t)
            self._next_t += period

    def _measure(self, t: float) -> None:
        self.measurements += 1
        gain = self._gain_in_effect
        self._gain_in_effect = (self.regs[h.CRB] >> h.GN_SHIFT) & 7
        sample = np.asarray(self.source(t), dtype=float).reshape(3)
        if self.units == "si":
            counts = [round(v / h.UT_PER_GAUSS * h.GAIN_LSB_PER_GAUSS[gain]) if math.isfinite(v) else h.OVERFLOW
                      for v in sample]
        else:
            counts = [int(v) for v in sample]
        counts = [c if h.OUTPUT_MIN <= c <= h.OUTPUT_MAX else h.OVERFLOW for c in counts]
        if self._overflow_pending > 0:
            self._overflow_pending -= 1
            counts = [h.OVERFLOW] * 3
        x, y, z = counts
        raw = struct.pack(">3h", x, z, y)
        if self._locked:
            self._pending = raw
            return
        self.regs[h.DATA_X_H:h.DATA_X_H + 6] = raw
        self.regs[h.STATUS] |= h.STATUS_RDY

    def next_register(self, reg: int) -> int:
        # the pointer wraps from the last data register to X_H, and from ID C to CRA
        if reg == h.DATA_X_H + 5:
            return h.DATA_X_H
        if reg == h.ID_A + 2:
            return h.CRA
        return (reg + 1) & 0xFF

    def read_register(self, reg: int) -> int:
        if reg == h.STATUS:
            return (self.regs[h.STATUS] & h.STATUS_RDY) | (h.STATUS_LOCK if self._locked else 0)
        return self.regs[reg]

    def after_read(self, first: int, regs_read: list[int]) -> None:
        touched = [r for r in regs_read if r in _DATA]
        if not touched:
            return
        self.regs[h.STATUS] &= ~h.STATUS_RDY
        self._data_read.update(touched)
        if len(self._data_read) == 6:
            self._data_read.clear()
            self._locked = False
            if self._pending is not None:
                self.regs[h.DATA_X_H:h.DATA_X_H + 6] = self._pending
                self.regs[h.STATUS] |= h.STATUS_RDY
                self._pending = None
        else:
            self._locked = True

    def write_register(self, reg: int, value: int) -> None:
        if reg not in (h.CRA, h.CRB, h.MODE):
            return  # data, status and identification registers are read-only
        self.regs[reg] = value
        if reg == h.MODE:
            md = value & h.MD_MASK
            now = self.clock()
            self._single_pending = md == h.MD_SINGLE
            if md == h.MD_CONTINUOUS:
                rate = self.rate_hz or 15.0
                self._next_t = now + 2.0 / rate
            elif md == h.MD_SINGLE:
                self._next_t = now + h.SINGLE_MEASUREMENT_S
            else:
                self._next_t = None
