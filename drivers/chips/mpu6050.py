"""InvenSense MPU-6050 scaling (PS-MPU-6000A-00 rev 3.4, sections 6.1-6.3).

Raw registers are big-endian int16; the 14-byte burst from ACCEL_XOUT_H (0x3B) is
``ax ay az temp gx gy gz``.
"""

from __future__ import annotations

import math

import numpy as np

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
