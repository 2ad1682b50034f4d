"""WitMotion "WIT standard protocol": the 11-byte 0x55 packets of the WT901, BWT901CL (Bluetooth SPP),
JY901 and JY61 modules.

Packet (module to host), values little-endian int16 (source: WITMOTION/WitStandardProtocol_JY901
``REG.h``/``wit_c_sdk.c`` and the WT901 datasheet; facts collected in the project's sensor notes)::

    0x55 TYPE D0L D0H D1L D1H D2L D2H D3L D3H SUM      SUM = (0x55 + TYPE + 8 data bytes) & 0xFF

=====  =================  ===================================  ======================================
TYPE   content            D0, D1, D2                           scale used here
=====  =================  ===================================  ======================================
0x50   time               YY MM, DD hh, mm ss (bytes); D3 ms   year 2000 + YY
0x51   acceleration       ax, ay, az; D3 temperature           raw / 32768 * ``accel_g`` g (16 g)
0x52   angular velocity   wx, wy, wz                           raw / 32768 * ``gyro_dps`` (2000)
0x53   angles             roll, pitch, yaw; D3 version         raw / 32768 * 180 deg
0x54   magnetic field     hx, hy, hz                           raw * ``mag_ut_per_count`` (see below)
0x59   quaternion         q0, q1, q2; D3 q3                    raw / 32768, order w, x, y, z
=====  =================  ===================================  ======================================

Other types (0x55..0x58, 0x5A, the 0x5F register reply) are checked and skipped.

**Magnetometer scale.** The protocol sends the magnetometer in counts whose unit is model dependent
(WitMotion's BLE documentation calls it mG). ``mag_ut_per_count`` defaults to 0.1 (1 mG = 0.1 uT);
check it against the local field (25..65 uT) or let the magnetometer calibration rescale it.

**Grouping rule.** A module sends its enabled packets in a fixed order, ascending by type, once per
output period (0x50, 0x51, 0x52, 0x53, 0x54, ..., 0x59, 0x5A). One period's packets form one
:class:`Sample`. A period ends when a packet's type is not greater than the previous packet's (the
order wrapped), and the decoder learns the last type of a period from the period that just ended;
from the second period on, a sample is emitted as soon as that last packet arrives (no added delay);
if it is lost, the sample is emitted when the next period begins. A period without both 0x51 and
0x52 yields no sample (counted in ``stats.bad_frames``).

**Time.** ``clock="auto"`` uses the 0x50 time packet when the module sends one (module clock, 1 ms
resolution; periods missing it are extrapolated from host arrival times). Otherwise (and always with
``clock="host"``) the module has no clock: the sample's ``t_dev`` is the arrival time of the packet
that completed it, flagged :data:`drivers.sample.HOST_TIME`, and the node pipeline replaces it with
a device clock estimated from the arrivals (``hmcs_daemon.clock.ArrivalClock``), so the periods of a
Bluetooth burst, which share one arrival time, are not lost as "stale".

The module's own orientation is kept in ``Sample.extra``: ``"angles_deg"`` (roll, pitch, yaw, ZYX,
the module's "northeast sky" frame) and ``"quat"`` (w, x, y, z). They are not remapped.
"""

from __future__ import annotations

import math
import struct
from datetime import datetime, timezone

import numpy as np

from drivers.axes import AxisRemap
from drivers.chips.mpu6050 import STANDARD_GRAVITY, TEMP_LSB_PER_C, TEMP_OFFSET_C
from drivers.formats.base import NumberingDecoder
from drivers.sample import Sample

HEADER = 0x55
PACKET_SIZE = 11
TYPE_TIME, TYPE_ACC, TYPE_GYR, TYPE_ANGLE, TYPE_MAG = 0x50, 0x51, 0x52, 0x53, 0x54
TYPE_QUAT = 0x59
TYPE_REGISTER = 0x5F
VALID_TYPES = frozenset(range(0x50, 0x5B)) | {TYPE_REGISTER}

_WORDS = struct.Struct("<4h")
_EPOCH_2000 = datetime(2000, 1, 1, tzinfo=timezone.utc)


def checksum(packet10: bytes) -> int:
    """The 8-bit sum of the first 10 bytes of a packet."""
    return sum(packet10) & 0xFF


def encode_packet(ptype: int, words: tuple[int, int, int, int]) -> bytes:
    """One 11-byte packet of type ``ptype`` carrying four int16 words (values wrap to 16 bits)."""
    if ptype not in VALID_TYPES:
        raise ValueError(f"WitMotion packet type must be 0x50..0x5A or 0x5F, got {ptype:#x}")
    body = bytes((HEADER, ptype)) + struct.pack("<4H", *(w & 0xFFFF for w in words))
    return body + bytes((checksum(body),))


def encode_time(when: datetime) -> bytes:
    """A 0x50 time packet for ``when`` (years 2000..2255, millisecond resolution)."""
    data = bytes((when.year - 2000, when.month, when.day, when.hour, when.minute, when.second))
    body = bytes((HEADER, TYPE_TIME)) + data + struct.pack("<H", when.microsecond // 1000)
    return body + bytes((checksum(body),))


def _time_seconds(d: bytes) -> float:
    """Seconds since 2000-01-01 UTC from a 0x50 packet's 8 data bytes."""
    yy, mo, dd, hh, mi, ss = d[:6]
    ms = d[6] | (d[7] << 8)
    try:
        return (datetime(2000 + yy, mo, dd, hh, mi, ss, tzinfo=timezone.utc) - _EPOCH_2000).total_seconds() + ms / 1000
    except ValueError:  # the module's clock was never set: keep the time of day monotonic at least
        return ((dd * 24 + hh) * 60 + mi) * 60 + ss + ms / 1000


class WitMotionDecoder(NumberingDecoder):
    """Streaming decoder of the WitMotion 11-byte protocol (byte-by-byte resynchronisation).

    :param node_id: the node id given to every sample (the protocol carries none).
    :param accel_g: accelerometer full scale, g (the SDKs use 16).
    :param gyro_dps: gyroscope full scale, deg/s (the SDKs use 2000).
    :param mag_ut_per_count: magnetometer microtesla per count.
    :param temp_format: ``"wt901"`` (raw / 100, MPU9250/ICM-based modules) or ``"mpu6050"``
        (raw / 340 + 36.53, BWT61CL/JY61).
    :param clock: ``"auto"`` or ``"host"`` (see the module docstring).
    :param remap: axis remap of the whole module (gyro, accel and magnetometer).
    :param mag_remap: axis remap of the magnetometer alone, applied before ``remap`` (the module's
        chips are normally aligned already).
    """

    name = "witmotion"

    def __init__(self, node_id: int = 0, accel_g: float = 16.0, gyro_dps: float = 2000.0,
                 mag_ut_per_count: float = 0.1, temp_format: str = "wt901", clock: str = "auto",
                 remap: AxisRemap | str | None = None, mag_remap: AxisRemap | str | None = None) -> None:
        for label, v in (("accel_g", accel_g), ("gyro_dps", gyro_dps),
                         ("mag_ut_per_count", mag_ut_per_count)):
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ValueError(f"{label} must be a positive number, got {v!r}")
        if temp_format not in ("wt901", "mpu6050"):
            raise ValueError(f"temp_format must be 'wt901' or 'mpu6050', got {temp_format!r}")
        if clock not in ("auto", "host"):
            raise ValueError(f"clock must be 'auto' or 'host', got {clock!r}")
        super().__init__(node_id, remap, mag_remap)
        self._acc_scale = accel_g * STANDARD_GRAVITY / 32768.0
        self._gyr_scale = math.radians(gyro_dps) / 32768.0
        self._mag_scale = float(mag_ut_per_count)
        self._temp_mpu = temp_format == "mpu6050"
        self._use_module_clock = clock == "auto"
        self._buf = bytearray()
        self._aligned = True
        self._last_module_t: tuple[float, float] | None = None  # (module time, host time) of the last time packet
        self._new_period()
        self._prev_type: int | None = None
        self._period_last: int | None = None

    def _new_period(self) -> None:
        self._group: dict[int, bytes] = {}
        self._max_type = -1
        self._emitted = False

    def reset(self) -> None:
        self._buf.clear()
        self._aligned = True
        self._new_period()
        self._prev_type = None
        self._last_module_t = None

    def feed(self, data: bytes, t_host: float) -> list[Sample]:
        stats = self._stats
        stats.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Sample] = []
        n_buf = len(buf)
        pos = 0
        while True:
            i = buf.find(b"\x55", pos)
            if i < 0:
                if n_buf > pos:
                    stats.bytes_discarded += n_buf - pos
                    self._aligned = False
                pos = n_buf
                break
            if i > pos:
                stats.bytes_discarded += i - pos
                self._aligned = False
                pos = i
            if n_buf - pos < 2:
                break
            ptype = buf[pos + 1]
            if ptype not in VALID_TYPES:
                stats.bytes_discarded += 1
                self._aligned = False
                pos += 1
                continue
            if n_buf - pos < PACKET_SIZE:
                break
            if sum(buf[pos:pos + 10]) & 0xFF != buf[pos + 10]:
                stats.crc_errors += 1
                stats.bytes_discarded += 1
                self._aligned = False
                pos += 1
                continue
            if not self._aligned:
                stats.resyncs += 1
                self._aligned = True
            sample = self._packet(ptype, bytes(buf[pos + 2:pos + 10]), t_host)
            if sample is not None:
                out.append(sample)
            pos += PACKET_SIZE
        if pos:
            del buf[:pos]
        return out

    def _packet(self, ptype: int, d: bytes, t_host: float) -> Sample | None:
        if ptype == TYPE_REGISTER:
            self._stats.other += 1
            return None
        sample = None
        prev = self._prev_type
        if prev is not None and ptype <= prev:  # the output order wrapped: a new period begins
            if not self._emitted:
                sample = self._emit(t_host)
            self._period_last = self._max_type
            self._new_period()
        self._prev_type = ptype
        self._group[ptype] = d
        if ptype > self._max_type:
            self._max_type = ptype
        if ptype == TYPE_TIME:
            self._last_module_t = (_time_seconds(d), t_host)
        if ptype == self._period_last and not self._emitted:
            sample = self._emit(t_host)
        return sample

    def _emit(self, t_host: float) -> Sample | None:
        g = self._group
        self._emitted = True
        acc_d, gyr_d = g.get(TYPE_ACC), g.get(TYPE_GYR)
        if acc_d is None or gyr_d is None:
            self._stats.bad_frames += 1
            self._skip()
            return None
        ax, ay, az, traw = _WORDS.unpack(acc_d)
        wx, wy, wz, _ = _WORDS.unpack(gyr_d)
        sa, sg = self._acc_scale, self._gyr_scale
        acc = (ax * sa, ay * sa, az * sa)
        gyr = (wx * sg, wy * sg, wz * sg)
        mag = None
        mag_d = g.get(TYPE_MAG)
        if mag_d is not None:
            hx, hy, hz, _ = _WORDS.unpack(mag_d)
            sm = self._mag_scale
            mag = (hx * sm, hy * sm, hz * sm)
        temp = traw / TEMP_LSB_PER_C + TEMP_OFFSET_C if self._temp_mpu else traw / 100.0
        extra: dict = {}
        ang_d = g.get(TYPE_ANGLE)
        if ang_d is not None:
            r, p, y, _ = _WORDS.unpack(ang_d)
            extra["angles_deg"] = (r * 180.0 / 32768.0, p * 180.0 / 32768.0, y * 180.0 / 32768.0)
        q_d = g.get(TYPE_QUAT)
        if q_d is not None:
            extra["quat"] = np.array(_WORDS.unpack(q_d), dtype=float) / 32768.0
        if self._use_module_clock and self._last_module_t is not None:
            t_mod, t_at = self._last_module_t
            t_dev = t_mod if TYPE_TIME in g else t_mod + (t_host - t_at)
            return self._make(t_dev, t_host, gyr, acc, mag, temp, extra=extra)
        # no module clock: the pipeline times the sample from the arrivals (drivers.sample.HOST_TIME)
        return self._make(t_host, t_host, gyr, acc, mag, temp, extra=extra, host_time=True)
