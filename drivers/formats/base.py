"""The interface every wire-format decoder implements, its counters, and what decoders share:
the axis remaps and, for formats that carry no sequence number, the numbered sample."""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass

import numpy as np

from drivers.axes import AxisRemap, as_remap
from drivers.sample import HOST_TIME, Sample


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
    :param extra_fields: units decoded from their known fields although they carried more (a logger
        variant that appends fields; text formats).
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
    extra_fields: int = 0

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

    def flush(self, t_host: float) -> list[Sample]:
        """The end of the data (a recording's end): decode what is still buffered that can be decided
        without more bytes (a text file's last line without its newline). Nothing by default."""
        return []


def board_and_mag_remaps(remap: AxisRemap | str | None,
                         mag_remap: AxisRemap | str | None) -> tuple[AxisRemap | None, AxisRemap | None]:
    """The remap of gyroscope and accelerometer (the board's ``remap``) and that of the magnetometer
    (its own ``mag_remap``, then the board's), each ``None`` when it is the identity (nothing to do).

    :raises ValueError: from :func:`drivers.axes.as_remap` for a string that is not a remap.
    """
    board = as_remap(remap)
    mag = as_remap(mag_remap).then(board)
    return (None if board.is_identity else board), (None if mag.is_identity else mag)


class NumberingDecoder(StreamDecoder):
    """A decoder of a format without sequence numbers: it numbers its samples itself (uint16, from 0,
    kept over :meth:`reset`) and gives them one node id unless the data names one.

    :param node_id: the node id of the samples.
    :param remap: axis remap of the whole board (gyro, accel and magnetometer).
    :param mag_remap: axis remap of the magnetometer alone, applied before ``remap``.
    """

    def __init__(self, node_id: int = 0, remap: AxisRemap | str | None = None,
                 mag_remap: AxisRemap | str | None = None) -> None:
        super().__init__()
        self.node_id = node_id
        self._board, self._mag_remap = board_and_mag_remaps(remap, mag_remap)
        self._seq = 0

    def _skip(self) -> None:
        """A sample the device sent was lost (rejected): its number is skipped, so the gap shows."""
        self._seq = (self._seq + 1) & 0xFFFF

    def _make(self, t_dev: float, t_host: float, gyr, acc, mag, temp: float = float("nan"),
              node_id: int | None = None, seq: int | None = None, extra: dict | None = None,
              host_time: bool = False) -> Sample:
        """A counted :class:`Sample` from ``gyr`` rad/s, ``acc`` m/s^2 and ``mag`` uT (three numbers
        each, ``mag`` may be ``None``) in chip axes, remapped; ``seq`` ``None`` takes the next number;
        ``host_time``: ``t_dev`` is only the arrival time (flag :data:`drivers.sample.HOST_TIME`)."""
        if mag is not None and self._mag_remap is not None:
            mag = self._mag_remap.apply_tuple(*mag)
        if self._board is not None:
            gyr, acc = self._board.apply_tuple(*gyr), self._board.apply_tuple(*acc)
        if seq is None:
            seq = self._seq
            self._seq = (seq + 1) & 0xFFFF
        self._stats.frames += 1
        return Sample(self.node_id if node_id is None else node_id, seq, t_dev, t_host, np.array(gyr, dtype=float),
                      np.array(acc, dtype=float), None if mag is None else np.array(mag, dtype=float), temp,
                      HOST_TIME if host_time else 0, {} if extra is None else extra)
