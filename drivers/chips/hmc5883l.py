"""Honeywell HMC5883L scaling (datasheet tables 5 and 9).

Data registers 0x03..0x08 hold big-endian int16 in the order **X, Z, Y**. A reading of -4096 on any
axis marks an ADC overflow: that sample carries no valid field.
"""

from __future__ import annotations

import numpy as np

OVERFLOW = -4096
#: GN (CRB[7:5]) -> gain in LSB per gauss
GAIN_LSB_PER_GAUSS = {0: 1370.0, 1: 1090.0, 2: 820.0, 3: 660.0, 4: 440.0, 5: 390.0, 6: 330.0, 7: 230.0}
#: GN -> recommended field range in gauss
GAIN_RANGE_GAUSS = {0: 0.88, 1: 1.3, 2: 1.9, 3: 2.5, 4: 4.0, 5: 4.7, 6: 5.6, 7: 8.1}
UT_PER_GAUSS = 100.0
#: valid output range of each axis, counts
OUTPUT_MIN, OUTPUT_MAX = -2048, 2047


def mag_scale(gain: int) -> float:
    """Microtesla per LSB for gain code GN ``gain`` (0..7)."""
    if gain not in GAIN_LSB_PER_GAUSS:
        raise ValueError(f"HMC5883L gain code must be 0..7, got {gain!r}")
    return UT_PER_GAUSS / GAIN_LSB_PER_GAUSS[gain]


def xzy_to_xyz(x: int, z: int, y: int) -> tuple[int, int, int]:
    """Reorder the chip's register order (X, Z, Y) to (X, Y, Z)."""
    return x, y, z


def counts_to_ut(xyz_counts, gain: int) -> np.ndarray | None:
    """Counts in X, Y, Z order to microtesla, or ``None`` when any axis reads the -4096 overflow."""
    c = np.asarray(xyz_counts)
    if np.any(c == OVERFLOW):
        return None
    return c.astype(float) * mag_scale(gain)
