"""Giving glibc's freed-but-kept heap pages back to the system while an output writes.

Why: saving an ``.rrd`` at 17 nodes, the process's memory in use stays flat (glibc's ``mallinfo2``:
about 21 MiB in use, Python's allocated blocks flat, the Rerun SDK's own mimalloc arenas flat) while
the memory glibc holds *free* grows (5.9 -> 14.7 MiB in the first 8 minutes) and the resident size
with it. Free chunks inside glibc's heaps stay resident: a heap gives pages back to the system only
from its top. The likely source of the holes (not traced allocation by allocation): the rows are made
by the reading thread and freed by the file output's thread up to a file period later, among
short-lived temporaries of both. Capping the arenas (``MALLOC_ARENA_MAX=2``) does not change it. ``malloc_trim(0)`` returns the whole free pages inside
the heaps (``madvise``), which is exactly that memory; the file output calls it at most once per
:data:`TRIM_PERIOD_S` (about 2 ms of CPU each time at 17 nodes, see docs/rerun.md).

On a C library without ``malloc_trim`` (musl, macOS, Windows) :func:`release_free_heap` does nothing.
"""

from __future__ import annotations

import ctypes
import threading
import time

#: least seconds between two trims of the process's heaps (every output of the process together)
TRIM_PERIOD_S = 10.0

_lock = threading.Lock()
_last = -float("inf")
_trim = None  # glibc's malloc_trim, False when there is none, None before the first look


def _malloc_trim():
    global _trim
    if _trim is None:
        try:
            fn = ctypes.CDLL(None).malloc_trim  # the C library the process runs on (no lookup of files)
            fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
            _trim = fn
        except (OSError, AttributeError):
            _trim = False
    return _trim


def available() -> bool:
    """True when the C library has ``malloc_trim`` (glibc)."""
    return bool(_malloc_trim())


def release_free_heap(period: float = TRIM_PERIOD_S, *, clock=time.monotonic) -> bool:
    """``malloc_trim(0)`` unless the process trimmed less than ``period`` seconds ago (by any thread);
    True when it trimmed. ``period`` 0 trims every call."""
    global _last
    fn = _malloc_trim()
    if not fn:
        return False
    now = clock()
    with _lock:
        if now - _last < period:
            return False
        _last = now
    fn(0)
    return True
