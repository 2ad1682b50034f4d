"""The I2C transport against the register-level fakes: initialisation, identification, FIFO reading."""

from __future__ import annotations

import logging
import math
import os
import struct

import numpy as np
import pytest

from drivers.chips import mpu6050 as mpu
from drivers.errors import DeviceError, LinkLostError, PortBusyError, PortNotFoundError, PortPermissionError
from drivers.fakes import FakeClock, FakeHMC5883L, FakeI2CBus, FakeMPU6050, FakeQMC5883L
from drivers.formats import node_frame as nf
from drivers.formats.node_frame import NodeFrameDecoder
from drivers.transports import open_transport
from drivers.transports.i2c import MIN_POLL_S, I2CTransport, parse_url

G = 9.80665

# The MPU6050 writes a correct initialisation makes, in order (sensor-facts 1.8 / RM-MPU-6000A-00):
# reset, signal path reset, wake on the X-gyro PLL, DLPF 44 Hz, 100 Hz, +-2000 deg/s, +-8 g,
# bypass (master off, I2C_BYPASS_EN), FIFO reset with FIFO_EN = 0, FIFO on, overflow interrupt, accel+gyro.
EXPECTED_MPU_WRITES = [
    (0x6B, 0x80), (0x68, 0x07), (0x6B, 0x01), (0x1A, 0x03), (0x19, 0x09), (0x1B, 0x18), (0x1C, 0x10),
    (0x6A, 0x00), (0x37, 0x02),
    (0x38, 0x00), (0x23, 0x00), (0x6A, 0x00), (0x6A, 0x04), (0x6A, 0x40), (0x38, 0x10), (0x23, 0x78),
]
# HMC5883L: CRA 2-sample average at 75 Hz, CRB gain 1090 LSB/G, continuous mode
EXPECTED_HMC_WRITES = [(0x00, 0x38), (0x01, 0x20), (0x02, 0x00)]
# QMC5883L (ArduPilot): SET/RESET period, two undocumented registers, CTRL1 continuous 100 Hz OSR 512 2 G
EXPECTED_QMC_WRITES = [(0x0B, 0x01), (0x20, 0x40), (0x21, 0x01), (0x09, 0x09)]


class CountingSource:
    """Accel/gyro that change every sample, so each decoded sample names the sample it came from."""

    def __init__(self):
        self.n = 0

    def __call__(self, t):
        i = self.n
        self.n += 1
        k = i % 1000
        return (0.01 * k, -0.5, G), (0.001 * k, 0.2, -0.1), 24.0


class Board:
    def __init__(self, mag="hmc", behind_mpu=True, who_am_i=0x68, url="i2c:1", mpu_source=None,
                 mag_source=None, reset_time_s=0.02, clock_error=0.0):
        self.clock = FakeClock()
        self.mag = None
        if mag == "hmc":
            self.mag = FakeHMC5883L(clock=self.clock, source=mag_source)
        elif mag == "qmc":
            self.mag = FakeQMC5883L(clock=self.clock, source=mag_source)
        aux = [self.mag] if self.mag is not None and behind_mpu else []
        self.mpu = FakeMPU6050(clock=self.clock, who_am_i=who_am_i, aux=aux, source=mpu_source,
                               reset_time_s=reset_time_s, clock_error=clock_error)
        self.bus = FakeI2CBus([self.mpu])
        if self.mag is not None and not behind_mpu:
            self.bus.add(self.mag)
        self.opened_with = []
        self.t = I2CTransport(url, bus_factory=self._factory, clock=self.clock, sleep=self.clock.sleep)
        self.dec = NodeFrameDecoder()

    def _factory(self, bus):
        self.opened_with.append(bus)
        self.bus.closed = False
        return self.bus

    def samples(self, seconds, timeout=0.1):
        out = []
        end = self.clock.now + seconds
        while self.clock.now < end:
            data, t_host = self.t.read(timeout)
            out += self.dec.feed(data, t_host)
        return out


def test_initialisation_sequence_matches_the_datasheet():
    b = Board()
    b.t.open()
    assert b.mpu.writes == EXPECTED_MPU_WRITES
    assert b.mag.writes == EXPECTED_HMC_WRITES
    assert b.t.magnetometer == "hmc5883l" and b.t.who_am_i == 0x68
    assert b.opened_with == [1]
    # the waits were honoured: reset polling + 100 ms, signal path reset 100 ms, gyro start-up 60 ms
    assert sum(b.clock.sleeps) >= 0.02 + 0.1 + 0.1 + 0.06
    assert b.mpu.regs[mpu.PWR_MGMT_1] == 0x01 and not b.mpu.asleep


def test_ranges_and_gain_from_the_url():
    b = Board(url="i2c:/dev/i2c-1?gyro_dps=500&accel_g=4&mag_gain=5&node_id=7")
    b.t.open()
    assert b.opened_with == ["/dev/i2c-1"]
    assert b.mpu.writes_to(mpu.GYRO_CONFIG) == [0x08]
    assert b.mpu.writes_to(mpu.ACCEL_CONFIG) == [0x08]
    assert b.mag.writes_to(0x01) == [0xA0]
    s = b.samples(0.1)
    assert s and all(x.node_id == 7 for x in s)
    assert s[-1].acc[2] == pytest.approx(G, abs=2 * 4 * G / 32768)


def test_keyword_options_override_the_url():
    b = Board()
    b.t = I2CTransport("i2c:1?gyro_dps=250", bus_factory=b._factory, clock=b.clock, sleep=b.clock.sleep,
                       gyro_dps=1000, accel_g=16, mag_gain=None)
    b.t.open()
    assert b.mpu.writes_to(mpu.GYRO_CONFIG) == [0x10]
    assert b.mpu.writes_to(mpu.ACCEL_CONFIG) == [0x18]
    assert b.mag.writes_to(0x01) == [0x20]  # None leaves the default
    for bad in ({"accel_g": 3}, {"speed": 1}, {"gyro_dps": "fast"}, {"mag": "ak8963"}):
        with pytest.raises(ValueError):
            I2CTransport("i2c:1", **bad)


def test_missing_chip_is_a_clear_device_error():
    b = Board(mag=None)
    b.bus.devices.clear()
    with pytest.raises(DeviceError, match=r"no MPU6050 answers at 0x68 on /dev/i2c-1.*AD0"):
        b.t.open()
    assert not b.t.is_open and b.bus.closed


def test_address_held_by_a_kernel_driver():
    import errno

    b = Board()

    def busy(*a, **k):
        raise OSError(errno.EBUSY, "Device or resource busy")

    b.bus.read_byte_data = busy
    with pytest.raises(PortBusyError, match="kernel driver"):
        b.t.open()


def test_wrong_address_is_a_missing_chip():
    b = Board(url="i2c:1?mpu=0x69")
    with pytest.raises(DeviceError, match="0x69"):
        b.t.open()


@pytest.mark.parametrize("who,name", [(0x70, "MPU-6500"), (0x71, "MPU-9250"), (0x98, "ICM-20689")])
def test_wrong_who_am_i_names_the_value_and_the_lookalike(who, name):
    b = Board(who_am_i=who)
    with pytest.raises(DeviceError) as e:
        b.t.open()
    msg = str(e.value)
    assert f"WHO_AM_I=0x{who:02X}" in msg and name in msg and "0x68" in msg
    assert b.mpu.writes == []  # nothing written to a chip that is not an MPU6050


def test_unknown_who_am_i():
    b = Board(who_am_i=0x42)
    with pytest.raises(DeviceError, match="0x42.*not a known InvenSense chip"):
        b.t.open()


def test_reset_that_never_completes():
    b = Board(reset_time_s=10.0)
    with pytest.raises(DeviceError, match="DEVICE_RESET did not clear"):
        b.t.open()


def test_hmc_behind_the_mpu_needs_bypass_and_is_found():
    b = Board()
    assert b.bus.visible() == [0x68]
    b.t.open()
    assert b.bus.visible() == [0x1E, 0x68]


def test_qmc5883l_board():
    field = (25.0, -8.0, 40.0)
    b = Board(mag="qmc", behind_mpu=False, mag_source=lambda t: field)
    b.t.open()
    assert b.t.magnetometer == "qmc5883l"
    assert b.mag.writes == EXPECTED_QMC_WRITES
    s = b.samples(0.5)
    fresh = [x for x in s if x.mag is not None]
    assert len(fresh) >= 0.9 * len(s)  # 100 Hz magnetometer
    assert all(x.flags & nf.FLAG_MAG_QMC for x in s)
    assert fresh[-1].mag == pytest.approx(field, abs=100 / 12000)


def test_qmc5883l_range_8_gauss():
    b = Board(mag="qmc", url="i2c:1?qmc_range=8", mag_source=lambda t: (25.0, -8.0, 40.0))
    b.t.open()
    assert b.mag.writes_to(0x09) == [0x19]
    s = [x for x in b.samples(0.3) if x.mag is not None]
    assert s[-1].mag == pytest.approx((25.0, -8.0, 40.0), abs=100 / 3000)


def test_six_axis_board_warns_and_sends_no_magnetometer(caplog):
    b = Board(mag=None)
    with caplog.at_level(logging.WARNING, logger="drivers.transports.i2c"):
        b.t.open()
    assert b.t.magnetometer == "none"
    assert "6-axis" in caplog.text
    s = b.samples(0.3)
    assert len(s) >= 25
    assert all(x.mag is None and not x.flags & nf.FLAG_MAG_FRESH for x in s)


def test_explicit_magnetometer_that_is_missing():
    b = Board(mag=None, url="i2c:1?mag=hmc5883l")
    with pytest.raises(DeviceError, match="no HMC5883L"):
        b.t.open()
    b = Board(mag="hmc", url="i2c:1?mag=qmc5883l")
    with pytest.raises(DeviceError, match="no QMC5883L"):
        b.t.open()


def test_mag_none_skips_the_probe():
    b = Board(mag="hmc", url="i2c:1?mag=none")
    b.t.open()
    assert b.t.magnetometer == "none" and b.mag.writes == []


def test_frames_decode_to_the_fakes_data_in_si():
    src = CountingSource()
    field = (18.0, 4.0, -43.0)
    b = Board(mpu_source=src, mag_source=lambda t: field)
    b.t.open()
    s = b.samples(1.0)
    assert 95 <= len(s) <= 101
    acc_lsb, gyr_lsb = 8 * G / 32768, math.radians(2000) / 32768
    ks = [round(x.acc[0] / 0.01) for x in s]
    assert np.all(np.diff(ks) == 1)  # every sample, in order, none lost or repeated
    for x, k in zip(s, ks):
        assert x.acc == pytest.approx((0.01 * k, -0.5, G), abs=acc_lsb)
        assert x.gyr == pytest.approx((0.001 * k, 0.2, -0.1), abs=gyr_lsb)
        assert x.temp == pytest.approx(24.0, abs=0.01)
    assert np.diff([x.seq for x in s]).tolist() == [1] * (len(s) - 1)
    assert np.diff([x.t_dev for x in s]) == pytest.approx(0.01, abs=2e-6)
    assert abs(s[-1].t_dev - s[-1].t_host) < 0.05  # device time is on the host clock
    fresh = [x for x in s if x.mag is not None]
    assert 65 <= len(fresh) <= 80  # 75 Hz against 100 Hz
    assert fresh[-1].mag == pytest.approx(field, abs=100 / 1090)
    assert b.dec.stats.crc_errors == 0 and b.dec.stats.seq_gaps == 0


def test_frame_bytes_carry_the_chip_registers_verbatim():
    b = Board(mpu_source=lambda t: ((1.0, 2.0, 3.0), (0.1, 0.2, 0.3), 20.0), mag_source=lambda t: (10.0, 20.0, 30.0))
    b.t.open()
    frames = b""
    while len(frames) < 10 * nf.IMU_FRAME_SIZE:
        frames += b.t.read(0.1)[0]
    assert len(frames) % nf.IMU_FRAME_SIZE == 0
    raw_motion = bytes(b.mpu.regs[0x3B:0x49])
    last = frames[-nf.IMU_FRAME_SIZE:]
    assert last[:2] == nf.SYNC
    assert struct.unpack("<H", last[33:35])[0] == nf.crc16_ccitt_false(last[2:33])
    ax, ay, az, _t, gx, gy, gz = struct.unpack(">7h", last[11:25])
    rax, ray, raz, _rt, rgx, rgy, rgz = struct.unpack(">7h", raw_motion)
    assert (ax, ay, az, gx, gy, gz) == (rax, ray, raz, rgx, rgy, rgz)
    # the magnetometer's X, Z, Y registers as the chip holds them
    held = [f for f in (frames[i:i + 35] for i in range(0, len(frames), 35)) if f[31] & nf.FLAG_MAG_FRESH]
    assert held[-1][25:31] == bytes(b.mag.regs[3:9])
    assert nf.unpack_fs(last[32]) == (2, 3, 1)


def test_fifo_overflow_is_recovered_and_counted(caplog):
    src = CountingSource()
    b = Board(mpu_source=src)
    b.t.open()
    before = b.samples(0.2)
    b.clock.advance(2.0)  # the reader stalls: 200 samples into a 1024-byte FIFO
    with caplog.at_level(logging.WARNING, logger="drivers.transports.i2c"):
        after = b.samples(0.5)
    assert b.t.fifo_overflows == 1 and b.mpu.overflows > 0
    assert "FIFO overflow" in caplog.text
    assert after[0].flags & nf.FLAG_FIFO_OVERFLOW
    assert not any(x.flags & nf.FLAG_FIFO_OVERFLOW for x in after[1:])
    # the gap shows as lost frames and in device time; about 2 s worth
    assert 180 <= b.dec.stats.lost_frames <= 220
    assert after[0].t_dev - before[-1].t_dev == pytest.approx(2.0, abs=0.05)
    assert after[0].seq - before[-1].seq == pytest.approx(200, abs=20)
    # after the reset the frames are aligned again: every sample decodes to consecutive source values
    ks = [round(x.acc[0] / 0.01) for x in after]
    assert np.all(np.diff(ks) == 1)
    assert all(x.acc[1] == pytest.approx(-0.5, abs=0.01) for x in after)


@pytest.mark.parametrize("error", [0.02, -0.03])
def test_device_time_follows_a_chip_clock_that_is_off_nominal(error):
    b = Board(clock_error=error)
    b.t.open()
    s = b.samples(12.0)
    true_period = 0.01 / (1 + error)
    assert b.t.sample_period_s == pytest.approx(true_period, rel=2e-3)
    late = np.diff([x.t_dev for x in s[-200:]])
    assert late == pytest.approx(true_period, rel=2e-3, abs=2e-6)
    assert np.all(np.diff([x.t_dev for x in s]) > 0.009)  # no jump when the estimate changes
    # once estimated, device time keeps pace with the host clock instead of drifting by the clock error
    # (2-3% of 5 s = 0.1-0.15 s); the offset gathered before the estimate stays (no jumps in t_dev)
    offset = [x.t_host - x.t_dev for x in s]
    assert abs(offset[-1] - offset[-300]) < 0.012


def test_implausible_period_estimate_is_ignored():
    b = Board(clock_error=0.10)  # beyond the +-4% a working chip shows
    b.t.open()
    b.samples(7.0)
    assert b.t.sample_period_s == 0.01


def test_fifo_nearly_full_is_reset_before_it_overflows():
    b = Board()
    b.t.open()
    b.samples(0.05)
    b.clock.advance(0.84)  # 84 samples = 1008 bytes: within 3 frames of 1024
    s = b.samples(0.2)
    assert b.t.fifo_overflows == 1 and b.mpu.overflows == 0
    assert s and s[0].flags & nf.FLAG_FIFO_OVERFLOW


def test_long_bursts_use_i2c_rdwr():
    b = Board()
    b.t.open()
    b.clock.advance(0.1)  # 10 frames = 120 bytes, over the 32-byte SMBus limit
    data, _ = b.t.read(0.1)
    assert len(data) // nf.IMU_FRAME_SIZE >= 9


def test_reading_sleeps_between_polls_and_never_spins():
    b = Board()
    b.t.open()
    b.clock.sleeps.clear()
    transfers = b.bus.transfers
    b.samples(1.0)
    polls = len(b.clock.sleeps)
    assert 80 <= polls <= 120  # about one poll per 10 ms sample period
    assert min(b.clock.sleeps) >= MIN_POLL_S
    assert b.bus.transfers - transfers < 10 * polls


def test_read_times_out_when_no_data_comes():
    b = Board()
    b.t.open()
    b.mpu.regs[mpu.PWR_MGMT_1] = 0x40  # the chip fell asleep (brown-out)
    b.mpu._restart_schedule()
    b.t.read(0.05)
    t0 = b.clock.now
    data, t_host = b.t.read(0.1)
    assert data == b""
    assert b.clock.now - t0 == pytest.approx(0.1, abs=0.012)
    assert t_host == b.clock.now


def test_unplugged_chip_raises_link_lost_and_reopens():
    b = Board()
    b.t.open()
    b.samples(0.05)
    b.mpu.present = False
    with pytest.raises(LinkLostError):
        b.t.read(0.1)
    assert not b.t.is_open
    b.mpu.present = True
    b.t.open()
    assert b.samples(0.1)


def test_close_from_another_thread_during_a_read_is_a_link_loss():
    b = Board()
    b.t.open()
    b.samples(0.05)
    real = b.bus.read_i2c_block_data

    def closing(*args, **kw):  # the transport is closed while a poll is under way
        b.t.close()
        return real(*args, **kw)

    b.bus.read_i2c_block_data = closing
    b.clock.advance(0.05)
    with pytest.raises(LinkLostError, match="closed"):
        b.t.read(0.1)


def test_bus_open_errors():
    def missing(bus):
        raise FileNotFoundError(2, "No such file or directory")

    def denied(bus):
        raise PermissionError(13, "Permission denied")

    with pytest.raises(PortNotFoundError, match="/dev/i2c-3"):
        I2CTransport("i2c:3", bus_factory=missing).open()
    with pytest.raises(PortPermissionError, match="i2c' group"):
        I2CTransport("i2c:1", bus_factory=denied).open()


@pytest.mark.parametrize("url", ["i2c:", "i2c:x", "i2c:1?foo=1", "i2c:1?mpu=0x50", "i2c:1?gyro_dps=300",
                                 "i2c:1?accel_g=3", "i2c:1?mag_gain=9", "i2c:1?mag=ak8963", "i2c:1?node_id=300",
                                 "i2c:1?qmc_range=4", "i2c:1?gyro_dps=fast"])
def test_bad_urls(url):
    with pytest.raises(ValueError):
        parse_url(url)


def test_url_defaults_and_registry():
    bus, opts = parse_url("i2c:1")
    assert bus == 1
    assert opts == {"mpu": 0x68, "mag": "auto", "gyro_dps": 2000, "accel_g": 8, "mag_gain": 1, "qmc_range": 2,
                    "node_id": 0}
    b = Board()
    t = open_transport("i2c:1", bus_factory=b._factory, clock=b.clock, sleep=b.clock.sleep)
    assert isinstance(t, I2CTransport)
    t.open()
    t.close()
    t.close()
    assert b.bus.closed


def test_hmc_overflow_reaches_the_decoder_as_no_sample():
    b = Board()
    b.t.open()
    b.samples(0.1)
    b.mag.inject_overflow(1)
    s = b.samples(0.1)
    over = [x for x in s if x.flags & nf.FLAG_MAG_OVERFLOW]
    assert len(over) == 1 and over[0].mag is None
    assert b.dec.stats.mag_overflows == 1


@pytest.mark.hardware
@pytest.mark.skipif(not os.environ.get("HMCS_TEST_I2C_BUS"), reason="set HMCS_TEST_I2C_BUS=N to test a real bus")
def test_real_bus():
    bus = os.environ["HMCS_TEST_I2C_BUS"]
    t = I2CTransport(f"i2c:{bus}")
    t.open()
    try:
        dec = NodeFrameDecoder()
        s = []
        for _ in range(20):
            data, t_host = t.read(0.1)
            s += dec.feed(data, t_host)
    finally:
        t.close()
    assert len(s) >= 150  # 2 s at 100 Hz
    assert dec.stats.crc_errors == 0
    acc = np.mean([x.acc for x in s], axis=0)
    assert np.linalg.norm(acc) == pytest.approx(G, rel=0.15)  # at rest: gravity
