"""The HMCS node wire format, version 1 (specified byte by byte in ``docs/protocol.md``).

Frame layout, little-endian header, 35 bytes for one IMU sample::

    off size field
    0   2    sync 0xA5 0x5A
    2   1    version << 4 | type      (version 1; type 1 = IMU sample)
    3   1    payload length N         (22 for type 1)
    4   1    node id
    5   2    sequence counter, uint16 LE, +1 per frame
    7   4    device timestamp, microseconds, uint32 LE (wraps every 71.6 min)
    11  14   MPU6050 registers 0x3B..0x48 verbatim: ax ay az temp gx gy gz, int16 big-endian
    25  6    HMC5883L registers 0x03..0x08 verbatim: x z y, int16 big-endian
    31  1    flags: b0 mag_fresh, b1 mag_overflow, b2 fifo_overflow, b3 mag_is_qmc5883l
    32  1    full-scale: [1:0] AFS_SEL, [3:2] FS_SEL, [6:4] HMC5883L GN
    33  2    CRC-16/CCITT-FALSE over bytes 2..32 (poly 0x1021, init 0xFFFF), uint16 LE

The raw chip registers are copied verbatim, so node firmware does no arithmetic on them.
"""

from __future__ import annotations

import binascii
import struct

SYNC = b"\xa5\x5a"
VERSION = 1
TYPE_IMU = 1
HEADER_SIZE = 11
CRC_SIZE = 2
IMU_PAYLOAD_SIZE = 22
IMU_FRAME_SIZE = HEADER_SIZE + IMU_PAYLOAD_SIZE + CRC_SIZE
MAX_PAYLOAD = 96

FLAG_MAG_FRESH = 0x01
FLAG_MAG_OVERFLOW = 0x02
FLAG_FIFO_OVERFLOW = 0x04
FLAG_MAG_QMC = 0x08

_HEADER = struct.Struct("<2sBBBHI")
_MPU = struct.Struct(">7h")
_HMC = struct.Struct(">3h")


def crc16_ccitt_false(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, crc)


def pack_fs(afs_sel: int, fs_sel: int, mag_gain: int) -> int:
    """The full-scale byte from AFS_SEL (0..3), FS_SEL (0..3) and HMC5883L GN (0..7)."""
    if not (0 <= afs_sel <= 3 and 0 <= fs_sel <= 3 and 0 <= mag_gain <= 7):
        raise ValueError(f"full-scale codes out of range: afs_sel={afs_sel}, fs_sel={fs_sel}, mag_gain={mag_gain}")
    return afs_sel | (fs_sel << 2) | (mag_gain << 4)


def unpack_fs(fs: int) -> tuple[int, int, int]:
    """``(afs_sel, fs_sel, mag_gain)`` from the full-scale byte."""
    return fs & 0x03, (fs >> 2) & 0x03, (fs >> 4) & 0x07


def encode_imu_frame(
    node_id: int,
    seq: int,
    t_dev_us: int,
    acc_counts: tuple[int, int, int],
    temp_count: int,
    gyr_counts: tuple[int, int, int],
    mag_counts_xyz: tuple[int, int, int],
    flags: int,
    fs: int,
) -> bytes:
    """One type-1 frame. Counts are int16 chip counts; ``mag_counts_xyz`` in X, Y, Z order (the
    encoder writes the chip's X, Z, Y register order); ``seq`` and ``t_dev_us`` wrap to 16 and 32 bits."""
    body = _HEADER.pack(SYNC, (VERSION << 4) | TYPE_IMU, IMU_PAYLOAD_SIZE, node_id & 0xFF, seq & 0xFFFF,
                        t_dev_us & 0xFFFFFFFF)
    mx, my, mz = mag_counts_xyz
    payload = (_MPU.pack(*acc_counts, temp_count, *gyr_counts) + _HMC.pack(mx, mz, my)
               + bytes((flags & 0xFF, fs & 0xFF)))
    frame = body + payload
    return frame + struct.pack("<H", crc16_ccitt_false(frame[2:]))
