"""HMCS node frame: encoder/decoder agreement, scaling, resynchronisation, counters."""

from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from drivers.chips import hmc5883l, mpu6050
from drivers.formats import create_decoder, node_frame
from drivers.formats.node_frame import (FLAG_FIFO_OVERFLOW, FLAG_MAG_FRESH, FLAG_MAG_OVERFLOW, FLAG_MAG_QMC,
                                        IMU_FRAME_SIZE, NodeFrameDecoder, crc16_ccitt_false, encode_imu_frame,
                                        pack_fs)


@pytest.fixture(autouse=True, params=["compiled", "python"])
def implementation(request, monkeypatch):
    """Every test runs over both byte loops: the compiled one (when built) and the Python reference."""
    if request.param == "python":
        monkeypatch.setattr(node_frame, "_node_frame_accel", None)
    elif not node_frame.compiled():
        pytest.skip("the compiled node-frame decoder is not built")
    return request.param


def make_frames(n: int, seed: int = 1, node_id: int = 7, seq0: int = 0, t0_us: int = 0) -> list[bytes]:
    rng = random.Random(seed)
    frames = []
    for k in range(n):
        acc = tuple(rng.randint(-32768, 32767) for _ in range(3))
        gyr = tuple(rng.randint(-32768, 32767) for _ in range(3))
        mag = tuple(rng.randint(-2048, 2047) for _ in range(3))
        flags = FLAG_MAG_FRESH if k % 4 != 3 else 0
        frames.append(encode_imu_frame(node_id, seq0 + k, t0_us + 10_000 * k, acc, rng.randint(-5000, 5000), gyr,
                                       mag, flags, pack_fs(k % 4, (k // 4) % 4, k % 8)))
    return frames


def key(s) -> tuple:
    return (s.node_id, s.seq, round(s.t_dev * 1e6))


def keys_of(frames: list[bytes]) -> list[tuple]:
    out = []
    for f in frames:
        node = f[4]
        seq, t_us = struct.unpack_from("<HI", f, 5)
        out.append((node, seq, t_us))
    return out


def test_crc_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1


def test_frame_size_and_layout():
    f = encode_imu_frame(3, 0x1234, 0x89ABCDEF, (1, 2, 3), 4, (5, 6, 7), (8, 9, 10), FLAG_MAG_FRESH,
                         pack_fs(1, 2, 3))
    assert len(f) == IMU_FRAME_SIZE == 35
    assert f[:5] == b"\xa5\x5a\x11\x16\x03"
    assert f[5:7] == b"\x34\x12" and f[7:11] == b"\xef\xcd\xab\x89"
    assert f[11:25] == struct.pack(">7h", 1, 2, 3, 4, 5, 6, 7)
    assert f[25:31] == struct.pack(">3h", 8, 10, 9)  # X, Z, Y
    assert f[31] == FLAG_MAG_FRESH and f[32] == 0x39
    assert struct.unpack("<H", f[33:])[0] == crc16_ccitt_false(f[2:33])


def test_scaling_to_si():
    fs = pack_fs(2, 3, 1)  # +-8 g, +-2000 deg/s, 1090 LSB/G
    f = encode_imu_frame(1, 5, 123_456, (4096, -4096, 2048), 340, (164, -1640, 0), (109, -218, 1090),
                         FLAG_MAG_FRESH, fs)
    (s,) = NodeFrameDecoder().feed(f, 42.0)
    assert s.node_id == 1 and s.seq == 5 and s.t_dev == pytest.approx(0.123456) and s.t_host == 42.0
    np.testing.assert_allclose(s.acc, [9.80665, -9.80665, 4.903325])
    np.testing.assert_allclose(s.gyr, np.radians([10.0, -100.0, 0.0]))
    np.testing.assert_allclose(s.mag, [10.0, -20.0, 100.0])
    assert s.temp == pytest.approx(37.53)
    assert s.flags == FLAG_MAG_FRESH


def test_decoder_matches_chip_scaling_for_every_fs():
    dec = NodeFrameDecoder()
    for afs in range(4):
        for fs_sel in range(4):
            for gn in range(8):
                f = encode_imu_frame(0, afs * 32 + fs_sel * 8 + gn, 0, (1000, -2000, 3000), 0, (-7, 8, 9),
                                     (10, 20, 30), FLAG_MAG_FRESH, pack_fs(afs, fs_sel, gn))
                (s,) = dec.feed(f, 0.0)
                np.testing.assert_allclose(s.acc, mpu6050.accel_counts_to_m_s2([1000, -2000, 3000], afs))
                np.testing.assert_allclose(s.gyr, mpu6050.gyro_counts_to_rad_s([-7, 8, 9], fs_sel))
                np.testing.assert_allclose(s.mag, hmc5883l.counts_to_ut([10, 20, 30], gn))


def test_mag_not_fresh_and_overflow_give_none():
    dec = NodeFrameDecoder()
    stale = encode_imu_frame(0, 0, 0, (0, 0, 0), 0, (0, 0, 0), (1, 2, 3), 0, 0)
    over = encode_imu_frame(0, 1, 10, (0, 0, 0), 0, (0, 0, 0), (1, -4096, 3), FLAG_MAG_FRESH, 0)
    flagged = encode_imu_frame(0, 2, 20, (0, 0, 0), 0, (0, 0, 0), (1, 2, 3), FLAG_MAG_FRESH | FLAG_MAG_OVERFLOW, 0)
    s1, s2, s3 = dec.feed(stale + over + flagged, 0.0)
    assert s1.mag is None and not s1.flags & FLAG_MAG_OVERFLOW
    assert s2.mag is None and s2.flags & FLAG_MAG_OVERFLOW
    assert s3.mag is None and s3.flags & FLAG_MAG_OVERFLOW
    assert dec.stats.mag_overflows == 2


def test_qmc_scaling():
    dec = NodeFrameDecoder()
    f2 = encode_imu_frame(0, 0, 0, (0, 0, 0), 0, (0, 0, 0), (12000, -4096, 6000), FLAG_MAG_FRESH | FLAG_MAG_QMC,
                          pack_fs(0, 0, 0))
    f8 = encode_imu_frame(0, 1, 10, (0, 0, 0), 0, (0, 0, 0), (3000, 300, -30), FLAG_MAG_FRESH | FLAG_MAG_QMC,
                          pack_fs(0, 0, 1))
    bad = encode_imu_frame(0, 2, 20, (0, 0, 0), 0, (0, 0, 0), (1, 1, 1), FLAG_MAG_FRESH | FLAG_MAG_QMC,
                           pack_fs(0, 0, 5))
    s2, s8, sb = dec.feed(f2 + f8 + bad, 0.0)
    # -4096 is an ordinary QMC5883L reading (16-bit range), not an overflow
    np.testing.assert_allclose(s2.mag, [100.0, -4096 / 120.0, 50.0])
    np.testing.assert_allclose(s8.mag, [100.0, 10.0, -1.0])
    assert sb.mag is None


def test_remaps():
    f = encode_imu_frame(0, 0, 0, (16384, 0, 0), 0, (0, 131, 0), (0, 0, 1090), FLAG_MAG_FRESH, pack_fs(0, 0, 1))
    (s,) = NodeFrameDecoder(mag_remap="x,-y,-z").feed(f, 0.0)
    np.testing.assert_allclose(s.mag, [0, 0, -100.0])
    np.testing.assert_allclose(s.acc, [mpu6050.STANDARD_GRAVITY, 0, 0])
    (s,) = NodeFrameDecoder(mag_remap="x,-y,-z", remap="-z,x,y").feed(f, 0.0)
    np.testing.assert_allclose(s.acc, [0, mpu6050.STANDARD_GRAVITY, 0])
    np.testing.assert_allclose(s.gyr, [0, 0, math.radians(1.0)])
    np.testing.assert_allclose(s.mag, [100.0, 0, 0])


def test_node_id_filter():
    a = make_frames(3, node_id=1)
    b = make_frames(3, node_id=2, seed=5)
    dec = create_decoder("hmcs", node_id=2)
    out = dec.feed(b"".join(x for pair in zip(a, b) for x in pair), 0.0)
    assert [s.node_id for s in out] == [2, 2, 2]
    assert dec.stats.other == 3 and dec.stats.seq_gaps == 0
    with pytest.raises(ValueError):
        NodeFrameDecoder(node_id=300)


def test_clean_stream_exact():
    frames = make_frames(300)
    dec = NodeFrameDecoder()
    out = dec.feed(b"".join(frames), 0.0)
    assert [key(s) for s in out] == keys_of(frames)
    st_ = dec.stats
    assert (st_.frames, st_.crc_errors, st_.resyncs, st_.bytes_discarded, st_.seq_gaps) == (300, 0, 0, 0, 0)
    assert st_.bytes_in == 300 * 35


@settings(max_examples=60, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=35 * 40), max_size=60))
def test_any_chunking_gives_same_frames(cuts):
    frames = make_frames(40, seed=3)
    data = b"".join(frames)
    bounds = sorted(set([0, len(data), *cuts]))
    dec = NodeFrameDecoder()
    out = []
    for a, b in zip(bounds, bounds[1:]):
        out += dec.feed(data[a:b], 0.0)
    assert [key(s) for s in out] == keys_of(frames)
    assert dec.stats.bytes_discarded == 0


def test_garbage_between_frames_keeps_every_frame():
    rng = random.Random(11)
    frames = make_frames(200, seed=4)
    parts = []
    for f in frames:
        if rng.random() < 0.5:
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
            if rng.random() < 0.3:
                junk += b"\xa5\x5a\x11"  # a false sync right before the real one
            parts.append(junk)
        parts.append(f)
    dec = NodeFrameDecoder()
    out = dec.feed(b"".join(parts), 0.0)
    assert [key(s) for s in out] == keys_of(frames)
    assert dec.stats.resyncs > 50 and dec.stats.bytes_discarded > 0


def test_truncated_frame_then_intact_frame():
    """A frame cut short (the link dropped mid-frame) must not swallow the next one."""
    frames = make_frames(5, seed=8)
    data = frames[0] + frames[1][:20] + frames[2] + frames[3][:34] + frames[4]
    out = NodeFrameDecoder().feed(data, 0.0)
    assert [key(s) for s in out] == keys_of([frames[0], frames[2], frames[4]])


def test_flush_at_end_of_data_frees_a_frame_behind_a_garbage_length():
    """A cut frame whose sync bytes are followed by garbage reads as a long candidate that waits for
    more bytes; at the end of a recording none come, and flush() must still give the intact frame
    behind it (found as a falsifying example of the corruption property)."""
    f0, f1 = make_frames(2, seed=2)
    stream = f0[:3] + random.Random(421).randbytes(22) + f1  # length byte 0x33: 64 bytes wanted, 60 here
    dec = NodeFrameDecoder()
    assert dec.feed(stream, 0.0) == []
    out = dec.flush(0.0)
    assert [key(s) for s in out] == keys_of([f1])
    assert dec.stats.bytes_discarded == len(stream) - len(f1) and dec.flush(0.0) == []


def test_bit_flips_reject_exactly_the_corrupted_frames():
    rng = random.Random(12)
    frames = make_frames(400, seed=6)
    kept = []
    data = bytearray()
    for f in frames:
        b = bytearray(f)
        if rng.random() < 0.3:
            for _ in range(rng.randrange(1, 4)):
                i = rng.randrange(len(b))
                b[i] ^= 1 << rng.randrange(8)
        if bytes(b) == f:
            kept.append(f)
        data += b
    dec = NodeFrameDecoder()
    out = dec.feed(bytes(data), 0.0)
    assert [key(s) for s in out] == keys_of(kept)
    assert dec.stats.crc_errors > 0
    idx = [frames.index(f) for f in kept]
    assert dec.stats.lost_frames == sum(b - a - 1 for a, b in zip(idx, idx[1:]))


def test_corrupt_length_byte_does_not_skip_next_frame():
    frames = make_frames(3, seed=9)
    bad = bytearray(frames[0])
    bad[3] = 60  # plausible but wrong length: the CRC fails, slide one byte only
    out = NodeFrameDecoder().feed(bytes(bad) + frames[1] + frames[2] + make_frames(2, seed=10, seq0=3)[0], 0.0)
    assert [s.seq for s in out][:2] == [1, 2]


def test_sequence_gaps_wrap_duplicates():
    seqs = [65533, 65534, 65535, 0, 1, 1, 5, 6, 2]
    frames = [encode_imu_frame(0, s, 10_000 * k, (0, 0, 0), 0, (0, 0, 0), (0, 0, 0), 0, 0)
              for k, s in enumerate(seqs)]
    dec = NodeFrameDecoder()
    out = dec.feed(b"".join(frames), 0.0)
    assert [s.seq for s in out] == [65533, 65534, 65535, 0, 1, 5, 6, 2]
    assert dec.stats.duplicates == 1
    assert dec.stats.seq_gaps == 2  # 1 -> 5 and 6 -> 2 (restart)
    assert dec.stats.lost_frames == 3


def test_device_clock_unwraps_and_survives_reboot():
    t_raw = [0xFFFF_FFFF - 15_000, 0xFFFF_FFFF - 5_000, 4_999, 14_999, 300, 10_300]
    frames = [encode_imu_frame(0, k, t, (0, 0, 0), 0, (0, 0, 0), (0, 0, 0), 0, 0) for k, t in enumerate(t_raw)]
    dec = NodeFrameDecoder()
    t = [s.t_dev for s in dec.feed(b"".join(frames), 0.0)]
    assert np.allclose(np.diff(t[:4]), 0.01)
    assert t[4] == pytest.approx(t[3])  # reboot: continues, never goes back
    assert t[5] - t[4] == pytest.approx(0.01)
    assert dec.stats.clock_resets == 1


def test_reset_clears_buffer_keeps_counters():
    frames = make_frames(4, seed=2)
    dec = NodeFrameDecoder()
    assert len(dec.feed(frames[0] + frames[1][:10], 0.0)) == 1
    dec.reset()
    out = dec.feed(frames[3], 1.0)  # seq 0 -> 3 across a reconnect: not a gap
    assert [s.seq for s in out] == [3]
    assert dec.stats.frames == 2 and dec.stats.seq_gaps == 0 and dec.stats.bytes_in == 35 * 2 + 10


def test_buffer_is_bounded():
    dec = NodeFrameDecoder()
    for k in range(200):
        dec.feed(b"\xa5\x5a\x11\x60" + bytes(50), 0.0)
        assert dec.buffered < 13 + 96
    assert dec.stats.frames == 0


def test_fifo_flag_passes_through_and_other_types_skipped():
    f = encode_imu_frame(0, 0, 0, (0, 0, 0), 0, (0, 0, 0), (0, 0, 0), FLAG_FIFO_OVERFLOW, 0)
    body = b"\xa5\x5a\x12\x02\x00\x01\x00\x00\x00\x00\x00" + b"\x10\x20"  # type 2, valid CRC
    other = body + struct.pack("<H", crc16_ccitt_false(body[2:]))
    dec = NodeFrameDecoder()
    out = dec.feed(other + f, 0.0)
    assert len(out) == 1 and out[0].flags & FLAG_FIFO_OVERFLOW
    assert dec.stats.other == 1 and dec.stats.crc_errors == 0


def test_fuzz_random_bytes_never_yield_a_frame():
    rng = np.random.default_rng(99)
    dec = NodeFrameDecoder()
    data = rng.integers(0, 256, size=2_000_000, dtype=np.uint8).tobytes()
    # sprinkle sync patterns with a valid version nibble so the slow paths are exercised too
    arr = bytearray(data)
    for i in rng.integers(0, len(arr) - 4, size=5000):
        arr[i:i + 3] = b"\xa5\x5a\x11"
    data = bytes(arr)
    pos = 0
    while pos < len(data):
        n = int(rng.integers(1, 5000))
        assert dec.feed(data[pos:pos + n], 0.0) == []
        pos += n
    assert dec.stats.frames == 0 and dec.stats.crc_errors > 1000


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=2000))
def test_fuzz_property_never_raises(data):
    dec = NodeFrameDecoder()
    assert dec.feed(data, 0.0) == []
    assert dec.stats.bytes_discarded + dec.buffered == len(data)


def test_protocol_doc_example_frame():
    """The example in docs/protocol.md is a real frame with the values the text gives."""
    from tests.conftest import REPO
    text = (REPO / "docs" / "protocol.md").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("a5 5a 11 16"))
    f = bytes.fromhex(line)
    assert f == encode_imu_frame(3, 258, 12_345_678, (-412, 230, 4120), -1540, (16, -8, 3), (-245, 30, -410),
                                 FLAG_MAG_FRESH, pack_fs(2, 3, 1))
    (s,) = NodeFrameDecoder().feed(f, 0.0)
    assert s.node_id == 3 and s.seq == 258 and s.t_dev == pytest.approx(12.345678)
    np.testing.assert_allclose(s.acc, [-0.986, 0.551, 9.864], atol=5e-4)
    np.testing.assert_allclose(s.mag, [-22.48, 2.75, -37.61], atol=5e-3)
    assert s.temp == pytest.approx(32.0, abs=1e-3)


_OPS = st.sampled_from(["keep", "keep", "keep", "flip", "truncate", "garbage", "garbage_sync", "drop"])


@settings(max_examples=150, deadline=None)
@given(ops=st.lists(st.tuples(_OPS, st.integers(0, 10_000)), min_size=1, max_size=40),
       cut=st.integers(1, 97))
def test_corruption_property_exact_frame_set(ops, cut):
    """Any mix of intact, bit-flipped, truncated and dropped frames with garbage between them, fed in
    chunks of any size: exactly the intact frames come out, in order."""
    frames = make_frames(len(ops), seed=len(ops))
    stream = bytearray()
    intact = []
    tails = []  # (stream offset after a truncated frame, the bytes it lost)
    for f, (op, r) in zip(frames, ops):
        rng = random.Random(r)
        if op == "keep":
            stream += f
            intact.append(f)
        elif op == "flip":
            b = bytearray(f)
            b[r % len(b)] ^= 1 << (r % 8)
            stream += b
        elif op == "truncate":
            stream += f[:1 + r % (len(f) - 1)]
            tails.append((len(stream), f[1 + r % (len(f) - 1):]))
        elif op in ("garbage", "garbage_sync"):
            stream += rng.randbytes(1 + r % 50) + (b"\xa5\x5a\x11" if op == "garbage_sync" else b"")
            stream += f
            intact.append(f)
    # A truncated frame followed by the very bytes it lost (its CRC's last byte 0xA5, then the next
    # frame's sync) is that frame intact and the next one cut: no decoder can tell, so not this case.
    assume(not any(stream[at:at + len(tail)] == tail for at, tail in tails))
    dec = NodeFrameDecoder()
    out = []
    for i in range(0, len(stream), cut):
        out += dec.feed(bytes(stream[i:i + cut]), 0.0)
    out += dec.flush(0.0)  # the end of the data: a garbage length byte may still be waiting for bytes
    assert [key(s) for s in out] == keys_of(intact)
