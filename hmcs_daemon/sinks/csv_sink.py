"""Per-node CSV files of the fused outputs (``DIR/<node>.csv``).

Floats are written with ``repr``, which round-trips exactly, so two runs can be compared for exact
equality (the replay-equals-live check). Only values that depend on the data are written; counters
that depend on the host's timing (drops, latency) are not, so a replay of a recording writes the same
bytes as the live run did.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from typing import IO

from hmcs_daemon.sinks.base import NodeOutput, Sink

COLUMNS = (
    "seq", "t_dev", "t_host", "t_host_mapped",
    "qw", "qx", "qy", "qz",  # sensor to earth (filter output)
    "sw", "sx", "sy", "sz",  # segment to earth
    "roll_deg", "pitch_deg", "yaw_deg",
    "gx", "gy", "gz",  # rad/s
    "ax", "ay", "az",  # m/s^2
    "mx", "my", "mz",  # microtesla, empty without a fresh reading
    "reinit",
)


def _f(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ""


class CsvSink(Sink):
    """Writes every output of node ``N`` to ``directory/N.csv`` with a header line.

    A lossless output: the folder and the files are made on the first row (in the output's own
    thread), and any error (disk full, permission, a path that is not a folder) is raised with the
    file's name, which fails this output alone (``hmcs_daemon.sinks.base``).

    :param directory: folder for the files; created when missing.
    """

    lossless = True

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self._files: dict[str, IO[str]] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.rows: dict[str, int] = {}

    def path(self, node: str) -> Path:
        """The file of ``node``."""
        return self.directory / f"{node}.csv"

    def _file(self, node: str) -> IO[str]:
        f = self._files.get(node)
        if f is None:
            with self._lock:
                if self._closed:
                    raise ValueError("CsvSink is closed")
                f = self._files.get(node)
                if f is None:
                    self.directory.mkdir(parents=True, exist_ok=True)
                    f = open(self.path(node), "w", encoding="ascii", newline="\n")
                    f.write(",".join(COLUMNS) + "\n")
                    self._files[node] = f
                    self.rows[node] = 0
        return f

    def handle(self, out: NodeOutput) -> None:
        s = out.sample
        mag = ("", "", "") if s.mag is None else tuple(_f(v) for v in s.mag)
        fields = [str(s.seq), _f(s.t_dev), _f(s.t_host), _f(s.extra.get("t_host_mapped", math.nan))]
        fields += [_f(v) for v in out.q_sensor]
        fields += [_f(v) for v in out.q_segment]
        fields += [_f(v) for v in out.euler_deg]
        fields += [_f(v) for v in s.gyr]
        fields += [_f(v) for v in s.acc]
        fields += mag
        fields.append(str(int(out.counters.get("reinit", 0))))
        f = self._file(out.node)
        try:
            f.write(",".join(fields) + "\n")
        except OSError as err:  # a buffered write's error does not name the file
            raise OSError(err.errno, err.strerror, str(self.path(out.node))) from err
        self.rows[out.node] += 1

    def close(self) -> None:
        """Flush and close every file; raises the first error (naming its file) after closing all."""
        with self._lock:
            self._closed = True
            files, self._files = self._files, {}
        first: OSError | None = None
        for node, f in files.items():
            try:
                f.close()
            except OSError as err:
                first = first or OSError(err.errno, err.strerror, str(self.path(node)))
        if first is not None:
            raise first
