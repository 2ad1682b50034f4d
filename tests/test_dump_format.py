"""Recording files: round trip, crash tolerance, raw dumps, header errors with byte offsets."""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.dump import MAGIC, DumpReader, DumpWriter, is_dump
from drivers.errors import FormatError
from drivers.fakes import FakeClock

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def chunks_and_times(n=20):
    t0 = time.monotonic_ns()
    return [((t0 + i * 9_876_543) / 1e9, bytes((i + j) & 0xFF for j in range(1 + i % 7))) for i in range(n)]


def write(path, recs, **kw):
    with DumpWriter(path, node="left_forearm", url="/dev/rfcomm0", wire_format="hmcs", **kw) as w:
        for t, d in recs:
            w.write(d, t)
    return path


def test_round_trip_is_lossless(tmp_path):
    recs = chunks_and_times()
    p = write(tmp_path / "a.hmcsdump", recs, metadata={"baud": 115200})
    r = DumpReader(p)
    assert not r.raw and r.version == 2
    got = r.read_all()
    assert got == recs  # bytes and times identical (times from a ns clock survive exactly)
    assert r.truncated_at is None and r.records == len(recs)
    m = r.metadata
    assert (m["node"], m["url"], m["wire_format"], m["baud"]) == ("left_forearm", "/dev/rfcomm0", "hmcs", 115200)
    assert m["start_wall_time"].endswith("+00:00") and "hmcs_version" in m
    assert math.isfinite(m["start_unix"]) and math.isfinite(m["start_monotonic"])
    assert is_dump(p)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e6, 1e6), st.binary(min_size=1, max_size=300)), max_size=30))
def test_round_trip_property(tmp_path_factory, recs):
    p = write(tmp_path_factory.mktemp("d") / "p.hmcsdump", recs)
    got = DumpReader(p).read_all()
    assert [d for _, d in got] == [d for _, d in recs]
    assert all(abs(a - t) <= 1e-9 for (a, _), (t, _) in zip(got, recs))  # nanosecond resolution


def test_every_truncation_point_keeps_earlier_records(tmp_path):
    recs = chunks_and_times(5)
    full = write(tmp_path / "f.hmcsdump", recs).read_bytes()
    header_len = 14 + struct.unpack_from("<I", full, 10)[0]
    offsets = [header_len]
    for _, d in recs:
        offsets.append(offsets[-1] + 18 + len(d))
    cut_path = tmp_path / "cut.hmcsdump"
    for cut in range(header_len, len(full)):
        cut_path.write_bytes(full[:cut])
        r = DumpReader(cut_path)
        got = r.read_all()
        complete = sum(1 for o in offsets[1:] if o <= cut)
        assert got == recs[:complete]
        if cut in offsets:
            assert r.truncated_at is None
        else:
            assert r.truncated_at == offsets[complete]


def test_truncation_is_reported_with_offset(tmp_path, caplog):
    recs = chunks_and_times(3)
    p = write(tmp_path / "t.hmcsdump", recs)
    data = p.read_bytes()
    p.write_bytes(data[:-2])
    r = DumpReader(p)
    assert len(r.read_all()) == 2
    assert r.truncated_at == len(data) - 18 - len(recs[-1][1])
    assert f"byte offset {r.truncated_at}" in caplog.text and str(p) in caplog.text


def test_zero_filled_tail_after_a_crash(tmp_path):
    recs = chunks_and_times(4)
    p = write(tmp_path / "z.hmcsdump", recs)
    size = p.stat().st_size
    with open(p, "ab") as f:
        f.write(bytes(4096))
    r = DumpReader(p)
    assert r.read_all() == recs
    assert r.truncated_at == size


def test_killed_writer_leaves_a_readable_file(tmp_path):
    p = tmp_path / "killed.hmcsdump"
    code = (
        "import os, sys\n"
        "from drivers.dump import DumpWriter\n"
        f"w = DumpWriter({str(p)!r}, node='n', flush_interval_s=0.0)\n"
        "for i in range(100):\n"
        "    w.write(bytes([i]) * 10, 1.0 + i)\n"
        "w._f.write(b'\\x00\\x01\\x02')  # half a record header, never flushed by a close\n"
        "w._f.flush()\n"
        "os._exit(9)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, timeout=30)
    assert res.returncode == 9
    r = DumpReader(p)
    got = r.read_all()
    assert len(got) == 100 and got[-1] == (100.0, bytes([99]) * 10)
    assert r.truncated_at == p.stat().st_size - 3


def test_writer_flushes_on_its_interval(tmp_path):
    clock = FakeClock()
    p = tmp_path / "f.hmcsdump"
    w = DumpWriter(p, flush_interval_s=0.5, clock=clock)
    w.write(b"abc", 1.0)
    assert DumpReader(p).read_all() == []  # still buffered in the process
    clock.advance(0.6)
    w.write(b"def", 2.0)
    assert DumpReader(p).read_all() == [(1.0, b"abc"), (2.0, b"def")]
    w.close()
    w.close()  # idempotent
    assert w.closed
    with pytest.raises(ValueError):
        w.write(b"x", 3.0)


def test_writer_rejects_bad_input(tmp_path):
    with DumpWriter(tmp_path / "w.hmcsdump") as w:
        w.write(b"", 1.0)  # nothing to store
        with pytest.raises(ValueError):
            w.write(b"x", float("nan"))
        assert w.records == 0
    with pytest.raises(ValueError):
        DumpWriter(tmp_path / "m.hmcsdump", metadata={"bad": object()})
    with pytest.raises(ValueError):
        DumpWriter(tmp_path / "i.hmcsdump", flush_interval_s=-1)


def test_raw_dump_is_one_chunk_stream_without_times(tmp_path):
    blob = bytes(range(256)) * 40  # e.g. cat /dev/rfcomm0 > dump.bin
    p = tmp_path / "dump.bin"
    p.write_bytes(blob)
    r = DumpReader(p, raw_chunk=1000)
    assert r.raw and r.metadata == {} and not is_dump(p)
    got = r.read_all()
    assert b"".join(d for _, d in got) == blob
    assert [len(d) for _, d in got] == [1000] * 10 + [240]
    assert all(math.isnan(t) for t, _ in got)
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    assert DumpReader(empty).read_all() == []


def header(version=1, meta=b"{}", mlen=None):
    return MAGIC + struct.pack("<HI", version, len(meta) if mlen is None else mlen) + meta


@pytest.mark.parametrize("blob,offset,what", [
    (header(version=3), 8, "version 3"),
    (header(meta=b'{"a": 1}', mlen=50), 14, "metadata cut short"),
    (header(meta=b"{not json"), 14, "not UTF-8 JSON"),
    (header(meta=b"[1, 2]"), 14, "JSON object"),
    (header(meta=b"\xff\xfe"), 14, "not UTF-8"),
    (MAGIC + b"\x01\x00", 10, "header cut short"),
    (header(mlen=1 << 30), 10, "metadata length"),
])
def test_bad_headers_name_the_file_and_offset(tmp_path, blob, offset, what):
    p = tmp_path / "bad.hmcsdump"
    p.write_bytes(blob)
    with pytest.raises(FormatError) as e:
        DumpReader(p)
    assert str(p) in str(e.value) and f"byte offset {offset}" in str(e.value) and what in str(e.value)


def test_a_huge_record_length_at_the_end_is_a_cut_short_tail(tmp_path):
    recs = chunks_and_times(2)
    p = write(tmp_path / "c.hmcsdump", recs)
    size = p.stat().st_size
    with open(p, "ab") as f:
        f.write(struct.pack("<2sqII", b"\xd7\x4d", 5, 0xFFFFFFF0, 0) + b"xx")
    r = DumpReader(p)
    assert r.read_all() == recs and r.truncated_at == size and r.corrupt_records == 0


def record_offsets(path, recs) -> list[int]:
    data = path.read_bytes()
    o = [14 + struct.unpack_from("<I", data, 10)[0]]
    for _, d in recs:
        o.append(o[-1] + 18 + len(d))
    return o


@pytest.mark.parametrize("where", ["marker", "time", "length", "crc", "data"])
def test_a_flipped_bit_skips_that_record_only_and_counts_it(tmp_path, where, caplog):
    recs = chunks_and_times(10)
    p = write(tmp_path / "f.hmcsdump", recs)
    offs = record_offsets(p, recs)
    at = offs[4] + {"marker": 1, "time": 6, "length": 11, "crc": 15, "data": 18}[where]
    data = bytearray(p.read_bytes())
    data[at] ^= 0x10
    p.write_bytes(bytes(data))
    r = DumpReader(p)
    got = r.read_all()
    assert got == recs[:4] + recs[5:], where
    assert r.corrupt_records == 1 and r.bytes_skipped == offs[5] - offs[4] and r.truncated_at is None
    assert f"byte offset {offs[4]}" in caplog.text and str(p) in caplog.text


def write_v1(path, recs) -> None:
    meta = b'{"node": "old"}'
    body = b"".join(struct.pack("<qI", round(t * 1e9), len(d)) + d for t, d in recs)
    path.write_bytes(MAGIC + struct.pack("<HI", 1, len(meta)) + meta + body)


def test_version_1_dumps_still_read_and_a_corrupt_length_is_skipped(tmp_path):
    recs = chunks_and_times(10)
    p = tmp_path / "v1.hmcsdump"
    write_v1(p, recs)
    r = DumpReader(p)
    assert r.version == 1 and r.read_all() == recs and r.metadata == {"node": "old"}
    data = bytearray(p.read_bytes())
    off = 14 + 15 + sum(12 + len(d) for _, d in recs[:3])
    struct.pack_into("<I", data, off + 8, 0x7FFFFF)  # record 3 claims 8 MB
    p.write_bytes(bytes(data))
    r = DumpReader(p)
    assert r.read_all() == recs[:3] + recs[4:] and r.corrupt_records == 1


def test_close_from_another_thread_never_tears_a_record(tmp_path):
    import threading

    p = tmp_path / "threads.hmcsdump"
    w = DumpWriter(p, flush_interval_s=0.0)
    stop = threading.Event()

    def writer():
        i = 0
        while not stop.is_set():
            try:
                w.write(bytes([i & 0xFF]) * 200, float(i))
            except ValueError:  # closed under us
                return
            i += 1

    th = threading.Thread(target=writer)
    th.start()
    while w.records < 200:
        time.sleep(0.001)
    w.close()
    stop.set()
    th.join(5)
    r = DumpReader(p)
    got = r.read_all()
    assert r.truncated_at is None and len(got) == w.records
    assert all(d == bytes([int(t) & 0xFF]) * 200 for t, d in got)
