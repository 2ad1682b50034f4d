"""QST QMC5883L: the pin-compatible clone that many "HMC5883L" (GY-271/GY-273) boards carry.

Its registers differ from the Honeywell part (sources: py-qmc5883l, DFRobot_QMC5883, ArduPilot
``AP_Compass_QMC5883L.cpp``, a Linux IIO driver patch):

- address 0x0D; data at 0x00..0x05 as int16 **little-endian X, Y, Z** (not the HMC's X, Z, Y big-endian);
- status 0x06: b0 DRDY, b1 OVL (a reading exceeded the range), b2 DOR (a sample was skipped);
- CTRL1 0x09: [7:6] OSR 512/256/128/64, [5:4] RNG 2 G / 8 G, [3:2] ODR 10/50/100/200 Hz, [1:0] MODE;
- CTRL2 0x0A: b7 SOFT_RST, b6 ROL_PNT, b0 INT_ENB; 0x0B SET/RESET period (write 0x01);
- identity: 0x0D reads 0xFF and 0x0C reads 0x01 (ArduPilot), valid only after one read of 0x00.
- sensitivity 12000 LSB/G at 2 G and 3000 LSB/G at 8 G.
"""

from __future__ import annotations

import struct

import numpy as np

from drivers.chips.registers import RegWrite

ADDRESS = 0x0D

DATA_X_L = 0x00
STATUS = 0x06
TEMP_L = 0x07
CTRL1 = 0x09
CTRL2 = 0x0A
SET_RESET_PERIOD = 0x0B
ID_0C = 0x0C
CHIP_ID = 0x0D

ID_0C_VALUE = 0x01
CHIP_ID_VALUE = 0xFF

STATUS_DRDY = 0x01
STATUS_OVL = 0x02
STATUS_DOR = 0x04

OSR_SHIFT, RNG_SHIFT, ODR_SHIFT = 6, 4, 2
#: OSR code -> oversampling ratio
OSR = {0: 512, 1: 256, 2: 128, 3: 64}
#: RNG code -> full-scale range in gauss
RANGE_GAUSS = {0: 2, 1: 8}
#: RNG code -> sensitivity in LSB per gauss
LSB_PER_GAUSS = {0: 12000.0, 1: 3000.0}
#: ODR code -> output data rate in Hz
DATA_RATE_HZ = {0: 10.0, 1: 50.0, 2: 100.0, 3: 200.0}
MODE_STANDBY, MODE_CONTINUOUS = 0, 1
CTRL2_SOFT_RST = 0x80
CTRL2_ROL_PNT = 0x40

UT_PER_GAUSS = 100.0

_XYZ = struct.Struct("<3h")


def range_code(range_gauss: int) -> int:
    """RNG code for a range of 2 or 8 gauss."""
    for code, rng in RANGE_GAUSS.items():
        if rng == range_gauss:
            return code
    raise ValueError(f"QMC5883L range must be 2 or 8 gauss, got {range_gauss!r}")


def mag_scale(rng: int) -> float:
    """Microtesla per LSB for RNG code ``rng`` (0: 2 G, 1: 8 G)."""
    if rng not in LSB_PER_GAUSS:
        raise ValueError(f"QMC5883L RNG code must be 0 or 1, got {rng!r}")
    return UT_PER_GAUSS / LSB_PER_GAUSS[rng]


def counts_to_ut(xyz_counts, rng: int) -> np.ndarray:
    """Counts in X, Y, Z order to microtesla."""
    return np.asarray(xyz_counts, dtype=float) * mag_scale(rng)


def unpack_xyz(buf: bytes) -> tuple[int, int, int]:
    """Counts in X, Y, Z order from the 6 data bytes at 0x00 (little-endian)."""
    if len(buf) != 6:
        raise ValueError(f"QMC5883L data must be 6 bytes, got {len(buf)}")
    return _XYZ.unpack(buf)


def ctrl1_value(rng: int = 0, odr: int = 2, osr: int = 0, mode: int = MODE_CONTINUOUS) -> int:
    """The CTRL1 byte from RNG, ODR, OSR and MODE codes."""
    if rng not in RANGE_GAUSS or odr not in DATA_RATE_HZ or osr not in OSR or mode not in (0, 1):
        raise ValueError(f"bad QMC5883L CTRL1 codes: rng={rng!r} odr={odr!r} osr={osr!r} mode={mode!r}")
    return (osr << OSR_SHIFT) | (rng << RNG_SHIFT) | (odr << ODR_SHIFT) | mode


def is_identity(reg_0c: int, reg_0d: int) -> bool:
    """ArduPilot's identity check: 0x0C == 0x01 and 0x0D == 0xFF (after one dummy read of 0x00)."""
    return reg_0c == ID_0C_VALUE and reg_0d == CHIP_ID_VALUE


def init_sequence(rng: int = 0, odr: int = 2) -> list[RegWrite]:
    """Continuous measurement at 100 Hz, oversampling 512, range ``rng`` (ArduPilot's sequence).

    The default range is 2 G: the Earth's field (0.25-0.65 G) fits with 4x the resolution of 8 G.
    """
    return [
        RegWrite(SET_RESET_PERIOD, 0x01, "SET/RESET period register: write 0x01 (ArduPilot, DFRobot, py-qmc5883l)"),
        RegWrite(0x20, 0x40, "undocumented register written by ArduPilot and DFRobot"),
        RegWrite(0x21, 0x01, "undocumented register written by ArduPilot and DFRobot"),
        RegWrite(CTRL1, ctrl1_value(rng, odr),
                 f"CTRL1: continuous, {DATA_RATE_HZ[odr]:g} Hz, OSR 512, +-{RANGE_GAUSS[rng]} G",
                 2.0 / DATA_RATE_HZ[odr]),
    ]
