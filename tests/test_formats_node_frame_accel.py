"""The compiled node-frame byte loop against the Python reference: the same samples (every field, to
the bit), the same counters and the same buffered bytes after every chunk, on clean, corrupted,
resynchronised and wrapped streams in any chunking."""

from __future__ import annotations

import logging
import random
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.formats import node_frame
from drivers.formats.node_frame import (FLAG_FIFO_OVERFLOW, FLAG_MAG_FRESH, FLAG_MAG_OVERFLOW, FLAG_MAG_QMC,
                                        NodeFrameDecoder, crc16_ccitt_false, encode_imu_frame, pack_fs)

pytestmark = pytest.mark.skipif(not node_frame.compiled(), reason="the compiled node-frame decoder is not built")


def fields(s) -> tuple:
    """Every field of a sample, floats and arrays by their bytes (so -0.0 and NaN compare exactly)."""
    def b(x):
        return None if x is None else (x.dtype.str, x.shape, x.tobytes())

    return (s.node_id, s.seq, struct.pack("<d", s.t_dev), struct.pack("<d", s.t_host), b(s.gyr), b(s.acc),
            b(s.mag), struct.pack("<d", s.temp), s.flags, s.extra, type(s))


def pair(**options) -> tuple[NodeFrameDecoder, NodeFrameDecoder]:
    return NodeFrameDecoder(compiled=True, **options), NodeFrameDecoder(compiled=False, **options)


def check_same(chunks, t_hosts=None, flush=True, resets=(), **options) -> list:
    """Feed both decoders the same chunks; every return value, counter and buffer length agrees."""
    fast, ref = pair(**options)
    assert fast._core is not None and ref._core is None
    out = []
    for k, data in enumerate(chunks):
        t = 1000.0 + 0.01 * k if t_hosts is None else t_hosts[k]
        if k in resets:
            fast.reset()
            ref.reset()
        a, b = fast.feed(data, t), ref.feed(data, t)
        assert [fields(s) for s in a] == [fields(s) for s in b], k
        assert fast.stats.as_dict() == ref.stats.as_dict(), k
        assert fast.buffered == ref.buffered, k
        out += b
    if flush:
        a, b = fast.flush(2000.0), ref.flush(2000.0)
        assert [fields(s) for s in a] == [fields(s) for s in b]
        assert fast.stats.as_dict() == ref.stats.as_dict()
        assert fast.buffered == ref.buffered == 0
        out += b
    return out


def frames(n: int, rng: random.Random, node_ids=(7,), seq0: int = 0, t0_us: int = 0, step_us: int = 10_000) -> list:
    out = []
    for k in range(n):
        node = node_ids[k % len(node_ids)]
        flags = rng.choice([0, FLAG_MAG_FRESH, FLAG_MAG_FRESH, FLAG_MAG_FRESH | FLAG_MAG_QMC,
                            FLAG_MAG_FRESH | FLAG_MAG_OVERFLOW, FLAG_FIFO_OVERFLOW | FLAG_MAG_FRESH])
        mag = tuple(rng.choice([rng.randint(-2048, 2047), -4096]) if rng.random() < 0.05 else rng.randint(-2048, 2047)
                    for _ in range(3))
        fs = pack_fs(rng.randint(0, 3), rng.randint(0, 3), rng.randint(0, 7))
        out.append(encode_imu_frame(node, seq0 + k // len(node_ids), t0_us + step_us * (k // len(node_ids)),
                                    tuple(rng.randint(-32768, 32767) for _ in range(3)), rng.randint(-32768, 32767),
                                    tuple(rng.randint(-32768, 32767) for _ in range(3)), mag, flags, fs))
    return out


def chunked(data: bytes, rng: random.Random, most: int = 120) -> list[bytes]:
    out, pos = [], 0
    while pos < len(data):
        n = rng.randint(1, most)
        out.append(data[pos:pos + n])
        pos += n
    return out


def other_type_frame(n: int = 2) -> bytes:
    body = b"\xa5\x5a\x12" + bytes([n]) + b"\x00\x01\x00\x00\x00\x00\x00" + bytes(range(n))
    return body + struct.pack("<H", crc16_ccitt_false(body[2:]))


def test_clean_stream_of_several_nodes_in_any_chunking():
    rng = random.Random(1)
    data = b"".join(frames(600, rng, node_ids=(1, 2, 3)))
    out = check_same(chunked(data, rng))
    assert len(out) == 600


def test_wrapped_sequence_and_clock_reboots_duplicates_and_gaps():
    rng = random.Random(2)
    fs = frames(300, rng, seq0=0xFFF0, t0_us=0xFFFFFFFF - 1_000_000)  # both wrap
    fs = fs[:50] + fs[49:51] + fs[60:]  # a duplicate, then a gap
    fs += frames(40, rng, seq0=5, t0_us=3_000)  # the node rebooted: its clock began again
    out = check_same(chunked(b"".join(fs), rng))
    assert all(b.t_dev >= a.t_dev for a, b in zip(out, out[1:]))  # never decreases


def test_corruption_garbage_bad_lengths_other_types_and_resets():
    rng = random.Random(3)
    stream = bytearray()
    for f in frames(800, rng, node_ids=(4, 9)):
        r = rng.random()
        if r < 0.1:
            b = bytearray(f)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            stream += b
        elif r < 0.15:
            stream += f[:rng.randrange(1, len(f))]
        elif r < 0.2:
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        elif r < 0.23:
            stream += b"\xa5\x5a\x11" + bytes([rng.choice([0x16, 0x60, 0xFF, 3])])
        elif r < 0.25:
            stream += other_type_frame(rng.randrange(0, 20))
        elif r < 0.27:  # a type-1 frame of the wrong length, CRC valid
            body = b"\xa5\x5a\x11\x10" + bytes(7 + 16)
            stream += body + struct.pack("<H", crc16_ccitt_false(body[2:]))
        else:
            stream += f
        if rng.random() < 0.01:
            stream += b"\xa5"
    chunks = chunked(bytes(stream), rng, most=200)
    check_same(chunks, resets={len(chunks) // 3, len(chunks) // 2})


def test_node_id_filter_remaps_and_per_node_magnetometer_remaps(caplog):
    rng = random.Random(4)
    data = b"".join(frames(300, rng, node_ids=(1, 2, 3)))
    with caplog.at_level(logging.WARNING, logger="drivers.formats.node_frame"):
        check_same(chunked(data, rng), node_id=2, remap="y,-x,z", mag_remap="x,-y,-z")
    assert sum("node id 1 where node id 2" in r.getMessage() for r in caplog.records) == 2  # once per decoder
    check_same(chunked(data, rng), remap="-z,y,x", node_mag_remaps={1: "y,x,-z", 3: None}, mag_remap="-x,y,z")
    check_same(chunked(data, rng), max_payload=22)


def test_flush_frees_frames_behind_a_garbage_length():
    rng = random.Random(5)
    fs = frames(5, rng)
    check_same([b"\xa5\x5a\x11\x60" + b"".join(fs)])
    check_same([fs[0][:20]])


def test_non_finite_arrival_times_pass_through():
    rng = random.Random(6)
    fs = frames(6, rng)
    check_same(fs, t_hosts=[float("nan"), 1.0, float("inf"), -0.0, 5e9, 1e-300])


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=600), st.integers(1, 64), st.integers(0, 10_000))
def test_random_bytes_around_frames_property(junk, cut, seed):
    rng = random.Random(seed)
    fs = frames(6, rng, node_ids=(0, 255))
    data = junk[:len(junk) // 2] + b"".join(fs[:3]) + junk[len(junk) // 2:] + b"".join(fs[3:])
    check_same([data[i:i + cut] for i in range(0, len(data), cut)])


def test_compiled_refused_when_not_built(monkeypatch):
    monkeypatch.setattr(node_frame, "_node_frame_accel", None)
    with pytest.raises(ValueError, match="not built"):
        NodeFrameDecoder(compiled=True)
    assert NodeFrameDecoder()._core is None
    np.testing.assert_array_equal(NodeFrameDecoder().feed(frames(1, random.Random(7))[0], 0.0)[0].gyr.shape, (3,))
