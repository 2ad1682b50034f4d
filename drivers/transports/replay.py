"""Replay of a recording file (:mod:`drivers.dump`) as a transport.

URL: ``replay:PATH[?speed=1.0&raw_bps=3500&raw_chunk=35]``.

- ``speed``: 1.0 replays in recorded time, 2.0 twice as fast, 0 as fast as possible.
- ``raw_bps``, ``raw_chunk``: for plain raw dumps only (no arrival times recorded): the file is cut
  into ``raw_chunk``-byte chunks and the chunk ending at byte offset ``e`` gets the synthetic arrival
  time ``e / raw_bps`` seconds. The default 3500 bytes/s in 35-byte chunks is one HMCS node frame per
  10 ms, a 100 Hz node; set ``raw_bps`` to the link's real byte rate for other formats.

:meth:`ReplayTransport.read` returns one recorded chunk per call with its **recorded** arrival time
(not the replay's wall time), so the decoder and pipeline see exactly what the live run saw. With
``speed > 0`` it sleeps until the chunk is due, relative to the first chunk. After the last chunk it
raises :class:`EndOfReplay` (a :class:`drivers.errors.EndOfData`, the one end-of-data signal of
every transport, and an ``EOFError``) and sets ``at_end``; opening again starts from the beginning. Everything after the first ``?`` is options,
so a path containing ``?`` cannot be replayed by URL.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import parse_qsl

from drivers.dump import DumpReader
from drivers.errors import EndOfData, FormatError, LinkLostError, PortNotFoundError, TransportError
from drivers.transports.base import Transport

log = logging.getLogger(__name__)

DEFAULT_RAW_BPS = 3500.0
DEFAULT_RAW_CHUNK = 35


class EndOfReplay(EndOfData, EOFError):
    """The recording has no more chunks (not an error of the link: the run is complete)."""


def parse_url(url: str) -> tuple[Path, float, float, int]:
    """``(path, speed, raw_bps, raw_chunk)`` from a ``replay:`` URL."""
    if not url.startswith("replay:"):
        raise ValueError(f"not a replay URL: {url!r}")
    path, _, query = url[len("replay:"):].partition("?")
    if path.startswith("//"):
        path = path[2:]
    if not path:
        raise ValueError(f"{url!r}: no file named (replay:PATH[?speed=1.0])")
    known = {"speed": float, "raw_bps": float, "raw_chunk": int}
    values: dict[str, float] = {}
    for key, value in parse_qsl(query, keep_blank_values=True):
        if key not in known:
            raise ValueError(f"{url!r}: unknown option {key!r} (known: {', '.join(known)})")
        try:
            values[key] = known[key](value)
        except ValueError:
            raise ValueError(f"{url!r}: {key}={value!r} is not a number") from None
    speed = values.get("speed", 1.0)
    raw_bps = values.get("raw_bps", DEFAULT_RAW_BPS)
    raw_chunk = int(values.get("raw_chunk", DEFAULT_RAW_CHUNK))
    if not (math.isfinite(speed) and speed >= 0):
        raise ValueError(f"{url!r}: speed must be >= 0 (0 = as fast as possible), got {speed!r}")
    if not (math.isfinite(raw_bps) and raw_bps > 0):
        raise ValueError(f"{url!r}: raw_bps must be > 0, got {raw_bps!r}")
    if raw_chunk < 1:
        raise ValueError(f"{url!r}: raw_chunk must be >= 1, got {raw_chunk!r}")
    return Path(path), speed, raw_bps, raw_chunk


class ReplayTransport(Transport):
    """A recorded dump delivered chunk by chunk with its recorded arrival times.

    :param url: ``replay:PATH[?speed=...]``.
    :param speed: overrides the URL's speed when given.
    :param clock: monotonic clock, seconds; :param sleep: sleep function (injectable for tests).
    :ivar metadata: the dump's metadata once open (``{}`` for raw files).
    :ivar at_end: True once the last chunk has been delivered.
    :ivar chunks: chunks delivered since open.
    """

    def __init__(self, url: str, *, speed: float | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.url = url
        self.path, self.speed, self.raw_bps, self.raw_chunk = parse_url(url)
        if speed is not None:
            if not (math.isfinite(speed) and speed >= 0):
                raise ValueError(f"speed must be >= 0, got {speed!r}")
            self.speed = float(speed)
        self._clock = clock
        self._sleep = sleep
        self._reader: DumpReader | None = None
        self._it: Iterator[tuple[float, bytes]] | None = None
        self._next: tuple[float, bytes] | None = None
        self.metadata: dict = {}
        self.at_end = False
        self.chunks = 0

    @property
    def is_open(self) -> bool:
        return self._it is not None

    def counters(self) -> dict[str, int]:
        """Corrupt records of the recording skipped so far (see :class:`drivers.dump.DumpReader`)."""
        r = self._reader
        if r is None:
            return {}
        return {"corrupt_records": r.corrupt_records, "bytes_skipped": r.bytes_skipped}

    @property
    def truncated_at(self) -> int | None:
        """Byte offset of a cut-short last record (see :class:`drivers.dump.DumpReader`)."""
        return self._reader.truncated_at if self._reader is not None else None

    def open(self) -> None:
        if self._it is not None:
            return
        try:
            reader = DumpReader(self.path, raw_chunk=self.raw_chunk)
        except FileNotFoundError as err:
            raise PortNotFoundError(f"recording {self.path} not found") from err
        except (FormatError, OSError) as err:  # an unreadable header: this link cannot be opened
            raise TransportError(str(err)) from err
        self._reader = reader
        self.metadata = dict(reader.metadata)
        self._it = self._timed(iter(reader)) if reader.raw else iter(reader)
        self._next = None
        self.at_end = False
        self.chunks = 0
        self._w0: float | None = None  # wall time of the first chunk
        self._r0 = 0.0  # recorded time of the first chunk
        self._r_last = math.nan
        if reader.raw:
            log.info("%s: raw byte file (no arrival times): synthetic times at %g bytes/s", self.path, self.raw_bps)

    def _timed(self, chunks: Iterator[tuple[float, bytes]]) -> Iterator[tuple[float, bytes]]:
        end = 0
        for _, data in chunks:
            end += len(data)
            yield end / self.raw_bps, data

    def close(self) -> None:
        self._it = None
        self._next = None

    def _virtual_now(self) -> float:
        if self._w0 is None:
            return self._r_last if math.isfinite(self._r_last) else 0.0
        if self.speed == 0:
            return self._r_last
        return self._r0 + (self._clock() - self._w0) * self.speed

    def read(self, timeout: float = 0.1) -> tuple[bytes, float]:
        """The next recorded chunk and its recorded arrival time, paced when ``speed > 0``.

        :returns: ``(data, t_host)``; ``(b"", t)`` when the next chunk is not due within ``timeout``.
        :raises EndOfReplay: after the last chunk.
        """
        if self._it is None:
            raise LinkLostError(f"{self.url} is not open")
        if self._next is None:
            try:
                self._next = next(self._it)
            except StopIteration:
                self.at_end = True
                trunc = self.truncated_at
                note = f" (last record cut short at byte offset {trunc})" if trunc is not None else ""
                raise EndOfReplay(f"{self.path}: end of recording after {self.chunks} chunks{note}") from None
        t_rec, data = self._next
        if self._w0 is None:
            self._w0, self._r0 = self._clock(), t_rec
        if self.speed > 0:
            wait = self._w0 + (t_rec - self._r0) / self.speed - self._clock()
            if wait > 0:
                if wait > timeout:
                    self._sleep(max(0.0, timeout))
                    return b"", self._virtual_now()
                self._sleep(wait)
        self._next = None
        self.chunks += 1
        self._r_last = t_rec
        return data, t_rec
