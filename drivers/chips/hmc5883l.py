"""Honeywell HMC5883L register map, initialisation and scaling (datasheet tables 5 and 9).

Data registers 0x03..0x08 hold big-endian int16 in the order **X, Z, Y**. A reading of -4096 on any
axis marks an ADC overflow: that sample carries no valid field.

Register map from the HMC5883L datasheet (Honeywell, pages 11-19; Linux ``hmc5843_core.c``,
i2cdevlib ``HMC5883L.h``). The read pointer auto-increments and, after the last data register
(0x08), points back to 0x03, so repeated 6-byte reads need no register write.
"""

from __future__ import annotations

import struct

import numpy as np

from drivers.chips.registers import RegWrite

ADDRESS = 0x1E

# --- registers -------------------------------------------------------------------------------------
CRA = 0x00  # b7 0, [6:5] MA averaging, [4:2] DO rate, [1:0] MS measurement mode
CRB = 0x01  # [7:5] GN gain, [4:0] 0
MODE = 0x02  # [1:0] MD
DATA_X_H = 0x03  # X_H X_L Z_H Z_L Y_H Y_L
STATUS = 0x09  # b1 LOCK, b0 RDY
ID_A = 0x0A  # 'H' '4' '3' at 0x0A..0x0C

IDENTITY = b"H43"
#: power-on values (datasheet register descriptions)
RESET_VALUES = {CRA: 0x10, CRB: 0x20, MODE: 0x01, ID_A: 0x48, ID_A + 1: 0x34, ID_A + 2: 0x33}

# --- bit fields ------------------------------------------------------------------------------------
MA_SHIFT = 5
DO_SHIFT = 2
GN_SHIFT = 5
#: MA -> samples averaged per output
AVERAGING = {0: 1, 1: 2, 2: 4, 3: 8}
#: DO -> continuous-mode output rate, Hz (table 5; 7 is reserved)
DATA_RATE_HZ = {0: 0.75, 1: 1.5, 2: 3.0, 3: 7.5, 4: 15.0, 5: 30.0, 6: 75.0}
DO_75HZ = 6
MS_NORMAL, MS_POSITIVE_BIAS, MS_NEGATIVE_BIAS = 0, 1, 2
MD_CONTINUOUS, MD_SINGLE, MD_IDLE = 0, 1, 2
MD_MASK = 0x03
STATUS_RDY = 0x01
STATUS_LOCK = 0x02

SINGLE_MEASUREMENT_S = 0.006  # i2cdevlib HMC5883L_MEASUREMENT_PERIOD

_XZY = struct.Struct(">3h")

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


def cra_value(averaging: int = 1, rate_code: int = DO_75HZ, mode: int = MS_NORMAL) -> int:
    """The CRA byte for ``averaging`` samples (MA = 1, 2, 4 or 8), DO ``rate_code`` and MS ``mode``."""
    ma = {v: k for k, v in AVERAGING.items()}.get(averaging)
    if ma is None:
        raise ValueError(f"HMC5883L averaging must be 1, 2, 4 or 8, got {averaging!r}")
    if rate_code not in DATA_RATE_HZ:
        raise ValueError(f"HMC5883L DO must be 0..6, got {rate_code!r}")
    if mode not in (MS_NORMAL, MS_POSITIVE_BIAS, MS_NEGATIVE_BIAS):
        raise ValueError(f"HMC5883L MS must be 0..2, got {mode!r}")
    return (ma << MA_SHIFT) | (rate_code << DO_SHIFT) | mode


def crb_value(gain: int) -> int:
    """The CRB byte for gain code GN ``gain`` (0..7)."""
    mag_scale(gain)  # validates
    return gain << GN_SHIFT


def unpack_xzy(buf: bytes) -> tuple[int, int, int]:
    """Counts in X, Y, Z order from the 6 data bytes read at 0x03 (register order X, Z, Y, big-endian)."""
    if len(buf) != 6:
        raise ValueError(f"HMC5883L data must be 6 bytes, got {len(buf)}")
    return xzy_to_xyz(*_XZY.unpack(buf))


def is_identity(id_bytes: bytes) -> bool:
    """True when the identification registers 0x0A..0x0C read "H43" (also the "DA 5883" clone)."""
    return bytes(id_bytes) == IDENTITY


def is_overflow(xyz_counts) -> bool:
    """True when any axis holds the -4096 overflow marker."""
    return any(int(c) == OVERFLOW for c in xyz_counts)


def init_sequence(gain: int = 1, averaging: int = 2, rate_code: int = DO_75HZ) -> list[RegWrite]:
    """Continuous measurement at 75 Hz (the fastest continuous rate) with gain ``gain``.

    Two-sample averaging at 75 Hz is RTIMULib's setting (CRA = 0x38). The first measurement after a
    gain change still uses the old gain (datasheet p.13): discard one sample after this sequence.
    """
    return [
        RegWrite(CRA, cra_value(averaging, rate_code),
                 f"CRA: {averaging}-sample average, {DATA_RATE_HZ[rate_code]:g} Hz, normal measurement (table 5)"),
        RegWrite(CRB, crb_value(gain), f"CRB: GN={gain}, {GAIN_LSB_PER_GAUSS[gain]:g} LSB/G, "
                 f"+-{GAIN_RANGE_GAUSS[gain]} G (table 9)"),
        RegWrite(MODE, MD_CONTINUOUS, "MODE: continuous measurement; the power-on default is single "
                 "(datasheet, mode register); first result after 2/f_DO", 2.0 / DATA_RATE_HZ[rate_code]),
    ]
