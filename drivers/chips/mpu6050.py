"""InvenSense MPU-6050 register map, initialisation and scaling (PS-MPU-6000A-00 rev 3.4, sections 6.1-6.3).

Raw registers are big-endian int16; the 14-byte burst from ACCEL_XOUT_H (0x3B) is
``ax ay az temp gx gy gz``.

Register addresses and bits follow the register map RM-MPU-6000A-00 rev 4.2 (cross-checked with the
Linux ``inv_mpu6050`` driver and i2cdevlib). Every register resets to 0x00 except PWR_MGMT_1 (0x40:
asleep) and WHO_AM_I (0x68), so a freshly powered chip produces no data until it is woken.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from drivers.chips.registers import RegWrite

STANDARD_GRAVITY = 9.80665  # m/s^2

#: FS_SEL (GYRO_CONFIG[4:3]) -> full-scale range in deg/s
GYRO_RANGE_DPS = {0: 250, 1: 500, 2: 1000, 3: 2000}
#: FS_SEL -> sensitivity in LSB per deg/s
GYRO_LSB_PER_DPS = {0: 131.0, 1: 65.5, 2: 32.8, 3: 16.4}
#: AFS_SEL (ACCEL_CONFIG[4:3]) -> full-scale range in g
ACCEL_RANGE_G = {0: 2, 1: 4, 2: 8, 3: 16}
#: AFS_SEL -> sensitivity in LSB per g
ACCEL_LSB_PER_G = {0: 16384.0, 1: 8192.0, 2: 4096.0, 3: 2048.0}

TEMP_LSB_PER_C = 340.0
TEMP_OFFSET_C = 36.53


def gyro_fs_sel(range_dps: int) -> int:
    """FS_SEL code for a gyroscope range given in deg/s (250, 500, 1000 or 2000)."""
    for code, rng in GYRO_RANGE_DPS.items():
        if rng == range_dps:
            return code
    raise ValueError(f"gyro range must be one of {sorted(GYRO_RANGE_DPS.values())} deg/s, got {range_dps!r}")


def accel_afs_sel(range_g: int) -> int:
    """AFS_SEL code for an accelerometer range given in g (2, 4, 8 or 16)."""
    for code, rng in ACCEL_RANGE_G.items():
        if rng == range_g:
            return code
    raise ValueError(f"accel range must be one of {sorted(ACCEL_RANGE_G.values())} g, got {range_g!r}")


def gyro_scale(fs_sel: int) -> float:
    """rad/s per LSB for FS_SEL ``fs_sel``."""
    if fs_sel not in GYRO_LSB_PER_DPS:
        raise ValueError(f"FS_SEL must be 0..3, got {fs_sel!r}")
    return math.radians(1.0) / GYRO_LSB_PER_DPS[fs_sel]


def accel_scale(afs_sel: int) -> float:
    """m/s^2 per LSB for AFS_SEL ``afs_sel``."""
    if afs_sel not in ACCEL_LSB_PER_G:
        raise ValueError(f"AFS_SEL must be 0..3, got {afs_sel!r}")
    return STANDARD_GRAVITY / ACCEL_LSB_PER_G[afs_sel]


def gyro_counts_to_rad_s(counts, fs_sel: int) -> np.ndarray:
    """Gyroscope counts (any shape) to rad/s."""
    return np.asarray(counts, dtype=float) * gyro_scale(fs_sel)


def accel_counts_to_m_s2(counts, afs_sel: int) -> np.ndarray:
    """Accelerometer counts (any shape) to m/s^2."""
    return np.asarray(counts, dtype=float) * accel_scale(afs_sel)


def temp_counts_to_c(counts) -> float | np.ndarray:
    """TEMP_OUT counts to degrees Celsius (RM section 4.18)."""
    return np.asarray(counts, dtype=float) / TEMP_LSB_PER_C + TEMP_OFFSET_C


# --- I2C addresses --------------------------------------------------------------------------------
ADDRESS_AD0_LOW = 0x68
ADDRESS_AD0_HIGH = 0x69

# --- register addresses (RM rev 4.2) ----------------------------------------------------------------
SMPLRT_DIV = 0x19  # sample rate = gyro output rate / (1 + SMPLRT_DIV)
CONFIG = 0x1A  # [5:3] EXT_SYNC_SET, [2:0] DLPF_CFG
GYRO_CONFIG = 0x1B  # [4:3] FS_SEL
ACCEL_CONFIG = 0x1C  # [4:3] AFS_SEL
FIFO_EN = 0x23
I2C_MST_CTRL = 0x24
INT_PIN_CFG = 0x37
INT_ENABLE = 0x38
INT_STATUS = 0x3A  # cleared by reading it (INT_RD_CLEAR = 0)
ACCEL_XOUT_H = 0x3B  # 0x3B..0x40 accel, 0x41..0x42 temp, 0x43..0x48 gyro
TEMP_OUT_H = 0x41
GYRO_XOUT_H = 0x43
EXT_SENS_DATA_00 = 0x49
SIGNAL_PATH_RESET = 0x68
USER_CTRL = 0x6A
PWR_MGMT_1 = 0x6B
PWR_MGMT_2 = 0x6C
FIFO_COUNTH = 0x72  # reading H latches both bytes; 2-byte burst is fine
FIFO_R_W = 0x74  # reading an empty FIFO repeats the last byte: check FIFO_COUNT first
WHO_AM_I = 0x75

#: power-on values of the registers that are not 0x00 (RM: "0x00 for all registers other than" 107 and 117)
RESET_VALUES = {PWR_MGMT_1: 0x40, WHO_AM_I: 0x68}

# --- bit fields ------------------------------------------------------------------------------------
FS_SHIFT = 3  # GYRO_CONFIG / ACCEL_CONFIG [4:3]
DLPF_CFG_MASK = 0x07
#: DLPF_CFG -> gyro output rate, Hz (RM section 4.3: 8 kHz with the DLPF off, 1 kHz otherwise)
GYRO_OUTPUT_RATE_HZ = {0: 8000, 1: 1000, 2: 1000, 3: 1000, 4: 1000, 5: 1000, 6: 1000, 7: 8000}
#: DLPF_CFG -> (accel bandwidth, gyro bandwidth), Hz
DLPF_BANDWIDTH_HZ = {0: (260, 256), 1: (184, 188), 2: (94, 98), 3: (44, 42), 4: (21, 20), 5: (10, 10), 6: (5, 5)}
#: DLPF_CFG -> (accel delay, gyro delay), s: how long after the motion its reading shows it (RM section 4.3)
DLPF_DELAY_S = {0: (0.0, 0.98e-3), 1: (2.0e-3, 1.9e-3), 2: (3.0e-3, 2.8e-3), 3: (4.9e-3, 4.8e-3), 4: (8.5e-3, 8.3e-3),
                5: (13.8e-3, 13.4e-3), 6: (19.0e-3, 18.6e-3)}

FIFO_EN_TEMP = 0x80
FIFO_EN_XG = 0x40
FIFO_EN_YG = 0x20
FIFO_EN_ZG = 0x10
FIFO_EN_ACCEL = 0x08
FIFO_EN_SLV0 = 0x01
FIFO_EN_ACCEL_GYRO = FIFO_EN_ACCEL | FIFO_EN_XG | FIFO_EN_YG | FIFO_EN_ZG  # 0x78, 12 bytes per sample

INT_PIN_CFG_INT_RD_CLEAR = 0x10
INT_PIN_CFG_I2C_BYPASS_EN = 0x02  # bit 1; works only with USER_CTRL.I2C_MST_EN = 0

INT_FIFO_OFLOW = 0x10  # INT_ENABLE b4 FIFO_OFLOW_EN / INT_STATUS b4 FIFO_OFLOW_INT
INT_I2C_MST = 0x08
INT_DATA_RDY = 0x01

USER_CTRL_FIFO_EN = 0x40
USER_CTRL_I2C_MST_EN = 0x20
USER_CTRL_FIFO_RESET = 0x04  # takes effect while FIFO_EN = 0; clears itself

PWR_MGMT_1_DEVICE_RESET = 0x80
PWR_MGMT_1_SLEEP = 0x40
PWR_MGMT_1_CLKSEL_MASK = 0x07
CLKSEL_INTERNAL_8MHZ = 0
CLKSEL_PLL_XGYRO = 1

SIGNAL_PATH_RESET_ALL = 0x07  # gyro, accel, temp signal paths

FIFO_SIZE = 1024  # bytes (kernel hw_info fifo_size)
FIFO_FRAME_ACCEL_GYRO = 12  # bytes per sample with FIFO_EN = 0x78
#: the kernel resets the FIFO when the count reaches fifo_size - 3 frames (inv_mpu_ring.c)
FIFO_RESET_MARGIN_FRAMES = 3

WHO_AM_I_MPU6050 = 0x68
#: WHO_AM_I of look-alike chips (Linux inv_mpu_iio.h); many "MPU6050" boards carry one of these
WHO_AM_I_LOOKALIKES = {
    0x68: "MPU-6000/6050/9150",
    0x70: "MPU-6500",
    0x71: "MPU-9250",
    0x73: "MPU-9255",
    0x74: "MPU-6515",
    0x78: "MPU-6880",
    0xAF: "ICM-20608",
    0x12: "ICM-20602",
    0x98: "ICM-20689",
}

GYRO_STARTUP_S = 0.060  # kernel INV_MPU6050_GYRO_STARTUP_TIME
RESET_WAIT_S = 0.100  # after DEVICE_RESET and SIGNAL_PATH_RESET (Adafruit, SlimeVR)

_MOTION = struct.Struct(">7h")
_FIFO12 = struct.Struct(">6h")


def identify(who_am_i: int) -> str | None:
    """Name of the chip a WHO_AM_I byte belongs to (from the look-alike table), or ``None``."""
    return WHO_AM_I_LOOKALIKES.get(who_am_i)


def sample_rate_hz(dlpf_cfg: int, smplrt_div: int) -> float:
    """Sample rate in Hz set by CONFIG.DLPF_CFG and SMPLRT_DIV (RM p.12)."""
    if dlpf_cfg not in GYRO_OUTPUT_RATE_HZ:
        raise ValueError(f"DLPF_CFG must be 0..7, got {dlpf_cfg!r}")
    if not 0 <= smplrt_div <= 255:
        raise ValueError(f"SMPLRT_DIV must be 0..255, got {smplrt_div!r}")
    return GYRO_OUTPUT_RATE_HZ[dlpf_cfg] / (1 + smplrt_div)


def unpack_motion(buf: bytes) -> tuple[tuple[int, int, int], int, tuple[int, int, int]]:
    """``(acc, temp, gyr)`` counts from the 14-byte burst at ACCEL_XOUT_H."""
    if len(buf) != 14:
        raise ValueError(f"motion burst must be 14 bytes, got {len(buf)}")
    ax, ay, az, t, gx, gy, gz = _MOTION.unpack(buf)
    return (ax, ay, az), t, (gx, gy, gz)


def unpack_fifo_accel_gyro(buf: bytes) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """``(acc, gyr)`` counts from one 12-byte FIFO frame (FIFO_EN = 0x78: accel then gyro, big-endian)."""
    if len(buf) != FIFO_FRAME_ACCEL_GYRO:
        raise ValueError(f"FIFO frame must be {FIFO_FRAME_ACCEL_GYRO} bytes, got {len(buf)}")
    ax, ay, az, gx, gy, gz = _FIFO12.unpack(buf)
    return (ax, ay, az), (gx, gy, gz)


def reset_sequence() -> list[RegWrite]:
    """Device reset (RM, PWR_MGMT_1 DEVICE_RESET).

    The caller polls PWR_MGMT_1 bit 7 until it clears before the next write.
    """
    return [
        RegWrite(PWR_MGMT_1, PWR_MGMT_1_DEVICE_RESET,
                 "DEVICE_RESET: all registers to power-on values (RM, PWR_MGMT_1)", RESET_WAIT_S),
        RegWrite(SIGNAL_PATH_RESET, SIGNAL_PATH_RESET_ALL,
                 "reset gyro, accel and temp signal paths (Adafruit, SlimeVR)", RESET_WAIT_S),
    ]


def config_sequence(fs_sel: int, afs_sel: int, dlpf_cfg: int = 3, smplrt_div: int = 9) -> list[RegWrite]:
    """Wake and configure (sensor-facts 1.8 steps 3-4): PLL clock, DLPF, sample rate and ranges.

    The defaults give DLPF 44/42 Hz and 1 kHz / (1 + 9) = 100 Hz.
    """
    if fs_sel not in GYRO_LSB_PER_DPS or afs_sel not in ACCEL_LSB_PER_G:
        raise ValueError(f"FS_SEL and AFS_SEL must be 0..3, got {fs_sel!r}, {afs_sel!r}")
    rate = sample_rate_hz(dlpf_cfg, smplrt_div)
    return [
        RegWrite(PWR_MGMT_1, CLKSEL_PLL_XGYRO,
                 "wake (SLEEP=0) on the X-gyro PLL clock, CLKSEL=1: the internal oscillator drifts (PS 7.15)"),
        RegWrite(CONFIG, dlpf_cfg, f"DLPF_CFG={dlpf_cfg}: accel/gyro bandwidth {DLPF_BANDWIDTH_HZ.get(dlpf_cfg)} Hz "
                 "below the Nyquist limit (RM 4.3)"),
        RegWrite(SMPLRT_DIV, smplrt_div, f"sample rate {GYRO_OUTPUT_RATE_HZ[dlpf_cfg]} Hz / (1 + {smplrt_div}) = "
                 f"{rate:g} Hz (RM p.12)"),
        RegWrite(GYRO_CONFIG, fs_sel << FS_SHIFT, f"FS_SEL={fs_sel}: +-{GYRO_RANGE_DPS[fs_sel]} deg/s"),
        RegWrite(ACCEL_CONFIG, afs_sel << FS_SHIFT, f"AFS_SEL={afs_sel}: +-{ACCEL_RANGE_G[afs_sel]} g"),
    ]


def bypass_sequence() -> list[RegWrite]:
    """Connect the auxiliary I2C bus to the host bus (GY-86/GY-87 magnetometers; sensor-facts 1.7 option A)."""
    return [
        RegWrite(USER_CTRL, 0x00, "I2C_MST_EN=0: bypass works only with the aux master off (RM, USER_CTRL)"),
        RegWrite(INT_PIN_CFG, INT_PIN_CFG_I2C_BYPASS_EN,
                 "I2C_BYPASS_EN (bit 1): the aux magnetometer answers on the host bus (RM, INT_PIN_CFG)"),
    ]


def fifo_reset_sequence(fifo_en: int = FIFO_EN_ACCEL_GYRO) -> list[RegWrite]:
    """Reset and re-enable the FIFO (RTIMULib resetFifo, without the aux master).

    After an overflow the frame alignment is lost (1024 is not a multiple of the frame size), so
    the whole FIFO is dropped.
    """
    return [
        RegWrite(INT_ENABLE, 0x00, "interrupts off while the FIFO is reset"),
        RegWrite(FIFO_EN, 0x00, "stop filling the FIFO"),
        RegWrite(USER_CTRL, 0x00, "FIFO_EN=0: FIFO_RESET only acts while the FIFO is disabled (RM, USER_CTRL)"),
        RegWrite(USER_CTRL, USER_CTRL_FIFO_RESET, "FIFO_RESET: empty the FIFO (self-clearing)"),
        RegWrite(USER_CTRL, USER_CTRL_FIFO_EN, "enable the FIFO; I2C_MST_EN stays 0 for bypass"),
        RegWrite(INT_ENABLE, INT_FIFO_OFLOW, "FIFO_OFLOW_EN: report overflows in INT_STATUS b4"),
        RegWrite(FIFO_EN, fifo_en, "accel XYZ + gyro XYZ into the FIFO, 12 bytes per sample (RM, FIFO_EN)"),
    ]
