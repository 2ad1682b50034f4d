"""The interface every wire-format decoder implements, and its counters."""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass

from drivers.sample import Sample


@dataclass
class DecoderStats:
    """Counters of one decoder (all monotonically increasing; :meth:`StreamDecoder.reset` keeps them).

    :param bytes_in: bytes fed.
    :param frames: samples emitted.
    :param crc_errors: candidate frames whose CRC or checksum failed.
    :param resyncs: times a valid frame was found after bytes had to be discarded.
    :param bytes_discarded: bytes dropped as garbage (no valid frame contained them).
    :param seq_gaps: sequence-counter discontinuities (forward jumps and restarts).
    :param lost_frames: frames missing according to forward sequence jumps.
    :param duplicates: frames repeating the previous sequence number (dropped).
    :param overflow: buffer-bound overflows (bytes dropped because no frame or line end came in time).
    :param bad_frames: well-formed but unusable units (wrong length for the type, wrong field count).
    :param other: units skipped on purpose (unknown frame types, banner text lines, filtered node ids).
    :param mag_overflows: magnetometer readings dropped because the chip reported an overflow.
    :param clock_resets: device-clock steps backwards that were not a wrap (node rebooted).
    """

    bytes_in: int = 0
    frames: int = 0
    crc_errors: int = 0
    resyncs: int = 0
    bytes_discarded: int = 0
    seq_gaps: int = 0
    lost_frames: int = 0
    duplicates: int = 0
    overflow: int = 0
    bad_frames: int = 0
    other: int = 0
    mag_overflows: int = 0
    clock_resets: int = 0

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


class StreamDecoder(abc.ABC):
    """Turns a byte stream, in any chunking, into :class:`Sample` objects. No threads, no I/O.

    Bad bytes stop here: they are dropped and counted in :attr:`stats`, never raised.
    """

    #: registry name of the format
    name: str = ""

    def __init__(self) -> None:
        self._stats = DecoderStats()

    @property
    def stats(self) -> DecoderStats:
        """The decoder's counters."""
        return self._stats

    @abc.abstractmethod
    def feed(self, data: bytes, t_host: float) -> list[Sample]:
        """Consume ``data`` (received at host time ``t_host`` seconds) and return the completed samples."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget buffered bytes and sequence state (after a reconnect); the counters are kept."""
