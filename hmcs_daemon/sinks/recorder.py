"""Raw recording of every link, before decoding: the bytes exactly as they arrived, with arrival times.

One dump file per link (:class:`drivers.dump.DumpWriter`, format in :mod:`drivers.dump`) in the
recording folder, named ``<link>.dump``. The readers call :meth:`Recorder.write` with every chunk
before the decoder sees it, so a recording holds garbage, partial frames and link breaks too, and
``hmcs replay`` runs the same decoder and pipeline on the same bytes at the same arrival times.

Each dump's metadata names the nodes on the link (``nodes``: node id -> name, ``"*"`` for a link
that accepts any id) and the config the run used (``config``: its absolute path, or ``"<demo>"`` for
the embedded demo), so a replay can find them again.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Iterable

from drivers.dump import DumpWriter

log = logging.getLogger(__name__)

SUFFIX = ".dump"
DEMO = "<demo>"


class Recorder:
    """Records every link of a run into ``directory``.

    Nothing is created until the first chunk (or connection) of a link arrives, and then in the
    recorder's own thread (the supervisor runs it behind an
    :class:`hmcs_daemon.sinks.base.OutputRunner`): a folder that cannot be made or a disk that is full
    raises there, which fails the recorder alone while acquisition and the other outputs go on.

    :param directory: folder for the dumps (created when missing).
    :param links: the run's :class:`hmcs_daemon.supervisor.LinkSpec` objects.
    :param config_path: the config file of the run, or ``None`` for the embedded demo.
    """

    #: a recording must keep every byte (``hmcs_daemon.sinks.base``)
    lossless = True
    name = "recorder"

    def __init__(self, directory: str | Path, links: Iterable, config_path: str | Path | None = None) -> None:
        self.directory = Path(directory)
        self._config_ref = DEMO if config_path is None else str(Path(config_path).resolve())
        self._specs = {spec.name: spec for spec in links}
        self._writers: dict[str, DumpWriter] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.chunks = 0

    def path(self, link: str) -> Path:
        """The dump file of ``link``."""
        return self.directory / f"{link}{SUFFIX}"

    @property
    def paths(self) -> list[Path]:
        return [w.path for w in self._writers.values()]

    def _writer(self, link: str) -> DumpWriter | None:
        w = self._writers.get(link)
        if w is not None:
            return w
        spec = self._specs.get(link)
        with self._lock:
            if spec is None or self._closed:
                return None
            self.directory.mkdir(parents=True, exist_ok=True)
            nodes = {("*" if k is None else str(k)): v for k, v in spec.nodes.items()}
            try:
                w = DumpWriter(self.path(link), node=spec.name, url=spec.url, wire_format=spec.format,
                               metadata={"nodes": nodes, "config": self._config_ref})
            except OSError as err:
                raise OSError(err.errno, err.strerror, str(self.path(link))) from err
            self._writers[link] = w
        return w

    def link_opened(self, link: str, url: str) -> None:
        """A (re)connection of ``link``: its dump is created (the bytes and times tell the rest)."""
        self._writer(link)
        log.debug("recording %s (%s) to %s", link, url, self.path(link))

    def write(self, link: str, data: bytes, t_host: float) -> None:
        """One chunk of ``link`` as it arrived at host time ``t_host`` (seconds).

        :raises OSError: when the dump cannot be written (the caller fails the recorder).
        """
        w = self._writer(link)
        if w is None or w.closed:
            return
        try:
            w.write(data, t_host)
        except OSError as err:  # a buffered write's error does not name the file
            raise OSError(err.errno, err.strerror, str(w.path)) from err
        self.chunks += 1

    def close(self) -> None:
        """Flush, sync and close every dump. Idempotent.

        :raises OSError: the first error of a dump that could not be completed (after closing all).
        """
        with self._lock:
            self._closed = True
            writers, self._writers = list(self._writers.values()), {}
        first: OSError | None = None
        for w in writers:
            try:
                w.close()
            except OSError as err:
                log.error("closing %s failed: %s", w.path, err)
                first = first or OSError(err.errno, err.strerror, str(w.path))
        if first is not None:
            raise first

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
