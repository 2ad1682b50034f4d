"""MPU6050 (+ HMC5883L or QMC5883L) on a Linux I2C bus, read through smbus2 and emitted as node frames.

URL: ``i2c:BUS[?key=value&...]`` where BUS is a bus number (``i2c:1``) or a device path
(``i2c:/dev/i2c-1``). Keys (defaults in brackets):

=============  =====================================================================================
``mpu``        MPU6050 address, 0x68 (AD0 low) or 0x69 [0x68]
``mag``        ``auto`` (probe), ``hmc5883l``, ``qmc5883l`` or ``none`` (6-axis node) [auto]
``gyro_dps``   gyroscope range, 250/500/1000/2000 deg/s [2000]
``accel_g``    accelerometer range, 2/4/8/16 g [8]
``mag_gain``   HMC5883L gain code GN 0..7 [1: +-1.3 G, 1090 LSB/G]
``qmc_range``  QMC5883L range, 2 or 8 gauss [2]
``node_id``    node id written into the frames, 0..255 [0]
=============  =====================================================================================

Initialisation (register map RM-MPU-6000A-00, cross-checked with the Linux inv_mpu6050, Adafruit,
SlimeVR and RTIMULib drivers): WHO_AM_I is checked before anything is written; device reset
(polling DEVICE_RESET until it clears) and signal-path reset; wake on the X-gyro PLL; DLPF 44 Hz and
SMPLRT_DIV 9 for 100 Hz; ranges (read back and checked); I2C bypass so an HMC5883L behind the
MPU6050 (GY-86/GY-87) or beside it answers; magnetometer probe (HMC5883L "H43" at 0x0A-0x0C, else
QMC5883L with ArduPilot's check) and setup; gyro start-up wait; FIFO reset with accel + gyro
(12 bytes per sample).

Reading: each :meth:`I2CTransport.read` polls the FIFO about once per sample period (sleeping in
between, never spinning), reads every complete 12-byte frame (``i2c_rdwr`` for bursts over the
32-byte SMBus limit), the temperature register, and the magnetometer when its RDY/DRDY flag says a
new result is there (the freshest result goes into the last frame of a burst). Each sample becomes
one HMCS node frame (:func:`drivers.formats.node_frame.encode_imu_frame`), so the I2C path feeds the
same decoder, recorder and replay as a serial node.

Timestamps: sample ``k`` carries the device time ``t0 + k * T`` in microseconds of the host's
monotonic clock (``t0`` = when the FIFO started), wrapping at 32 bits like a node's clock. ``T``
starts at the nominal 10 ms. The chip's clock may be off by a few percent, so ``T`` is re-estimated
from the number of samples read over at least 5 s of host time (kept within +-4% of nominal, as the
Linux driver does), without a jump in the timestamps.

Overflow: a FIFO overflow (INT_STATUS.FIFO_OFLOW, or the count within 3 frames of 1024 bytes) resets
the FIFO (frame alignment is lost), counts the overflow, advances the sequence counter and the sample
index past the lost samples and flags the next frame FIFO_OVERFLOW.
"""

from __future__ import annotations

import errno
import logging
import math
import time
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qsl

from drivers.chips import hmc5883l as hmc
from drivers.chips import mpu6050 as mpu
from drivers.chips import qmc5883l as qmc
from drivers.chips.registers import RegWrite
from drivers.errors import (DeviceError, LinkLostError, PortBusyError, PortNotFoundError,
                            PortPermissionError, TransportError)
from drivers.formats import node_frame as nf
from drivers.transports.base import Transport

log = logging.getLogger(__name__)

SAMPLE_RATE_HZ = 100.0
DLPF_CFG = 3
SMPLRT_DIV = 9
MIN_POLL_S = 0.002  # never poll faster than this, whatever the timing
#: the chip's sample clock may differ from nominal by this much (kernel INV_MPU6050_TS_PERIOD_JITTER)
PERIOD_TOLERANCE = 0.04
#: the sample period is estimated from host read times once they span this long (poll jitter / span
#: bounds the error: 10 ms / 5 s = 0.2%)
PERIOD_MIN_SPAN_S = 5.0
RESET_POLL_S = 0.005
RESET_TIMEOUT_S = 0.5
MAG_NONE, MAG_HMC, MAG_QMC = "none", "hmc5883l", "qmc5883l"
_DEFAULTS = {"mpu": 0x68, "mag": "auto", "gyro_dps": 2000, "accel_g": 8, "mag_gain": 1, "qmc_range": 2,
             "node_id": 0}


def parse_url(url: str) -> tuple[int | str, dict[str, Any]]:
    """``(bus, options)`` from an ``i2c:`` URL; the bus is an int or a ``/dev/i2c-N`` path."""
    if not url.startswith("i2c:"):
        raise ValueError(f"not an i2c URL: {url!r}")
    where, _, query = url[4:].partition("?")
    if where.startswith("//"):
        where = where[2:]
    if where.isdigit():
        bus: int | str = int(where)
    elif where.startswith("/dev/"):
        bus = where
    else:
        raise ValueError(f"{url!r}: expected i2c:N or i2c:/dev/i2c-N")
    opts = dict(_DEFAULTS)
    for key, value in parse_qsl(query, keep_blank_values=True):
        if key not in _DEFAULTS:
            raise ValueError(f"{url!r}: unknown option {key!r} (known: {', '.join(_DEFAULTS)})")
        if key == "mag":
            opts[key] = value
            continue
        try:
            opts[key] = int(value, 0)
        except ValueError:
            raise ValueError(f"{url!r}: {key} must be an integer, got {value!r}") from None
    validate_options(opts, repr(url))
    return bus, opts


def validate_options(opts: dict[str, Any], where: str) -> None:
    """Raise ``ValueError`` (prefixed with ``where``) unless every option holds an allowed value."""
    unknown = set(opts) - set(_DEFAULTS)
    if unknown:
        raise ValueError(f"{where}: unknown option(s) {', '.join(sorted(unknown))} (known: {', '.join(_DEFAULTS)})")
    if opts["mag"] not in ("auto", MAG_HMC, MAG_QMC, MAG_NONE):
        raise ValueError(f"{where}: mag must be auto, hmc5883l, qmc5883l or none, got {opts['mag']!r}")
    for key in set(_DEFAULTS) - {"mag"}:
        if not isinstance(opts[key], int) or isinstance(opts[key], bool):
            raise ValueError(f"{where}: {key} must be an integer, got {opts[key]!r}")
    if opts["mpu"] not in (mpu.ADDRESS_AD0_LOW, mpu.ADDRESS_AD0_HIGH):
        raise ValueError(f"{where}: mpu must be 0x68 or 0x69, got 0x{opts['mpu']:02X}")
    try:
        mpu.gyro_fs_sel(opts["gyro_dps"])
        mpu.accel_afs_sel(opts["accel_g"])
        hmc.mag_scale(opts["mag_gain"])
        qmc.range_code(opts["qmc_range"])
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    if not 0 <= opts["node_id"] <= 255:
        raise ValueError(f"{where}: node_id must be 0..255, got {opts['node_id']}")


def _default_bus(bus: int | str):
    import smbus2

    return smbus2.SMBus(bus)


class I2CTransport(Transport):
    """An MPU6050 node on a local I2C bus, delivered as HMCS node frames.

    :param url: ``i2c:...`` (see the module docstring).
    :param bus_factory: ``bus_factory(bus) -> SMBus-like``; default ``smbus2.SMBus`` (tests pass a
        :class:`drivers.fakes.FakeI2CBus`).
    :param clock: monotonic clock, seconds; :param sleep: sleep function (both injectable for tests).
    :param options: any URL option as a keyword (``gyro_dps=1000``, ``accel_g=16``, ``mag_gain=1``,
        ``node_id=3``, ...), taking precedence over the URL, so a config's ranges can reach the chips.

    :ivar magnetometer: ``"hmc5883l"``, ``"qmc5883l"`` or ``"none"`` once open.
    :ivar fifo_overflows: FIFO overflows recovered from; :ivar frames: frames emitted.
    """

    def __init__(self, url: str, bus_factory: Callable[[int | str], Any] | None = None, *,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 **options: Any) -> None:
        self.url = url
        self.bus_id, self.options = parse_url(url)
        if options:
            self.options.update({k: v for k, v in options.items() if v is not None})
            validate_options(self.options, f"{url!r} options")
        self._bus_factory = bus_factory or _default_bus
        self._clock = clock
        self._sleep = sleep
        self._bus = None
        self.addr = self.options["mpu"]
        self.node_id = self.options["node_id"]
        self.fs_sel = mpu.gyro_fs_sel(self.options["gyro_dps"])
        self.afs_sel = mpu.accel_afs_sel(self.options["accel_g"])
        self.magnetometer = MAG_NONE
        self.who_am_i: int | None = None
        self.fifo_overflows = 0
        self.frames = 0
        self._nominal_period = 1.0 / SAMPLE_RATE_HZ
        self._reset_stream_state()

    def _reset_stream_state(self) -> None:
        self._seq = 0
        self._k = 0  # index of the next sample
        self._period = self._nominal_period  # current estimate of the chip's sample period, s
        self._t_base = 0.0  # sample _k_base was taken at _t_base (host clock)
        self._k_base = 0
        self._est_ref: tuple[int, float] | None = None  # (samples read, host time) where estimation began
        self._mag_counts = (0, 0, 0)
        self._mag_discard = 0
        self._overflow_flag = False
        self._last_poll = -math.inf

    @property
    def bus_name(self) -> str:
        return self.bus_id if isinstance(self.bus_id, str) else f"/dev/i2c-{self.bus_id}"

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    # --- bus helpers -----------------------------------------------------------------------------
    def _live_bus(self):
        bus = self._bus
        if bus is None:  # closed by another thread while reading
            raise OSError(errno.EBADF, "I2C bus closed")
        return bus

    def _rd(self, addr: int, reg: int) -> int:
        return self._live_bus().read_byte_data(addr, reg)

    def _wr(self, addr: int, reg: int, value: int) -> None:
        self._live_bus().write_byte_data(addr, reg, value)

    def _rdblk(self, addr: int, reg: int, n: int) -> bytes:
        if n <= 32:
            return bytes(self._live_bus().read_i2c_block_data(addr, reg, n))
        from smbus2 import i2c_msg  # the SMBus layer stops at 32 bytes; I2C_RDWR does not

        w, r = i2c_msg.write(addr, [reg]), i2c_msg.read(addr, n)
        self._live_bus().i2c_rdwr(w, r)
        return bytes(r)

    def _apply(self, addr: int, seq: list[RegWrite]) -> None:
        for w in seq:
            self._wr(addr, w.reg, w.value)
            if w.delay_s:
                self._sleep(w.delay_s)

    # --- open / close ----------------------------------------------------------------------------
    def open(self) -> None:
        if self._bus is not None:
            return
        try:
            bus = self._bus_factory(self.bus_id)
        except FileNotFoundError as err:
            raise PortNotFoundError(f"I2C bus {self.bus_name} not found: enable I2C (Raspberry Pi: raspi-config, "
                                    f"or dtparam=i2c_arm=on in config.txt) and load i2c-dev") from err
        except PermissionError as err:
            raise PortPermissionError(f"no permission to open {self.bus_name}: add the user to the 'i2c' group "
                                      "(sudo usermod -aG i2c $USER, then log in again)") from err
        except OSError as err:
            raise TransportError(f"cannot open I2C bus {self.bus_name}: {err}") from err
        self._bus = bus
        try:
            self._init_chips()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.close()
            except OSError:  # closing a bus whose adapter went away
                pass

    # --- initialisation --------------------------------------------------------------------------
    def _init_chips(self) -> None:
        self._reset_stream_state()
        self._check_who_am_i()
        try:
            self._init_mpu()
            self._init_mag()
            self._sleep(mpu.GYRO_STARTUP_S)
            self._start_fifo()
        except OSError as err:
            raise DeviceError(f"MPU6050 at 0x{self.addr:02X} on {self.bus_name} stopped answering during "
                              f"initialisation: {err}") from err
        log.info("%s: MPU6050 at 0x%02X (+-%d deg/s, +-%d g), magnetometer %s, 100 Hz FIFO", self.url, self.addr,
                 self.options["gyro_dps"], self.options["accel_g"], self.magnetometer)

    def _check_who_am_i(self) -> None:
        try:
            who = self._rd(self.addr, mpu.WHO_AM_I)
        except OSError as err:
            if err.errno == errno.EBUSY:
                raise PortBusyError(f"address 0x{self.addr:02X} on {self.bus_name} is claimed by a kernel driver "
                                    "(an inv-mpu6050 device-tree overlay?): remove the overlay or unbind the "
                                    "driver, or use the kernel's IIO device instead") from err
            raise DeviceError(f"no MPU6050 answers at 0x{self.addr:02X} on {self.bus_name} ({err}): check power, "
                              "SDA/SCL wiring and AD0 (0x68 with AD0 low, 0x69 high)") from err
        self.who_am_i = who
        if who != mpu.WHO_AM_I_MPU6050:
            name = mpu.identify(who)
            what = (f"this looks like an {name}, which has a different register map" if name else
                    "not a known InvenSense chip: another device at this address, or an unknown clone")
            raise DeviceError(f"chip at 0x{self.addr:02X} on {self.bus_name} reads WHO_AM_I=0x{who:02X}, "
                              f"expected 0x68 for an MPU6050; {what}")

    def _init_mpu(self) -> None:
        reset, sig_reset = mpu.reset_sequence()
        self._wr(self.addr, reset.reg, reset.value)
        deadline = self._clock() + RESET_TIMEOUT_S
        while self._rd(self.addr, mpu.PWR_MGMT_1) & mpu.PWR_MGMT_1_DEVICE_RESET:
            if self._clock() > deadline:
                raise DeviceError(f"MPU6050 at 0x{self.addr:02X} on {self.bus_name}: DEVICE_RESET did not clear "
                                  f"within {RESET_TIMEOUT_S} s")
            self._sleep(RESET_POLL_S)
        self._sleep(reset.delay_s)
        self._apply(self.addr, [sig_reset])
        config = mpu.config_sequence(self.fs_sel, self.afs_sel, DLPF_CFG, SMPLRT_DIV)
        self._apply(self.addr, config)
        self._verify(config)
        self._apply(self.addr, mpu.bypass_sequence())

    def _verify(self, seq: list[RegWrite]) -> None:
        for w in seq:
            got = self._rd(self.addr, w.reg)
            if got != w.value:
                raise DeviceError(f"MPU6050 at 0x{self.addr:02X} on {self.bus_name}: register 0x{w.reg:02X} reads "
                                  f"0x{got:02X} after writing 0x{w.value:02X} ({w.reason})")

    def _probe_hmc(self) -> bytes | None:
        try:
            return self._rdblk(hmc.ADDRESS, hmc.ID_A, 3)
        except OSError:
            return None

    def _probe_qmc(self) -> tuple[int, int] | None:
        try:
            self._rd(qmc.ADDRESS, qmc.DATA_X_L)  # ArduPilot: read 0x00 once before the ID registers
            return self._rd(qmc.ADDRESS, qmc.ID_0C), self._rd(qmc.ADDRESS, qmc.CHIP_ID)
        except OSError:
            return None

    def _init_mag(self) -> None:
        want = self.options["mag"]
        if want == MAG_NONE:
            self.magnetometer = MAG_NONE
            return
        found = None
        if want in ("auto", MAG_HMC):
            ident = self._probe_hmc()
            if ident is not None and hmc.is_identity(ident):
                found = MAG_HMC
            elif want == MAG_HMC:
                why = "no ACK at 0x1E" if ident is None else f"ID registers 0x0A-0x0C read {ident!r}, expected b'H43'"
                raise DeviceError(f"no HMC5883L on {self.bus_name} ({why}); bypass through the MPU6050 is on. "
                                  "Use mag=auto to detect a QMC5883L clone, or mag=none for a 6-axis node")
            elif ident is not None:
                log.warning("%s: device at 0x1E has ID %r, not an HMC5883L; probing for a QMC5883L", self.url, ident)
        if found is None and want in ("auto", MAG_QMC):
            ids = self._probe_qmc()
            if ids is not None and qmc.is_identity(*ids):
                found = MAG_QMC
            elif want == MAG_QMC:
                why = ("no ACK at 0x0D" if ids is None
                       else f"0x0C/0x0D read 0x{ids[0]:02X}/0x{ids[1]:02X}, expected 0x01/0xFF")
                raise DeviceError(f"no QMC5883L on {self.bus_name} ({why})")
        if found is None:
            log.warning("%s: no magnetometer found (HMC5883L at 0x1E, QMC5883L at 0x0D), even with the MPU6050's I2C "
                        "bypass on: running as a 6-axis node (no heading reference)", self.url)
            self.magnetometer = MAG_NONE
            return
        self.magnetometer = found
        if found == MAG_HMC:
            self._apply(hmc.ADDRESS, hmc.init_sequence(self.options["mag_gain"]))
            self._mag_discard = 1  # the first result after a gain change uses the old gain (datasheet p.13)
        else:
            self._apply(qmc.ADDRESS, qmc.init_sequence(qmc.range_code(self.options["qmc_range"])))

    def _start_fifo(self) -> None:
        self._apply(self.addr, mpu.fifo_reset_sequence())
        self._t_base, self._k_base = self._clock() + self._period, 0
        got = self._rd(self.addr, mpu.FIFO_EN)
        if got != mpu.FIFO_EN_ACCEL_GYRO:
            raise DeviceError(f"MPU6050 at 0x{self.addr:02X} on {self.bus_name}: FIFO_EN reads 0x{got:02X} after "
                              f"writing 0x{mpu.FIFO_EN_ACCEL_GYRO:02X}")

    # --- reading ---------------------------------------------------------------------------------
    @property
    def _fs_byte(self) -> int:
        if self.magnetometer == MAG_HMC:
            mag_code = self.options["mag_gain"]
        elif self.magnetometer == MAG_QMC:
            mag_code = qmc.range_code(self.options["qmc_range"])
        else:
            mag_code = 0
        return nf.pack_fs(self.afs_sel, self.fs_sel, mag_code)

    def read(self, timeout: float = 0.1) -> tuple[bytes, float]:
        """Frames for every sample the FIFO holds, waiting up to ``timeout`` s for at least one.

        :returns: ``(frames, t_host)``: concatenated 35-byte node frames (``b""`` on timeout) and the
            host time the FIFO was read.
        :raises LinkLostError: when a transfer fails (chip unplugged, bus error); call :meth:`open` again.
        """
        if self._bus is None:
            raise LinkLostError(f"{self.url} is not open")
        deadline = self._clock() + max(0.0, timeout)
        while True:
            # poll about once per sample period: the FIFO buffers, so phase does not matter
            wait = self._last_poll + self._period - self._clock()
            if wait > 0:
                self._sleep(max(MIN_POLL_S, min(wait, deadline - self._clock())))
            self._last_poll = self._clock()
            try:
                data = self._poll()
            except OSError as err:
                self.close()
                raise LinkLostError(f"I2C transfer on {self.bus_name} failed: {err}") from err
            now = self._clock()
            if data or now >= deadline:
                return data, now

    def _poll(self) -> bytes:
        status = self._rd(self.addr, mpu.INT_STATUS)
        ch, cl = self._rdblk(self.addr, mpu.FIFO_COUNTH, 2)
        count = (ch << 8) | cl
        frame = mpu.FIFO_FRAME_ACCEL_GYRO
        if status & mpu.INT_FIFO_OFLOW or count >= mpu.FIFO_SIZE - mpu.FIFO_RESET_MARGIN_FRAMES * frame:
            self._recover_overflow(count)
            return b""
        n = count // frame
        if n == 0:
            return b""
        raw = self._rdblk(self.addr, mpu.FIFO_R_W, n * frame)
        temp = int.from_bytes(self._rdblk(self.addr, mpu.TEMP_OUT_H, 2), "big", signed=True)
        mag_flags = self._read_mag()
        out = bytearray()
        qmc_flag = nf.FLAG_MAG_QMC if self.magnetometer == MAG_QMC else 0
        fs = self._fs_byte
        for i in range(n):
            acc, gyr = mpu.unpack_fifo_accel_gyro(raw[i * frame:(i + 1) * frame])
            flags = qmc_flag
            if i == n - 1:
                flags |= mag_flags
            if self._overflow_flag:
                flags |= nf.FLAG_FIFO_OVERFLOW
                self._overflow_flag = False
            t_us = round(self._sample_time(self._k) * 1e6)
            out += nf.encode_imu_frame(self.node_id, self._seq, t_us, acc, temp, gyr, self._mag_counts, flags, fs)
            self._seq = (self._seq + 1) & 0xFFFF
            self._k += 1
        self.frames += n
        self._estimate_period(self._clock())
        return bytes(out)

    def _sample_time(self, k: int) -> float:
        """Host-clock time of sample ``k``: ``t0 + k * period``, continuous across period updates."""
        return self._t_base + (k - self._k_base) * self._period

    @property
    def sample_period_s(self) -> float:
        """The current estimate of the chip's sample period (nominal 10 ms), seconds."""
        return self._period

    def _estimate_period(self, t_read: float) -> None:
        """Track the chip's real sample period (its clock is within a few % of nominal, PS 7.15)
        from how many samples arrived over a long span of host time, as the Linux driver does."""
        if self._est_ref is None:
            self._est_ref = (self._k, t_read)
            return
        k_ref, t_ref = self._est_ref
        span = t_read - t_ref
        if span < PERIOD_MIN_SPAN_S or self._k <= k_ref:
            return
        est = span / (self._k - k_ref)
        if abs(est / self._nominal_period - 1.0) > PERIOD_TOLERANCE:
            return  # implausible (reads stalled or clock jumped): keep the last estimate
        # re-base so timestamps stay continuous
        self._t_base, self._k_base = self._sample_time(self._k), self._k
        self._period = est

    def _read_mag(self) -> int:
        """Read a new magnetometer result if its data-ready flag is set; the frame flags for it."""
        if self.magnetometer == MAG_HMC:
            if not self._rd(hmc.ADDRESS, hmc.STATUS) & hmc.STATUS_RDY:
                return 0
            xyz = hmc.unpack_xzy(self._rdblk(hmc.ADDRESS, hmc.DATA_X_H, 6))  # all six at once (data lock)
            if self._mag_discard:
                self._mag_discard -= 1
                return 0
            self._mag_counts = xyz
            return nf.FLAG_MAG_FRESH | (nf.FLAG_MAG_OVERFLOW if hmc.is_overflow(xyz) else 0)
        if self.magnetometer == MAG_QMC:
            st = self._rd(qmc.ADDRESS, qmc.STATUS)
            if not st & qmc.STATUS_DRDY:
                return 0
            self._mag_counts = qmc.unpack_xyz(self._rdblk(qmc.ADDRESS, qmc.DATA_X_L, 6))
            return nf.FLAG_MAG_FRESH | (nf.FLAG_MAG_OVERFLOW if st & qmc.STATUS_OVL else 0)
        return 0

    def _recover_overflow(self, count: int) -> None:
        """Drop the FIFO (alignment is lost) and skip the sample index past the lost samples."""
        self._apply(self.addr, mpu.fifo_reset_sequence())
        self.fifo_overflows += 1
        now = self._clock()
        # the next sample to enter the FIFO is the first one after now
        k_next = max(self._k, self._k_base + math.floor((now - self._t_base) / self._period) + 1)
        lost = k_next - self._k
        self._seq = (self._seq + lost) & 0xFFFF
        self._k = k_next
        self._overflow_flag = True
        self._est_ref = None  # the number of lost samples is an estimate: restart the period estimate
        log.warning("%s: MPU6050 FIFO overflow (%d bytes queued; the reader fell behind): FIFO reset, about %d "
                    "samples lost", self.url, count, lost)
