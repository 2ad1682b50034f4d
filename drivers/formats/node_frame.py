"""The HMCS node wire format, version 1 (specified byte by byte in ``docs/protocol.md``).

Frame layout, little-endian header, 35 bytes for one IMU sample::

    off size field
    0   2    sync 0xA5 0x5A
    2   1    version << 4 | type      (version 1; type 1 = IMU sample)
    3   1    payload length N         (22 for type 1)
    4   1    node id
    5   2    sequence counter, uint16 LE, +1 per frame
    7   4    device timestamp, microseconds, uint32 LE (wraps every 71.6 min)
    11  14   MPU6050 registers 0x3B..0x48 verbatim: ax ay az temp gx gy gz, int16 big-endian
    25  6    HMC5883L registers 0x03..0x08 verbatim: x z y, int16 big-endian
    31  1    flags: b0 mag_fresh, b1 mag_overflow, b2 fifo_overflow, b3 mag_is_qmc5883l
    32  1    full-scale: [1:0] AFS_SEL, [3:2] FS_SEL, [6:4] HMC5883L GN
    33  2    CRC-16/CCITT-FALSE over bytes 2..32 (poly 0x1021, init 0xFFFF), uint16 LE

The raw chip registers are copied verbatim, so node firmware does no arithmetic on them. A node
carrying a QMC5883L clone sets flag b3 and writes that chip's X, Y, Z (little-endian registers
0x00..0x05) into the same X, Z, Y big-endian slots; bits [5:4] of the full-scale byte then hold the
QMC5883L CTRL1 RNG field (0 = +-2 G at 12000 LSB/G, 1 = +-8 G at 3000 LSB/G) and bit 6 is 0.

:class:`NodeFrameDecoder` is the streaming decoder (resynchronisation rules in ``docs/protocol.md``). Its
byte loop has an optional compiled twin (``_node_frame_accel.c``, built by ``setup.py``; :func:`compiled`
says whether it is there), which decodes a whole chunk in one call and gives the same samples and
counters; the Python code here is the reference.
"""

from __future__ import annotations

import binascii
import logging
import math
import struct

import numpy as np

from drivers.axes import AxisRemap
from drivers.chips import hmc5883l, mpu6050, qmc5883l
from drivers.formats.base import StreamDecoder, board_and_mag_remaps
from drivers.formats.frames import FrameRows
from drivers.sample import Sample

try:
    from drivers.formats import _node_frame_accel  # type: ignore[attr-defined]
except ImportError:  # not built (no C compiler, or numpy's headers): the Python byte loop decodes
    _node_frame_accel = None

log = logging.getLogger(__name__)

SYNC = b"\xa5\x5a"
VERSION = 1
TYPE_IMU = 1
HEADER_SIZE = 11
CRC_SIZE = 2
IMU_PAYLOAD_SIZE = 22
IMU_FRAME_SIZE = HEADER_SIZE + IMU_PAYLOAD_SIZE + CRC_SIZE
MAX_PAYLOAD = 96

FLAG_MAG_FRESH = 0x01
FLAG_MAG_OVERFLOW = 0x02
FLAG_FIFO_OVERFLOW = 0x04
FLAG_MAG_QMC = 0x08

_HEADER = struct.Struct("<2sBBBHI")
_MPU = struct.Struct(">7h")
_HMC = struct.Struct(">3h")


def compiled() -> bool:
    """True when the compiled byte loop is built (decoders use it unless told ``compiled=False``)."""
    return _node_frame_accel is not None


def crc16_ccitt_false(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, crc)


def pack_fs(afs_sel: int, fs_sel: int, mag_gain: int) -> int:
    """The full-scale byte from AFS_SEL (0..3), FS_SEL (0..3) and HMC5883L GN (0..7)."""
    if not (0 <= afs_sel <= 3 and 0 <= fs_sel <= 3 and 0 <= mag_gain <= 7):
        raise ValueError(f"full-scale codes out of range: afs_sel={afs_sel}, fs_sel={fs_sel}, mag_gain={mag_gain}")
    return afs_sel | (fs_sel << 2) | (mag_gain << 4)


def unpack_fs(fs: int) -> tuple[int, int, int]:
    """``(afs_sel, fs_sel, mag_gain)`` from the full-scale byte."""
    return fs & 0x03, (fs >> 2) & 0x03, (fs >> 4) & 0x07


def encode_imu_frame(
    node_id: int,
    seq: int,
    t_dev_us: int,
    acc_counts: tuple[int, int, int],
    temp_count: int,
    gyr_counts: tuple[int, int, int],
    mag_counts_xyz: tuple[int, int, int],
    flags: int,
    fs: int,
) -> bytes:
    """One type-1 frame. Counts are int16 chip counts; ``mag_counts_xyz`` in X, Y, Z order (the
    encoder writes the chip's X, Z, Y register order); ``seq`` and ``t_dev_us`` wrap to 16 and 32 bits."""
    body = _HEADER.pack(SYNC, (VERSION << 4) | TYPE_IMU, IMU_PAYLOAD_SIZE, node_id & 0xFF, seq & 0xFFFF,
                        t_dev_us & 0xFFFFFFFF)
    mx, my, mz = mag_counts_xyz
    payload = (_MPU.pack(*acc_counts, temp_count, *gyr_counts) + _HMC.pack(mx, mz, my)
               + bytes((flags & 0xFF, fs & 0xFF)))
    frame = body + payload
    return frame + struct.pack("<H", crc16_ccitt_false(frame[2:]))


_HDR_AT2 = struct.Struct("<BBBHI")      # ver/type, length, node id, seq, t_dev_us from offset 2
_PAYLOAD_AT11 = struct.Struct(">10hBB")  # 7 MPU6050 words, 3 magnetometer words, flags, fs
_ID_SEQ_TIME_AT4 = struct.Struct("<BHI")  # node id, seq, t_dev_us from offset 4
_TEMP_SCALE = 1.0 / mpu6050.TEMP_LSB_PER_C
_TEMP_OFFSET = mpu6050.TEMP_OFFSET_C
_VER_SHIFTED = VERSION << 4
_WRAP32 = 1 << 32


def frame_scales(fs: int, qmc: bool) -> tuple[float, float, float | None]:
    """``(accel m/s^2 per LSB, gyro rad/s per LSB, mag uT per LSB or None)`` for a full-scale byte.

    For a QMC5883L (``qmc``) the magnetometer bits [6:4] are the CTRL1 RNG field (0 or 1); any other
    value gives ``None`` (the frame's magnetometer reading is then unusable).
    """
    afs, fs_sel, gain = unpack_fs(fs)
    if qmc:
        mag = qmc5883l.mag_scale(gain) if gain in qmc5883l.LSB_PER_GAUSS else None
    else:
        mag = hmc5883l.mag_scale(gain)
    return mpu6050.accel_scale(afs), mpu6050.gyro_scale(fs_sel), mag


class _NodeState:
    """Per node id: last sequence number and the device-clock unwrapping state."""

    __slots__ = ("seq", "t_raw", "epoch_us")

    def __init__(self) -> None:
        self.seq: int | None = None
        self.t_raw: int | None = None
        self.epoch_us = 0


class NodeFrameDecoder(StreamDecoder):
    """Streaming decoder of HMCS node frames (any chunking) into :class:`Sample` objects in SI units.

    Resynchronisation: the decoder looks for the sync bytes with ``bytes.find``; a candidate whose
    version nibble is not 1 or whose length exceeds ``max_payload`` is abandoned by sliding ONE byte;
    a candidate whose CRC fails is also abandoned by sliding one byte (its length may be the corrupt
    byte, so it is never used to skip). So no frame with a failed CRC is ever emitted, and an intact
    frame right after garbage is never lost. The buffer never holds more than one maximal frame
    (``13 + max_payload`` bytes) between calls.

    Sequence numbers (uint16, wrap aware) per node id: a repeat of the previous number is a duplicate
    (dropped, counted); a forward jump of d counts one gap and d - 1 lost frames; a backward jump is a
    gap (node restarted). The uint32 microsecond clock is unwrapped per node id to ``t_dev`` seconds:
    a backward step of more than 2^31 us is a wrap; a smaller one is a node reboot, after which
    ``t_dev`` continues from the last value (counted in ``clock_resets``), so ``t_dev`` never decreases.

    ``Sample.flags`` is the frame's flags byte (``FLAG_*``), with ``FLAG_MAG_OVERFLOW`` added when the
    decoder itself found a -4096 axis; ``Sample.mag`` is ``None`` unless the frame has a fresh,
    valid magnetometer reading.

    :param node_id: when given, only frames of this node id are emitted; others are counted in
        ``stats.other`` (a mis-bound device shows up as a warning in the log).
    :param mag_remap: axis remap taking magnetometer axes to MPU6050 axes (``"x,-y,z"`` strings or
        :class:`drivers.axes.AxisRemap`).
    :param remap: axis remap of the whole board (gyro, accel and the already remapped magnetometer).
    :param max_payload: longest payload accepted, bytes.
    :param node_mag_remaps: node id -> that node's own magnetometer remap (``None``: identity), for a
        link that carries several nodes mounted differently; nodes not in it take ``mag_remap``.
    :param compiled: decode with the compiled byte loop (the same samples and counters, several times
        cheaper per frame); ``None``: when it is built (:func:`compiled`), ``False``: the Python reference.
    """

    name = "hmcs"

    def __init__(self, node_id: int | None = None, mag_remap: AxisRemap | str | None = None,
                 remap: AxisRemap | str | None = None, max_payload: int = MAX_PAYLOAD,
                 node_mag_remaps: dict | None = None, compiled: bool | None = None) -> None:
        super().__init__()
        if node_id is not None and not (isinstance(node_id, int) and 0 <= node_id <= 255):
            raise ValueError(f"node_id must be 0..255 or None, got {node_id!r}")
        if not (isinstance(max_payload, int) and IMU_PAYLOAD_SIZE <= max_payload <= 255):
            raise ValueError(f"max_payload must be {IMU_PAYLOAD_SIZE}..255, got {max_payload!r}")
        self.node_id = node_id
        self._board, self._mag = board_and_mag_remaps(remap, mag_remap)
        self._node_mag: dict[int, AxisRemap | None] = {}
        for nid, r in (node_mag_remaps or {}).items():
            if not (isinstance(nid, int) and 0 <= nid <= 255):
                raise ValueError(f"node_mag_remaps keys must be node ids 0..255, got {nid!r}")
            self._node_mag[nid] = board_and_mag_remaps(remap, r)[1]
        self._max_payload = max_payload
        self._buf = bytearray()
        self._aligned = True
        self._nodes: dict[int, _NodeState] = {}
        self._scales: dict[int, tuple[float, float, float | None]] = {}
        self._warned_ids: set[int] = set()
        if compiled is None:
            compiled = _node_frame_accel is not None
        elif compiled and _node_frame_accel is None:
            raise ValueError("the compiled node-frame decoder is not built (python3 setup.py build_ext --inplace)")
        self._core = None
        if compiled:
            def as_args(r):
                return None if r is None else (tuple(r.perm), tuple(float(x) for x in r.signs))

            self._core = core = _node_frame_accel.Core(
                self._stats, Sample, frame_scales, self._warn_foreign, -1 if node_id is None else node_id,
                max_payload, _TEMP_SCALE, _TEMP_OFFSET, as_args(self._board), as_args(self._mag),
                {nid: as_args(r) for nid, r in self._node_mag.items()} or None)
            # the instance's feed, flush and reset are the compiled ones (no Python frame per call)
            self.feed = core.feed
            self.flush = core.flush
            self.reset = core.reset
            #: ``feed_rows(data, t_host[, FrameRows])``: what ``feed`` decodes, as columns (``None`` or the
            #: tuple that :class:`drivers.formats.frames.FrameRows` wraps; given the class, that object
            #: itself, made without a Python call); only with the compiled byte loop, and only when it
            #: takes the class (an older build does not: the reader then decodes Samples)
            try:
                core.feed_rows(b"", math.nan, FrameRows)
            except TypeError:
                pass
            else:
                self.feed_rows = core.feed_rows

    @property
    def buffered(self) -> int:
        """Bytes held until the rest of their frame comes (at most ``13 + max_payload`` between calls)."""
        return self._core.buffered if self._core is not None else len(self._buf)

    def _warn_foreign(self, node: int) -> None:
        log.warning("frames from node id %d where node id %d was expected (device bound to the "
                    "wrong port?); dropping them", node, self.node_id)

    def reset(self) -> None:
        self._buf.clear()
        self._aligned = True
        for st in self._nodes.values():
            st.seq = None  # a reconnect may skip frames: not a gap

    def feed(self, data: bytes, t_host: float) -> list[Sample]:
        stats = self._stats
        stats.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Sample] = []
        n_buf = len(buf)
        find = buf.find
        crc = binascii.crc_hqx
        max_payload = self._max_payload
        pos = 0
        while True:
            i = find(SYNC, pos)
            if i < 0:
                # keep a trailing first sync byte: its partner may come in the next chunk
                end = n_buf - 1 if n_buf > pos and buf[n_buf - 1] == 0xA5 else n_buf
                if end > pos:
                    stats.bytes_discarded += end - pos
                    self._aligned = False
                    pos = end
                break
            if i > pos:
                stats.bytes_discarded += i - pos
                self._aligned = False
                pos = i
            if n_buf - pos < 4:
                break
            vt = buf[pos + 2]
            n = buf[pos + 3]
            if (vt & 0xF0) != _VER_SHIFTED or n > max_payload:
                stats.bytes_discarded += 1
                self._aligned = False
                pos += 1
                continue
            end = pos + HEADER_SIZE + n + CRC_SIZE
            if end > n_buf:
                break
            if crc(buf[pos + 2:end - 2], 0xFFFF) != buf[end - 2] | (buf[end - 1] << 8):
                stats.crc_errors += 1
                stats.bytes_discarded += 1
                self._aligned = False
                pos += 1
                continue
            if not self._aligned:
                stats.resyncs += 1
                self._aligned = True
            if vt == _VER_SHIFTED | TYPE_IMU:
                if n == IMU_PAYLOAD_SIZE:
                    sample = self._imu_sample(buf, pos, t_host)
                    if sample is not None:
                        out.append(sample)
                else:
                    stats.bad_frames += 1
            else:
                stats.other += 1  # a type this version does not use: skipped whole (its CRC held)
            pos = end
        if pos:
            del buf[:pos]
        return out

    def flush(self, t_host: float) -> list[Sample]:
        """The end of the data: the candidate at the front of the buffer can never complete (its length
        byte may be garbage that asks for more bytes than will come), so slide past it one byte at a
        time, as a failed CRC does, and decode every complete frame behind it."""
        out: list[Sample] = []
        buf = self._buf
        while buf:
            del buf[:1]
            self._stats.bytes_discarded += 1
            self._aligned = False
            out += self.feed(b"", t_host)
        return out

    def _imu_sample(self, buf: bytearray, pos: int, t_host: float) -> Sample | None:
        stats = self._stats
        node, seq, t_us = _ID_SEQ_TIME_AT4.unpack_from(buf, pos + 4)
        ax, ay, az, tc, gx, gy, gz, mx, mz, my, flags, fs = _PAYLOAD_AT11.unpack_from(buf, pos + HEADER_SIZE)
        if self.node_id is not None and node != self.node_id:
            stats.other += 1
            if node not in self._warned_ids:
                self._warned_ids.add(node)
                self._warn_foreign(node)
            return None
        st = self._nodes.get(node)
        if st is None:
            st = self._nodes[node] = _NodeState()
        last = st.seq
        if last is not None:
            d = (seq - last) & 0xFFFF
            if d != 1:
                if d == 0:
                    stats.duplicates += 1
                    return None
                stats.seq_gaps += 1
                if d < 0x8000:
                    stats.lost_frames += d - 1
        st.seq = seq
        lt = st.t_raw
        if lt is not None and t_us < lt:
            if lt - t_us > 0x80000000:
                st.epoch_us += _WRAP32
            else:
                st.epoch_us += lt - t_us
                stats.clock_resets += 1
        st.t_raw = t_us
        key = fs | ((flags & FLAG_MAG_QMC) << 5)
        sc = self._scales.get(key)
        if sc is None:
            sc = self._scales[key] = frame_scales(fs, bool(flags & FLAG_MAG_QMC))
        sa, sg, sm = sc
        acc = (ax * sa, ay * sa, az * sa)
        gyr = (gx * sg, gy * sg, gz * sg)
        mag = None
        if flags & FLAG_MAG_FRESH:
            qmc = flags & FLAG_MAG_QMC
            if flags & FLAG_MAG_OVERFLOW or (not qmc and hmc5883l.OVERFLOW in (mx, my, mz)):
                flags |= FLAG_MAG_OVERFLOW
                stats.mag_overflows += 1
            elif sm is not None:
                mag = (mx * sm, my * sm, mz * sm)
                mr = self._node_mag.get(node, self._mag) if self._node_mag else self._mag
                if mr is not None:
                    mag = mr.apply_tuple(*mag)
                mag = np.array(mag)
        board = self._board
        if board is not None:
            acc = board.apply_tuple(*acc)
            gyr = board.apply_tuple(*gyr)
        stats.frames += 1
        return Sample(node, seq, (st.epoch_us + t_us) / 1_000_000, t_host, np.array(gyr), np.array(acc), mag,
                      tc * _TEMP_SCALE + _TEMP_OFFSET, flags)
