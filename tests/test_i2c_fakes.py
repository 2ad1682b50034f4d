"""The register-level fakes behave like the datasheets say (the I2C tests rely on it)."""

from __future__ import annotations

import errno
import struct

import pytest
from smbus2 import i2c_msg

from drivers.chips import hmc5883l as hmc
from drivers.chips import mpu6050 as mpu
from drivers.chips import qmc5883l as qmc
from drivers.fakes import FakeClock, FakeHMC5883L, FakeI2CBus, FakeMPU6050, FakeQMC5883L


@pytest.fixture
def clock():
    return FakeClock()


def awake_fifo(bus, addr=0x68):
    bus.write_byte_data(addr, mpu.PWR_MGMT_1, 0x01)
    bus.write_byte_data(addr, mpu.CONFIG, 3)
    bus.write_byte_data(addr, mpu.SMPLRT_DIV, 9)
    bus.write_byte_data(addr, mpu.USER_CTRL, mpu.USER_CTRL_FIFO_EN)
    bus.write_byte_data(addr, mpu.INT_ENABLE, mpu.INT_FIFO_OFLOW)
    bus.write_byte_data(addr, mpu.FIFO_EN, 0x78)


def fifo_count(bus, addr=0x68):
    h, l = bus.read_i2c_block_data(addr, mpu.FIFO_COUNTH, 2)
    return (h << 8) | l


def test_missing_address_raises_oserror_like_smbus2(clock):
    bus = FakeI2CBus([FakeMPU6050(clock=clock)])
    with pytest.raises(OSError) as e:
        bus.read_byte_data(0x1E, 0x0A)
    assert e.value.errno == errno.EREMOTEIO
    with pytest.raises(ValueError):
        bus.read_i2c_block_data(0x68, 0x74, 33)  # the SMBus 32-byte limit


def test_mpu_power_on_state_is_asleep_and_produces_nothing(clock):
    dev = FakeMPU6050(clock=clock)
    bus = FakeI2CBus([dev])
    assert bus.read_byte_data(0x68, mpu.PWR_MGMT_1) == 0x40
    assert bus.read_byte_data(0x68, mpu.WHO_AM_I) == 0x68
    bus.write_byte_data(0x68, mpu.USER_CTRL, mpu.USER_CTRL_FIFO_EN)
    bus.write_byte_data(0x68, mpu.FIFO_EN, 0x78)
    clock.advance(1.0)
    assert fifo_count(bus) == 0
    assert dev.samples == 0
    assert bytes(bus.read_i2c_block_data(0x68, mpu.ACCEL_XOUT_H, 14)) == bytes(14)


def test_mpu_device_reset_reads_back_until_done_and_restores_defaults(clock):
    dev = FakeMPU6050(clock=clock, reset_time_s=0.05)
    bus = FakeI2CBus([dev])
    bus.write_byte_data(0x68, mpu.GYRO_CONFIG, 0x18)
    bus.write_byte_data(0x68, mpu.PWR_MGMT_1, 0x80)
    assert bus.read_byte_data(0x68, mpu.PWR_MGMT_1) & 0x80
    clock.advance(0.06)
    assert bus.read_byte_data(0x68, mpu.PWR_MGMT_1) == 0x40
    assert bus.read_byte_data(0x68, mpu.GYRO_CONFIG) == 0


def test_mpu_fifo_fills_at_sample_rate_in_register_order(clock):
    samples = iter([((1, 2, 3), (4, 5, 6)), ((7, 8, 9), (10, 11, 12))])
    dev = FakeMPU6050(clock=clock, source=samples, units="counts")
    bus = FakeI2CBus([dev])
    awake_fifo(bus)
    clock.advance(0.025)  # two samples at 100 Hz
    assert fifo_count(bus) == 24
    w, r = i2c_msg.write(0x68, [mpu.FIFO_R_W]), i2c_msg.read(0x68, 24)
    bus.i2c_rdwr(w, r)
    assert struct.unpack(">12h", bytes(r)) == (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12)
    assert fifo_count(bus) == 0
    # reading an empty FIFO repeats the last byte (RM, FIFO_R_W)
    assert bus.read_byte_data(0x68, mpu.FIFO_R_W) == 12


def test_mpu_fifo_overflow_drops_oldest_and_flags(clock):
    dev = FakeMPU6050(clock=clock)
    bus = FakeI2CBus([dev])
    awake_fifo(bus)
    clock.advance(2.0)
    assert fifo_count(bus) == 1024
    assert dev.overflows > 0
    assert bus.read_byte_data(0x68, mpu.INT_STATUS) & mpu.INT_FIFO_OFLOW
    assert bus.read_byte_data(0x68, mpu.INT_STATUS) == 0  # cleared by reading
    # FIFO_RESET acts only with FIFO_EN = 0
    bus.write_byte_data(0x68, mpu.USER_CTRL, mpu.USER_CTRL_FIFO_EN | mpu.USER_CTRL_FIFO_RESET)
    assert fifo_count(bus) == 1024
    bus.write_byte_data(0x68, mpu.USER_CTRL, mpu.USER_CTRL_FIFO_RESET)
    assert fifo_count(bus) == 0


def test_mpu_si_source_is_scaled_with_the_configured_range_and_saturates(clock):
    dev = FakeMPU6050(clock=clock, source=lambda t: ((0.0, 9.80665, 200.0), (1.0, 0.0, -100.0), 30.0))
    bus = FakeI2CBus([dev])
    awake_fifo(bus)
    bus.write_byte_data(0x68, mpu.ACCEL_CONFIG, 1 << 3)  # +-4 g: 8192 LSB/g
    bus.write_byte_data(0x68, mpu.GYRO_CONFIG, 3 << 3)
    clock.advance(0.015)
    acc, temp, gyr = mpu.unpack_motion(bytes(bus.read_i2c_block_data(0x68, mpu.ACCEL_XOUT_H, 14)))
    assert acc == (0, 8192, 32767)
    assert gyr[0] == round(1.0 / mpu.gyro_scale(3)) and gyr[2] == -32768
    assert float(mpu.temp_counts_to_c(temp)) == pytest.approx(30.0, abs=0.01)


def test_aux_magnetometer_only_visible_with_bypass(clock):
    mag = FakeHMC5883L(clock=clock)
    dev = FakeMPU6050(clock=clock, aux=[mag])
    bus = FakeI2CBus([dev])
    assert bus.visible() == [0x68]
    bus.write_byte_data(0x68, mpu.INT_PIN_CFG, 0x02)
    assert bus.visible() == [0x1E, 0x68]
    bus.write_byte_data(0x68, mpu.USER_CTRL, mpu.USER_CTRL_I2C_MST_EN)  # master on: bypass off
    assert bus.visible() == [0x68]


def test_hmc_identity_modes_rate_and_pointer_wrap(clock):
    field = [20.0, -10.0, 45.0]
    mag = FakeHMC5883L(clock=clock, source=lambda t: field)
    bus = FakeI2CBus([mag])
    assert bytes(bus.read_i2c_block_data(0x1E, hmc.ID_A, 3)) == b"H43"
    assert bus.read_byte_data(0x1E, hmc.MODE) == 0x01  # single mode at power-on
    clock.advance(1.0)
    bus.read_byte_data(0x1E, hmc.STATUS)
    assert mag.measurements == 0
    bus.write_byte_data(0x1E, hmc.CRA, 0x18)  # 75 Hz
    bus.write_byte_data(0x1E, hmc.MODE, 0x00)
    clock.advance(1.0)
    assert bus.read_byte_data(0x1E, hmc.STATUS) & hmc.STATUS_RDY  # state advances on bus access
    assert 70 <= mag.measurements <= 76
    xyz = hmc.unpack_xzy(bytes(bus.read_i2c_block_data(0x1E, hmc.DATA_X_H, 6)))
    assert xyz == tuple(round(v / 100 * 1090) for v in field)
    assert not bus.read_byte_data(0x1E, hmc.STATUS) & hmc.STATUS_RDY
    # the pointer re-points to X after the last data register
    assert bytes(bus.read_i2c_block_data(0x1E, hmc.DATA_X_H, 8))[6:] == bytes(bus.read_i2c_block_data(0x1E, 3, 2))


def test_hmc_data_lock_and_gain_change_lag(clock):
    mag = FakeHMC5883L(clock=clock, source=lambda t: (50.0, 0.0, 0.0))
    bus = FakeI2CBus([mag])
    bus.write_byte_data(0x1E, hmc.CRA, 0x18)
    bus.write_byte_data(0x1E, hmc.CRB, 5 << 5)  # 390 LSB/G
    bus.write_byte_data(0x1E, hmc.MODE, 0x00)
    clock.advance(2.0 / 75 + 1e-6)
    first = hmc.unpack_xzy(bytes(bus.read_i2c_block_data(0x1E, 3, 6)))
    assert first[0] == round(0.5 * 1090)  # the first result after a gain change keeps the old gain
    clock.advance(1.0 / 75)
    assert hmc.unpack_xzy(bytes(bus.read_i2c_block_data(0x1E, 3, 6)))[0] == round(0.5 * 390)
    # partial read: LOCK set until all six are read
    bus.read_i2c_block_data(0x1E, 3, 2)
    assert bus.read_byte_data(0x1E, hmc.STATUS) & hmc.STATUS_LOCK
    bus.read_i2c_block_data(0x1E, 5, 4)
    assert not bus.read_byte_data(0x1E, hmc.STATUS) & hmc.STATUS_LOCK


def test_hmc_overflow_reads_minus_4096(clock):
    mag = FakeHMC5883L(clock=clock, source=lambda t: (10.0, 500.0, 0.0))  # 5 G on Y: beyond +-1.3 G range
    bus = FakeI2CBus([mag])
    bus.write_byte_data(0x1E, hmc.CRA, 0x18)
    bus.write_byte_data(0x1E, hmc.MODE, 0x00)
    clock.advance(0.05)
    x, y, z = hmc.unpack_xzy(bytes(bus.read_i2c_block_data(0x1E, 3, 6)))
    assert y == -4096 and x == 109
    mag.source = lambda t: (10.0, 0.0, 0.0)
    mag.inject_overflow(1)
    clock.advance(1 / 75)
    assert hmc.unpack_xzy(bytes(bus.read_i2c_block_data(0x1E, 3, 6))) == (-4096, -4096, -4096)


def test_qmc_identity_needs_dummy_read_and_measures(clock):
    mag = FakeQMC5883L(clock=clock, source=lambda t: (30.0, -20.0, 10.0))
    bus = FakeI2CBus([mag])
    assert bus.read_byte_data(0x0D, qmc.CHIP_ID) == 0x00  # before the dummy read of 0x00
    bus.read_byte_data(0x0D, 0x00)
    assert (bus.read_byte_data(0x0D, 0x0C), bus.read_byte_data(0x0D, 0x0D)) == (0x01, 0xFF)
    clock.advance(1.0)
    bus.read_byte_data(0x0D, qmc.STATUS)
    assert mag.measurements == 0  # standby at power-on
    bus.write_byte_data(0x0D, qmc.CTRL1, qmc.ctrl1_value(rng=0, odr=2))
    clock.advance(0.5)
    st = bus.read_byte_data(0x0D, qmc.STATUS)
    assert 49 <= mag.measurements <= 51
    assert st & qmc.STATUS_DRDY and st & qmc.STATUS_DOR
    xyz = qmc.unpack_xyz(bytes(bus.read_i2c_block_data(0x0D, 0x00, 6)))
    assert xyz == (3600, -2400, 1200)  # 12000 LSB/G
    assert not bus.read_byte_data(0x0D, qmc.STATUS) & (qmc.STATUS_DRDY | qmc.STATUS_DOR)
    mag.source = lambda t: (300.0, 0.0, 0.0)  # 3 G > 2 G range
    clock.advance(0.011)
    assert bus.read_byte_data(0x0D, qmc.STATUS) & qmc.STATUS_OVL


def test_devices_record_writes(clock):
    mag = FakeQMC5883L(clock=clock)
    bus = FakeI2CBus([mag])
    bus.write_i2c_block_data(0x0D, 0x0B, [0x01])
    bus.write_byte_data(0x0D, 0x09, 0x1D)
    assert mag.writes == [(0x0B, 0x01), (0x09, 0x1D)]
    assert mag.writes_to(0x09) == [0x1D]
