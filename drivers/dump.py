"""Recording files ("dumps"): a link's raw bytes with their arrival times, lossless.

A dump keeps exactly what a transport delivered, chunk by chunk, so replaying it runs the decoder
and the pipeline on the same bytes at the same (recorded) arrival times as the live run.

Layout (all integers little-endian)::

    offset      size  field
    0           8     magic b"HMCSDUMP"
    8           2     format version, uint16 (2; readers also read 1)
    10          4     metadata length M, uint32
    14          M     metadata, a UTF-8 JSON object (keys below)
    14+M        ...   records, back to back, until the end of the file:
                      2  record marker b"\xd7\x4d" (version 2 only)
                      8  arrival time t_host, int64 nanoseconds (host monotonic clock of the recording)
                      4  length L, uint32 (L >= 1; the writer never stores an empty chunk)
                      4  CRC-32 (zlib) of the time, length and data bytes (version 2 only)
                      L  the bytes, verbatim

Corruption (a flipped bit, a torn write in the middle of a file): a version-2 record whose marker or
CRC does not match, or any record whose length or time is implausible (longer than the rest of the
file or than :data:`MAX_RECORD`; in version 1, a time more than a day from its neighbour's), is skipped: the
reader scans forward to the next plausible record (version 2: a marker whose record passes its CRC;
version 1: a header whose record is followed by another plausible header or by the end of the
file), logs the byte offset and counts it in :attr:`DumpReader.corrupt_records` and
:attr:`DumpReader.bytes_skipped`. Version 1 has no checksum, so a flip inside a chunk's bytes is only
caught downstream (by the wire format's CRC).

Metadata keys written by :class:`DumpWriter`: ``node`` (node or link name), ``url`` (the transport
URL), ``wire_format`` (decoder name, e.g. ``"hmcs"``), ``start_wall_time`` (ISO 8601 UTC),
``start_unix`` (seconds since the epoch), ``start_monotonic`` (the recording host's monotonic clock
at the same instant, so arrival times can be put on the wall clock), ``hmcs_version``; plus any
caller-supplied keys. Readers ignore keys they do not know.

Crash tolerance: the writer flushes to the operating system at least every ``flush_interval_s``
seconds, so a killed process loses at most that much. A reader that meets a record cut short by the
end of the file (or a zero-filled tail, which some file systems leave after a power loss: a record
of length 0) keeps every earlier record, stops there and reports the byte offset in
:attr:`DumpReader.truncated_at` and in a warning.

Plain raw dumps (no magic, e.g. ``cat /dev/rfcomm0 > dump.bin``) are read as one stream of chunks
with no arrival times (``t_host`` is NaN); :class:`drivers.transports.replay.ReplayTransport`
gives them synthetic times. Errors raise :class:`drivers.errors.FormatError` naming the file and
byte offset.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import mmap
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from drivers.errors import FormatError

log = logging.getLogger(__name__)

MAGIC = b"HMCSDUMP"
VERSION = 2  # written; readers read 1 and 2
READ_VERSIONS = (1, 2)
_PREAMBLE = struct.Struct("<8sHI")  # magic, version, metadata length
_RECORD = struct.Struct("<qI")  # t_host ns, length (version 1)
RECORD_MARKER = b"\xd7\x4d"
_RECORD2 = struct.Struct("<2sqII")  # marker, t_host ns, length, CRC-32 (version 2)
_MAX_TIME_STEP_NS = 86_400 * 10**9  # neighbouring records more than a day apart: a corrupt time
MAX_METADATA = 1 << 20
MAX_RECORD = 1 << 24  # 16 MiB: far above any transport chunk; larger means a corrupt file
RAW_CHUNK = 4096


def _hmcs_version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version
    except ImportError:  # pragma: no cover
        return "unknown"
    try:
        return version("hmcs")
    except PackageNotFoundError:
        return "unknown"


def is_dump(path: str | os.PathLike) -> bool:
    """True when ``path`` starts with the dump magic (False for raw byte dumps)."""
    with open(path, "rb") as f:
        return f.read(len(MAGIC)) == MAGIC


class DumpWriter:
    """Writes a dump file. Use as a context manager, or call :meth:`close` (idempotent).

    Thread-safe: :meth:`close` from another thread (a signal handler's shutdown) never tears a record.

    :param path: file to create (an existing file is replaced).
    :param node: node or link name; :param url: transport URL; :param wire_format: decoder name.
    :param metadata: further JSON-serialisable keys.
    :param flush_interval_s: flush to the OS at least this often while writing, seconds.
    :param clock: monotonic clock deciding when to flush (injectable for tests).
    """

    def __init__(self, path: str | os.PathLike, *, node: str | None = None, url: str | None = None,
                 wire_format: str | None = None, metadata: dict[str, Any] | None = None,
                 flush_interval_s: float = 0.5, clock: Callable[[], float] = time.monotonic) -> None:
        if flush_interval_s < 0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s!r}")
        self.path = Path(path)
        self._clock = clock
        self.flush_interval_s = flush_interval_s
        now_unix = time.time()
        meta: dict[str, Any] = {
            "node": node, "url": url, "wire_format": wire_format,
            "start_wall_time": _dt.datetime.fromtimestamp(now_unix, _dt.timezone.utc).isoformat(),
            "start_unix": now_unix, "start_monotonic": time.monotonic(), "hmcs_version": _hmcs_version(),
        }
        meta.update(metadata or {})
        try:
            blob = json.dumps(meta, ensure_ascii=False, allow_nan=False).encode("utf-8")
        except (TypeError, ValueError) as err:
            raise ValueError(f"dump metadata must be JSON-serialisable: {err}") from err
        if len(blob) > MAX_METADATA:
            raise ValueError(f"dump metadata is {len(blob)} bytes; at most {MAX_METADATA}")
        self.metadata = meta
        self._lock = threading.Lock()
        self._f: BinaryIO | None = open(self.path, "wb")
        try:
            self._f.write(_PREAMBLE.pack(MAGIC, VERSION, len(blob)) + blob)
            self._f.flush()
        except BaseException:
            f, self._f = self._f, None
            try:
                f.close()
            except OSError:
                pass
            raise
        self._last_flush = clock()
        self.records = 0
        self.bytes = 0

    @property
    def closed(self) -> bool:
        return self._f is None

    def write(self, data: bytes, t_host: float) -> None:
        """Append one chunk that arrived at ``t_host`` (seconds, host monotonic clock). Empty chunks
        are skipped (they carry nothing; a length of 0 marks a zero-filled tail)."""
        if not data:
            return
        if not math.isfinite(t_host):
            raise ValueError(f"arrival time must be finite, got {t_host!r}")
        if len(data) > MAX_RECORD:
            raise ValueError(f"chunk of {len(data)} bytes exceeds the {MAX_RECORD}-byte record limit")
        t_ns, data = round(t_host * 1e9), bytes(data)
        tl = _RECORD.pack(t_ns, len(data))
        record = _RECORD2.pack(RECORD_MARKER, t_ns, len(data), zlib.crc32(data, zlib.crc32(tl))) + data
        with self._lock:
            f = self._f
            if f is None:
                raise ValueError(f"{self.path}: dump is closed")
            f.write(record)
            self.records += 1
            self.bytes += len(data)
            if self._clock() - self._last_flush >= self.flush_interval_s:
                f.flush()
                self._last_flush = self._clock()

    def flush(self) -> None:
        """Hand buffered records to the operating system."""
        with self._lock:
            if self._f is not None:
                self._f.flush()
                self._last_flush = self._clock()

    def close(self) -> None:
        """Flush, sync to disk and close. Idempotent."""
        with self._lock:
            f, self._f = self._f, None
        if f is None:
            return
        try:
            f.flush()
            os.fsync(f.fileno())
        finally:
            f.close()

    def __enter__(self) -> "DumpWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DumpReader:
    """Reads a dump (or a plain raw byte file) as ``(t_host, bytes)`` chunks.

    The header is read and checked on construction; iterating streams the records from the file.

    :param path: the file.
    :param raw_chunk: chunk size in bytes for raw files.
    :ivar raw: True for a raw byte file (no header, no arrival times).
    :ivar metadata: the header's metadata (``{}`` for raw files).
    :ivar truncated_at: byte offset of a cut-short last record after iteration, else ``None``.
    :ivar records: chunks yielded by the last iteration.
    :ivar corrupt_records: corrupt stretches skipped by the last iteration (each logged with its offset).
    :ivar bytes_skipped: bytes those stretches held.
    """

    def __init__(self, path: str | os.PathLike, raw_chunk: int = RAW_CHUNK) -> None:
        if raw_chunk < 1:
            raise ValueError(f"raw_chunk must be >= 1, got {raw_chunk!r}")
        self.path = Path(path)
        self.raw_chunk = raw_chunk
        self.truncated_at: int | None = None
        self.records = 0
        self.corrupt_records = 0
        self.bytes_skipped = 0
        self.metadata: dict[str, Any] = {}
        self.version: int | None = None
        self.size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(_PREAMBLE.size)
            if not head.startswith(MAGIC[:len(head)]) or not head:
                self.raw = True
                self._data_offset = 0
                return
            self.raw = False
            if len(head) < _PREAMBLE.size:
                raise self._error(len(head), f"header cut short ({len(head)} of {_PREAMBLE.size} bytes)")
            _, self.version, mlen = _PREAMBLE.unpack(head)
            if self.version not in READ_VERSIONS:
                raise self._error(8, f"dump version {self.version} is not supported (this reader knows "
                                     f"{', '.join(map(str, READ_VERSIONS))})")
            if mlen > MAX_METADATA:
                raise self._error(10, f"metadata length {mlen} exceeds {MAX_METADATA} bytes")
            blob = f.read(mlen)
            if len(blob) < mlen:
                raise self._error(_PREAMBLE.size, f"metadata cut short ({len(blob)} of {mlen} bytes)")
            try:
                meta = json.loads(blob.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise self._error(_PREAMBLE.size, f"metadata is not UTF-8 JSON: {err}") from err
            if not isinstance(meta, dict):
                raise self._error(_PREAMBLE.size, f"metadata must be a JSON object, got {type(meta).__name__}")
            self.metadata = meta
            self._data_offset = _PREAMBLE.size + mlen

    def _error(self, offset: int, what: str) -> FormatError:
        return FormatError(f"{self.path}: byte offset {offset}: {what}")

    def __iter__(self) -> Iterator[tuple[float, bytes]]:
        self.records = 0
        self.truncated_at = None
        self.corrupt_records = 0
        self.bytes_skipped = 0
        with open(self.path, "rb") as f:
            f.seek(self._data_offset)
            if self.raw:
                while chunk := f.read(self.raw_chunk):
                    self.records += 1
                    yield math.nan, chunk
                return
            size = os.fstat(f.fileno()).st_size
            if size <= self._data_offset:
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                parse = self._record_v2 if self.version == 2 else self._record_v1
                offset, prev_t = self._data_offset, None
                while offset < size:
                    got = parse(buf, offset, size, prev_t)
                    if isinstance(got, tuple):
                        t_ns, data, end = got
                        self.records += 1
                        prev_t = t_ns
                        yield t_ns / 1e9, data  # exact for times from a ns clock, as monotonic() gives
                        offset = end
                        continue
                    # not a record here: cut short at the end, a zero-filled tail, or corruption
                    nxt = self._resync(buf, offset + 1, size, prev_t, parse)
                    if nxt is None:
                        self._truncated(offset, got)
                        return
                    self.corrupt_records += 1
                    self.bytes_skipped += nxt - offset
                    log.warning("%s: byte offset %d: %s; skipped %d bytes to the next record at byte offset %d",
                                self.path, offset, got, nxt - offset, nxt)
                    offset = nxt

    def _plausible_time(self, t_ns: int, prev_t: int | None) -> bool:
        return prev_t is None or abs(t_ns - prev_t) <= _MAX_TIME_STEP_NS

    def _record_v2(self, buf, offset: int, size: int, prev_t: int | None):
        """``(t_ns, data, end)`` of the version-2 record at ``offset``, or why there is none."""
        if size - offset < _RECORD2.size:
            if not any(buf[offset:size]):
                return "zero-filled tail (after a crash?)"
            return f"record header cut short ({size - offset} of {_RECORD2.size} bytes)"
        marker, t_ns, n, crc = _RECORD2.unpack_from(buf, offset)
        if marker != RECORD_MARKER:
            if not any(buf[offset:min(size, offset + 4096)]):
                return "zero-filled tail (after a crash?)"
            return "no record marker"
        if n == 0 or n > MAX_RECORD:
            return f"record claims {n} bytes (limit {MAX_RECORD})"
        start = offset + _RECORD2.size
        if start + n > size:
            return f"record cut short ({size - start} of {n} bytes)"
        data = bytes(buf[start:start + n])
        if zlib.crc32(data, zlib.crc32(buf[offset + 2:offset + 14])) != crc:
            return "record CRC mismatch"
        return t_ns, data, start + n  # the CRC covers the time too: no plausibility guess needed

    def _record_v1(self, buf, offset: int, size: int, prev_t: int | None, check_next: bool = True):
        """``(t_ns, data, end)`` of the version-1 record at ``offset``, or why there is none. Without a
        checksum, a record counts as plausible when its length fits and its time is near the previous
        one, and (``check_next``) it is followed by the end of the file or another plausible header."""
        if size - offset < _RECORD.size:
            return f"record header cut short ({size - offset} of {_RECORD.size} bytes)"
        t_ns, n = _RECORD.unpack_from(buf, offset)
        if n == 0:
            return "zero-length record (a zero-filled tail after a crash?)"
        if n > MAX_RECORD:
            return f"record claims {n} bytes (limit {MAX_RECORD})"
        start = offset + _RECORD.size
        if start + n > size:
            return f"record cut short ({size - start} of {n} bytes)"
        if not self._plausible_time(t_ns, prev_t):
            return f"record time {t_ns} ns is more than a day from the previous record's"
        end = start + n
        if check_next and end < size:
            nxt = self._record_v1(buf, end, size, t_ns, check_next=False)
            if not isinstance(nxt, tuple) and size - end >= _RECORD.size and "cut short" not in nxt:
                if any(buf[end:min(size, end + 4096)]):  # a zero tail after it is the crash case
                    return f"the record after it is implausible ({nxt})"
        return t_ns, bytes(buf[start:end]), end

    def _resync(self, buf, start: int, size: int, prev_t: int | None, parse) -> int | None:
        """The byte offset of the next plausible record at or after ``start``, or ``None``."""
        if parse == self._record_v2:
            pos = start
            while True:
                pos = buf.find(RECORD_MARKER, pos, size)
                if pos < 0:
                    return None
                if isinstance(parse(buf, pos, size, prev_t), tuple):
                    return pos
                pos += 1
        for pos in range(start, size - _RECORD.size + 1):
            if isinstance(parse(buf, pos, size, prev_t), tuple):
                return pos
        return None

    def _truncated(self, offset: int, what: str) -> None:
        self.truncated_at = offset
        log.warning("%s: byte offset %d: %s; keeping the %d records before it", self.path, offset, what,
                    self.records)

    def read_all(self) -> list[tuple[float, bytes]]:
        """Every chunk as a list."""
        return list(self)

    def __repr__(self) -> str:
        kind = "raw" if self.raw else f"v{self.version}"
        return f"DumpReader({str(self.path)!r}, {kind}, {self.size} bytes)"
