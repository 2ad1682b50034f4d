"""Chip scaling and register maps against the datasheet tables (values typed in from the datasheets)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from drivers.chips import hmc5883l as hmc
from drivers.chips import mpu6050 as mpu
from drivers.chips import qmc5883l as qmc
from drivers.chips.registers import to_pairs

G = 9.80665

# PS-MPU-6000A-00 rev 3.4, sections 6.1 and 6.2
GYRO_TABLE = {250: (0, 131.0), 500: (1, 65.5), 1000: (2, 32.8), 2000: (3, 16.4)}
ACCEL_TABLE = {2: (0, 16384), 4: (1, 8192), 8: (2, 4096), 16: (3, 2048)}
# HMC5883L datasheet table 9
HMC_GAIN_TABLE = {0: 1370, 1: 1090, 2: 820, 3: 660, 4: 440, 5: 390, 6: 330, 7: 230}


@pytest.mark.parametrize("range_dps", sorted(GYRO_TABLE))
def test_gyro_every_full_scale_range(range_dps):
    code, lsb = GYRO_TABLE[range_dps]
    assert mpu.gyro_fs_sel(range_dps) == code
    # one datasheet sensitivity's worth of counts is 1 deg/s, on both signs, per axis
    out = mpu.gyro_counts_to_rad_s([lsb * 10, -lsb * 10, 0], code)
    assert out == pytest.approx([math.radians(10), -math.radians(10), 0.0], rel=1e-12)
    # full scale: int16 max is the range (the datasheet's sensitivities are rounded to 3 digits)
    full = math.degrees(mpu.gyro_counts_to_rad_s(32767, code))
    assert full == pytest.approx(range_dps, rel=0.01)


@pytest.mark.parametrize("range_g", sorted(ACCEL_TABLE))
def test_accel_every_full_scale_range(range_g):
    code, lsb = ACCEL_TABLE[range_g]
    assert mpu.accel_afs_sel(range_g) == code
    assert mpu.accel_counts_to_m_s2(lsb, code) == pytest.approx(G, rel=1e-12)
    assert mpu.accel_counts_to_m_s2(-32768, code) == pytest.approx(-range_g * G, rel=1e-12)


def test_accel_scale_matches_linux_kernel_table():
    # inv_mpu_core.c accel scales in um/s^2 per LSB (truncated): 598, 1196, 2392, 4785
    for code, kernel in enumerate((598, 1196, 2392, 4785)):
        assert mpu.accel_scale(code) * 1e6 == pytest.approx(kernel, rel=2e-3)


def test_temperature_formula():
    # PS 6.3: -521 LSB at 35 C; 340 LSB per C
    assert float(mpu.temp_counts_to_c(-521)) == pytest.approx(35.0, abs=0.01)
    assert float(mpu.temp_counts_to_c(-521 + 340)) == pytest.approx(36.0, abs=0.01)


def test_bad_codes_raise_value_error():
    for call in (lambda: mpu.gyro_fs_sel(300), lambda: mpu.accel_afs_sel(3), lambda: mpu.gyro_scale(4),
                 lambda: mpu.accel_scale(-1), lambda: hmc.mag_scale(8), lambda: qmc.mag_scale(2),
                 lambda: qmc.range_code(4), lambda: hmc.cra_value(3), lambda: mpu.sample_rate_hz(8, 0),
                 lambda: mpu.config_sequence(4, 0), lambda: qmc.ctrl1_value(rng=2)):
        with pytest.raises(ValueError):
            call()


def test_motion_burst_order_is_accel_temp_gyro_big_endian():
    buf = struct.pack(">7h", 1, -2, 3, -521, 400, -500, 600)
    assert mpu.unpack_motion(buf) == ((1, -2, 3), -521, (400, -500, 600))
    assert buf[:2] == b"\x00\x01"  # big-endian
    fifo = struct.pack(">6h", 7, 8, -9, 10, -11, 12)
    assert mpu.unpack_fifo_accel_gyro(fifo) == ((7, 8, -9), (10, -11, 12))
    with pytest.raises(ValueError):
        mpu.unpack_motion(buf[:12])


def test_sample_rate_settings_for_100_hz():
    assert mpu.sample_rate_hz(3, 9) == 100.0  # DLPF on: 1 kHz / 10
    assert mpu.sample_rate_hz(0, 79) == 100.0  # DLPF off: 8 kHz / 80
    assert mpu.DLPF_BANDWIDTH_HZ[3] == (44, 42)


def test_mpu_register_addresses_and_reset_values():
    # RM-MPU-6000A-00 rev 4.2
    assert (mpu.SMPLRT_DIV, mpu.CONFIG, mpu.GYRO_CONFIG, mpu.ACCEL_CONFIG) == (0x19, 0x1A, 0x1B, 0x1C)
    assert (mpu.FIFO_EN, mpu.INT_PIN_CFG, mpu.INT_ENABLE, mpu.INT_STATUS) == (0x23, 0x37, 0x38, 0x3A)
    assert (mpu.ACCEL_XOUT_H, mpu.TEMP_OUT_H, mpu.GYRO_XOUT_H) == (0x3B, 0x41, 0x43)
    assert (mpu.USER_CTRL, mpu.PWR_MGMT_1, mpu.FIFO_COUNTH, mpu.FIFO_R_W, mpu.WHO_AM_I) == (
        0x6A, 0x6B, 0x72, 0x74, 0x75)
    assert mpu.RESET_VALUES == {0x6B: 0x40, 0x75: 0x68}
    assert mpu.INT_PIN_CFG_I2C_BYPASS_EN == 0x02  # bit 1, not bit 2
    assert mpu.FIFO_EN_ACCEL_GYRO == 0x78


def test_mpu_sequences_follow_the_recommended_init():
    assert to_pairs(mpu.reset_sequence()) == [(0x6B, 0x80), (0x68, 0x07)]
    assert to_pairs(mpu.config_sequence(3, 2)) == [(0x6B, 0x01), (0x1A, 0x03), (0x19, 0x09), (0x1B, 0x18),
                                                    (0x1C, 0x10)]
    assert to_pairs(mpu.config_sequence(2, 1)) == [(0x6B, 0x01), (0x1A, 0x03), (0x19, 0x09), (0x1B, 0x10),
                                                    (0x1C, 0x08)]
    bypass = dict(to_pairs(mpu.bypass_sequence()))
    assert bypass[0x37] & 0x02 and not bypass[0x6A] & 0x20
    fifo = to_pairs(mpu.fifo_reset_sequence())
    # FIFO_RESET is written while USER_CTRL.FIFO_EN is 0, the FIFO enabled afterwards, FIFO_EN last
    i_reset = fifo.index((0x6A, 0x04))
    assert (0x6A, 0x40) in fifo[i_reset + 1:]
    assert fifo[-1] == (0x23, 0x78)
    assert all(w.reason for w in mpu.config_sequence(3, 2) + mpu.fifo_reset_sequence())


def test_who_am_i_lookalikes():
    assert mpu.identify(0x68) == "MPU-6000/6050/9150"
    assert mpu.identify(0x70) == "MPU-6500"
    assert mpu.identify(0x71) == "MPU-9250"
    assert mpu.identify(0x98) == "ICM-20689"
    assert mpu.identify(0x34) is None  # i2cdevlib's getDeviceID() value, not a register reading


@pytest.mark.parametrize("gn", sorted(HMC_GAIN_TABLE))
def test_hmc_every_gain(gn):
    lsb = HMC_GAIN_TABLE[gn]
    out = hmc.counts_to_ut([lsb, -lsb // 2, 0], gn)
    assert out == pytest.approx([100.0, -100.0 * (lsb // 2) / lsb, 0.0])
    assert hmc.crb_value(gn) == gn << 5


def test_hmc_axis_order_is_x_z_y_big_endian():
    buf = struct.pack(">3h", 100, -300, 200)  # registers X, Z, Y
    assert hmc.unpack_xzy(buf) == (100, 200, -300)
    assert hmc.unpack_xzy(bytes([0x00, 0x01, 0xFF, 0xFE, 0x00, 0x02])) == (1, 2, -2)


def test_hmc_overflow_is_no_sample():
    xyz = hmc.unpack_xzy(struct.pack(">3h", -4096, 5, 6))
    assert hmc.is_overflow(xyz)
    assert hmc.counts_to_ut(xyz, 1) is None
    assert not hmc.is_overflow((-2048, 2047, 0))
    assert hmc.counts_to_ut((-2048, 2047, 0), 1) is not None


def test_hmc_registers_and_init_sequence():
    assert (hmc.ADDRESS, hmc.CRA, hmc.CRB, hmc.MODE, hmc.DATA_X_H, hmc.STATUS, hmc.ID_A) == (
        0x1E, 0, 1, 2, 3, 9, 10)
    assert hmc.IDENTITY == bytes([0x48, 0x34, 0x33])
    assert hmc.is_identity(b"H43") and not hmc.is_identity(b"H44") and not hmc.is_identity(b"")
    assert hmc.cra_value(1, 4) == 0x10  # the power-on default: 1 sample, 15 Hz, normal
    assert hmc.cra_value(2, 6) == 0x38  # RTIMULib: 2 samples, 75 Hz
    assert hmc.cra_value(8, 4, hmc.MS_POSITIVE_BIAS) == 0x71  # the self-test setting (datasheet p.19)
    assert to_pairs(hmc.init_sequence(1)) == [(0x00, 0x38), (0x01, 0x20), (0x02, 0x00)]
    assert to_pairs(hmc.init_sequence(5))[1] == (0x01, 0xA0)
    assert hmc.DATA_RATE_HZ[hmc.DO_75HZ] == 75.0


@pytest.mark.parametrize("rng,lsb", [(0, 12000), (1, 3000)])
def test_qmc_scaling(rng, lsb):
    assert qmc.counts_to_ut([lsb, -lsb, lsb // 2], rng) == pytest.approx([100.0, -100.0, 50.0])
    assert qmc.range_code((2, 8)[rng]) == rng


def test_qmc_data_is_x_y_z_little_endian():
    buf = struct.pack("<3h", 1000, -2000, 3000)
    assert qmc.unpack_xyz(buf) == (1000, -2000, 3000)
    assert qmc.unpack_xyz(bytes([0x01, 0x00, 0xFE, 0xFF, 0x00, 0x01])) == (1, -2, 256)
    # the same bytes read as an HMC5883L would be wrong: the formats really differ
    assert hmc.unpack_xzy(buf) != qmc.unpack_xyz(buf)


def test_qmc_registers_identity_and_init():
    assert (qmc.ADDRESS, qmc.STATUS, qmc.CTRL1, qmc.CTRL2, qmc.SET_RESET_PERIOD) == (0x0D, 0x06, 0x09, 0x0A, 0x0B)
    assert (qmc.STATUS_DRDY, qmc.STATUS_OVL, qmc.STATUS_DOR) == (1, 2, 4)
    assert qmc.is_identity(0x01, 0xFF)
    assert not qmc.is_identity(0x00, 0xFF) and not qmc.is_identity(0x01, 0x00)
    # ArduPilot's CONF1: continuous | 100 Hz | OSR 512 | 8 G
    assert qmc.ctrl1_value(rng=1, odr=2, osr=0) == 0x19
    assert to_pairs(qmc.init_sequence(1)) == [(0x0B, 0x01), (0x20, 0x40), (0x21, 0x01), (0x09, 0x19)]
    assert to_pairs(qmc.init_sequence())[-1] == (0x09, 0x09)  # default 2 G


def test_scaling_is_vectorised():
    counts = np.arange(-6, 6).reshape(4, 3) * 100
    out = mpu.gyro_counts_to_rad_s(counts, 3)
    assert out.shape == (4, 3)
    assert out[1, 2] == pytest.approx(math.radians(counts[1, 2] / 16.4))
