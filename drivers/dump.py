"""Recording files ("dumps"): a link's raw bytes with their arrival times, lossless.

A dump keeps exactly what a transport delivered, chunk by chunk, so replaying it runs the decoder
and the pipeline on the same bytes at the same (recorded) arrival times as the live run.

Layout (all integers little-endian)::

    offset      size  field
    0           8     magic b"HMCSDUMP"
    8           2     format version, uint16 (1)
    10          4     metadata length M, uint32
    14          M     metadata, a UTF-8 JSON object (keys below)
    14+M        ...   records, back to back, until the end of the file:
                      8  arrival time t_host, int64 nanoseconds (host monotonic clock of the recording)
                      4  length L, uint32 (L >= 1; the writer never stores an empty chunk)
                      L  the bytes, verbatim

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
import os
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from drivers.errors import FormatError

log = logging.getLogger(__name__)

MAGIC = b"HMCSDUMP"
VERSION = 1
_PREAMBLE = struct.Struct("<8sHI")  # magic, version, metadata length
_RECORD = struct.Struct("<qI")  # t_host ns, length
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
        record = _RECORD.pack(round(t_host * 1e9), len(data)) + bytes(data)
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
    """

    def __init__(self, path: str | os.PathLike, raw_chunk: int = RAW_CHUNK) -> None:
        if raw_chunk < 1:
            raise ValueError(f"raw_chunk must be >= 1, got {raw_chunk!r}")
        self.path = Path(path)
        self.raw_chunk = raw_chunk
        self.truncated_at: int | None = None
        self.records = 0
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
            if self.version != VERSION:
                raise self._error(8, f"dump version {self.version} is not supported (this reader knows {VERSION})")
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
        with open(self.path, "rb") as f:
            f.seek(self._data_offset)
            if self.raw:
                while chunk := f.read(self.raw_chunk):
                    self.records += 1
                    yield math.nan, chunk
                return
            offset = self._data_offset
            while True:
                head = f.read(_RECORD.size)
                if not head:
                    return
                if len(head) < _RECORD.size:
                    self._truncated(offset, f"record header cut short ({len(head)} of {_RECORD.size} bytes)")
                    return
                t_ns, n = _RECORD.unpack(head)
                if n == 0:
                    self._truncated(offset, "zero-length record (a zero-filled tail after a crash?)")
                    return
                if n > MAX_RECORD:
                    raise self._error(offset, f"record claims {n} bytes (limit {MAX_RECORD}): corrupt file")
                data = f.read(n)
                if len(data) < n:
                    self._truncated(offset, f"record cut short ({len(data)} of {n} bytes)")
                    return
                self.records += 1
                yield t_ns / 1e9, data  # exact for times that came from a ns clock, as monotonic() does
                offset += _RECORD.size + n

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
