"""The file output gives glibc's free heap pages back to the system (``malloc_trim``) at most once per
trim period: the memory a long save holds free in the holes of its heaps is not kept resident."""

from __future__ import annotations

import ctypes
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hmcs_daemon.sinks.rerun import RerunSink, heap, output
from tests.test_rerun_sink import _rows


def _rss_mib() -> float:
    """Resident MiB, from the page tables (``smaps_rollup``): ``VmRSS`` in ``status`` is kept per
    thread and may lag by up to 64 pages a thread (proc(5)), MiBs in a process with many threads."""
    with open("/proc/self/smaps_rollup") as f:
        for line in f:
            if line.startswith("Rss:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no Rss in smaps_rollup")


@pytest.fixture
def fresh_throttle(monkeypatch):
    monkeypatch.setattr(heap, "_last", -float("inf"))


@pytest.mark.skipif(not heap.available(), reason="needs glibc's malloc_trim")
def test_a_heap_full_of_holes_is_given_back(fresh_throttle):
    """24 MiB of 1 KiB blocks, freed except one in 32 (each kept block pins the heap below the next
    hole, as long-lived rows do between temporaries): glibc keeps the holes resident until trimmed."""
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    got: dict[str, float] = {}

    def fragment() -> None:  # in a thread of its own: its own glibc arena, as the daemon's threads
        blocks = []
        for _ in range(24 * 1024):
            p = libc.malloc(1000)
            ctypes.memset(p, 1, 1000)
            blocks.append(p)
        kept = blocks[::32]
        for i, p in enumerate(blocks):
            if i % 32:
                libc.free(p)
        got["held"] = _rss_mib()
        got["trimmed"] = heap.release_free_heap(0.0)
        got["after"] = _rss_mib()
        for p in kept:
            libc.free(p)

    t = threading.Thread(target=fragment)
    t.start()
    t.join(60)
    assert got["trimmed"] is True
    assert got["held"] - got["after"] > 12.0, got  # most of the 23 MiB of holes went back


def test_trims_at_most_once_per_period(fresh_throttle, monkeypatch):
    calls = []
    monkeypatch.setattr(heap, "_trim", lambda pad: calls.append(pad) or 1)
    now = [100.0]
    clock = lambda: now[0]  # noqa: E731
    assert heap.release_free_heap(10.0, clock=clock)
    now[0] = 105.0
    assert not heap.release_free_heap(10.0, clock=clock)  # 5 s after the last
    now[0] = 110.5
    assert heap.release_free_heap(10.0, clock=clock)
    assert calls == [0, 0]


def test_without_malloc_trim_nothing_happens(fresh_throttle, monkeypatch):
    monkeypatch.setattr(heap, "_trim", False)
    assert not heap.release_free_heap(0.0)


@pytest.mark.parametrize("trim_period", [0.0, 0.01])
def test_the_file_output_trims_once_per_period(tmp_path, monkeypatch, trim_period):
    calls = []
    monkeypatch.setattr(output, "release_free_heap", lambda period: calls.append(period) or True)
    sink = RerunSink(save=tmp_path / "t.rrd", blueprint=False, file_period=0.05)
    sink.file.trim_period = trim_period  # checked at each period's first step, in the output's thread
    for o in _rows(50):
        sink.handle(o)
    time.sleep(0.5)  # about ten file periods
    sink.close()
    if trim_period == 0:
        assert calls == [] and sink.file.trims == 0
    else:
        assert calls and set(calls) == {trim_period}
        assert sink.file.trims == len(calls)
        assert len(calls) <= 0.6 / 0.05 + 2  # checked once per file period, not per row or step


#: the measurement of the test below, run in a process of its own: a thread gets an arena of its own only
#: while glibc has fewer than its limit (8 per core); in the suite's process, after hundreds of threads,
#: a new thread may be handed an existing arena, the main heap among them
_THREAD_HEAP_PROBE = """
import json, sys, threading, time
sys.path.insert(0, sys.argv[1])
from hmcs_daemon.sinks.rerun import heap
from tests.test_rerun_heap import _rss_mib
from tools.rerun_mem_probe import mem_detail, smaps_breakdown

got = {}

def allocate():  # a thread's own glibc heap, 8 MiB of it touched and held
    heap.release_free_heap(0.0)  # a heap reused from an ended thread holds no resident free pages
    got["before"] = smaps_breakdown()
    blocks = [bytearray(4000) for _ in range(2048)]
    got["during"] = smaps_breakdown()
    del blocks

threads = smaps_breakdown()["threads"]
t = threading.Thread(target=allocate)
t.start()
t.join(60)
# join() returns when Python is done with the thread, before the system thread has run glibc's exit
# path, which hands back its arena's free pages: measure once the kernel has counted the thread gone
deadline = time.monotonic() + 10.0
while smaps_breakdown()["threads"] > threads and time.monotonic() < deadline:
    time.sleep(0.01)
print(json.dumps({"got": got, "threads": threads, "detail": mem_detail(), "rss": _rss_mib()}))
"""


@pytest.mark.skipif(not heap.available(), reason="glibc's heaps")
def test_the_breakdown_adds_up_to_the_resident_size_and_finds_a_threads_heap():
    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, "-c", _THREAD_HEAP_PROBE, str(root)], cwd=root, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.strip().splitlines()[-1])
    got, threads, d = out["got"], out["threads"], out["detail"]
    kinds = ("heap", "arenas", "mimalloc", "anon", "stack", "file")
    assert got["during"]["arenas"] - got["before"]["arenas"] > 6.0, got
    assert got["during"]["threads"] == threads + 1
    assert abs(sum(d[k] for k in kinds) - out["rss"]) < 3.0, d
    assert d["malloc_used"] > 0 and d["py_blocks"] > 0
