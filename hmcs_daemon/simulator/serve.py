"""Live simulated nodes on pseudo-terminals (or local TCP sockets), for running the daemon end to end.

Example::

    from hmcs_daemon.simulator.serve import NodeSpec, SimulatedNodeServer

    server = SimulatedNodeServer([NodeSpec("upper_arm", 1, "arm_swing"), NodeSpec("forearm", 2, "arm_swing")])
    urls = server.start()          # {"upper_arm": "/tmp/hmcs-sim-XXXX/upper_arm", ...}
    ...                             # open urls[...] with the serial transport, as a real /dev/rfcommN
    server.drop("forearm", 2.0)    # the forearm's link goes away for 2 s, then comes back at the same path
    server.inject_garbage("upper_arm", 100)
    server.stop()

Each node gets one pseudo-terminal (``os.openpty``, raw mode); ``start`` returns a stable path per
node, a symlink to the pty's slave side, so a node that was dropped comes back at the same path (its
``/dev/pts/N`` changes). With ``transport="tcp"`` each node listens on ``127.0.0.1`` and the URL is
``socket://127.0.0.1:PORT`` (pyserial's URL handler); one client at a time.

Frames are the HMCS node wire format, written at the node rate against a monotonic clock
(``realtime=True``; ``speed`` scales it) or as fast as the reader drains them (``realtime=False``).
With ``loop=True`` the scenario repeats for ever with ``seq`` and ``t_dev_us`` running on, as a node
that never stops; otherwise the links stay open and quiet after the last frame. Like real node
firmware, the server never blocks on a slow reader in real time: frames that do not fit the link's
buffer are dropped and counted (:meth:`SimulatedNodeServer.stats`).

Nodes of one scenario are simulated together (one run, one seed), so ``arm_swing``'s upper arm and
forearm move as one arm. :meth:`SimulatedNodeServer.truth` returns a node's trace, truth included.
"""

from __future__ import annotations

import fcntl
import logging
import os
import select
import shutil
import socket
import struct
import tempfile
import termios
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from hmcs_daemon.simulator.recording import encode_frame
from hmcs_daemon.simulator.scenarios import SCENARIOS, SimResult, simulate
from hmcs_daemon.simulator.sensors import NodeTrace

log = logging.getLogger(__name__)

#: bytes a link may hold unsent before new frames are dropped (about 0.7 s of frames at 100 Hz)
PENDING_LIMIT = 2500
#: in real time, unread bytes waiting in a pty for longer than STALE_TIME mean nobody is reading: they
#: are discarded, so a reader that opens the port later starts with fresh frames, not a stale backlog
STALE_LIMIT = 2800
STALE_TIME = 1.0  # s


@dataclass(frozen=True)
class NodeSpec:
    """One served node.

    :param name: the node's name (the key of the URLs returned by :meth:`SimulatedNodeServer.start`).
    :param node_id: the wire id it sends, or ``None`` for the scenario's own id.
    :param scenario: a name of :data:`hmcs_daemon.simulator.SCENARIOS`.
    :param role: which node of the scenario this is (``"upper_arm"``, ``"forearm"``); ``None`` picks
        the scenario's node called ``name`` if there is one, else its first node.
    """

    name: str
    node_id: int | None = None
    scenario: str = "arm_swing"
    role: str | None = None

    @classmethod
    def from_url(cls, url: str, name: str | None = None, node_id: int | None = None) -> "NodeSpec":
        """Parse ``sim://ROLE[?scenario=NAME]`` (scenario defaults to ``arm_swing``)."""
        parts = urlsplit(url)
        if parts.scheme != "sim" or not parts.netloc:
            raise ValueError(f"expected sim://ROLE[?scenario=NAME], got {url!r}")
        query = parse_qs(parts.query)
        scenario = query.get("scenario", ["arm_swing"])[0]
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r} in {url!r}; choose one of {', '.join(SCENARIOS)}")
        return cls(name=name or parts.netloc, node_id=node_id, scenario=scenario, role=parts.netloc)


class _Link:
    """One node's byte pipe (pty or TCP) with its unsent bytes."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.pending = bytearray()
        self.sent = 0
        self.dropped_frames = 0
        self.down_until = 0.0  # monotonic time until which the link is dropped

    url = ""

    def open(self) -> None: ...

    def close(self) -> None: ...

    def _write_fd(self) -> int | None:
        return None

    def poll(self) -> None:
        """Accept clients, drain input; called every tick."""

    def flush(self) -> None:
        fd = self._write_fd()
        if fd is None or not self.pending:
            return
        try:
            n = os.write(fd, self.pending) if isinstance(fd, int) else fd.send(self.pending)
        except BlockingIOError:
            return
        except OSError as err:
            self._on_write_error(err)
            return
        del self.pending[:n]
        self.sent += n

    def _on_write_error(self, err: OSError) -> None:
        log.debug("%s: write failed: %s", self.name, err)

    def writable(self, timeout: float) -> bool:
        fd = self._write_fd()
        if fd is None:
            return False
        try:
            _, w, _ = select.select([], [fd], [], timeout)
        except (OSError, ValueError):
            return False
        return bool(w)


class _PtyLink(_Link):
    def __init__(self, name: str, link_dir: Path, discard_stale: bool = True) -> None:
        super().__init__(name)
        self.discard_stale = discard_stale
        self.path = link_dir / name
        self.url = str(self.path)
        self.master: int | None = None
        self.slave: int | None = None
        self._stale_since: float | None = None

    def open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        tmp = self.path.with_name(self.path.name + ".new")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        log.info("%s: serving on %s -> %s", self.name, self.path, os.ttyname(slave))

    def close(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = None

    def _write_fd(self):
        return self.master

    def poll(self) -> None:
        if self.master is None:
            return
        try:
            while os.read(self.master, 4096):  # commands from the reader: ignored
                pass
        except (BlockingIOError, OSError):
            pass
        if self.discard_stale and self.slave is not None:
            waiting = struct.unpack("i", fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0"))[0]
            now = time.monotonic()
            if waiting <= STALE_LIMIT:
                self._stale_since = None  # a reader keeps the backlog small
            elif self._stale_since is None:
                self._stale_since = now
            elif now - self._stale_since > STALE_TIME:
                termios.tcflush(self.slave, termios.TCIFLUSH)
                self._stale_since = None


class _TcpLink(_Link):
    def __init__(self, name: str, port: int = 0) -> None:
        super().__init__(name)
        self.port = port
        self.server: socket.socket | None = None
        self.client: socket.socket | None = None

    def open(self) -> None:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", self.port))
        srv.listen(1)
        srv.setblocking(False)
        self.port = srv.getsockname()[1]
        self.url = f"socket://127.0.0.1:{self.port}"
        self.server = srv
        log.info("%s: serving on %s", self.name, self.url)

    def close(self) -> None:
        for s in (self.client, self.server):
            if s is not None:
                s.close()
        self.client = self.server = None

    def _write_fd(self):
        return self.client

    def poll(self) -> None:
        if self.server is None:
            return
        try:
            conn, _ = self.server.accept()
        except BlockingIOError:
            conn = None
        if conn is not None:
            if self.client is not None:
                self.client.close()
            conn.setblocking(False)
            self.client = conn
            self.pending.clear()  # a new client starts with fresh frames
        if self.client is not None:
            try:
                data = self.client.recv(4096)
                if data == b"":
                    self._drop_client()
            except BlockingIOError:
                pass
            except OSError:
                self._drop_client()

    def _drop_client(self) -> None:
        if self.client is not None:
            self.client.close()
        self.client = None

    def _on_write_error(self, err: OSError) -> None:
        self._drop_client()


class SimulatedNodeServer:
    """Serve simulated nodes live (see the module docstring).

    :param nodes: the nodes to serve (unique names).
    :param rate: node sample rate, Hz.
    :param seed: simulation seed (one per scenario run).
    :param realtime: pace frames by the clock; ``False`` writes as fast as readers drain them.
    :param loop: repeat the scenario for ever.
    :param duration: scenario length in seconds, or ``None`` for each scenario's default.
    :param transport: ``"pty"`` or ``"tcp"``.
    :param link_dir: folder for the pty symlinks (default: a new temporary folder, removed on stop).
    :param speed: real-time factor (2.0 = twice as fast as real time).
    """

    def __init__(
        self,
        nodes: list[NodeSpec],
        rate: float = 100.0,
        seed: int = 0,
        realtime: bool = True,
        loop: bool = True,
        duration: float | None = None,
        transport: str = "pty",
        link_dir: str | Path | None = None,
        speed: float = 1.0,
    ) -> None:
        if not nodes:
            raise ValueError("no nodes to serve")
        names = [n.name for n in nodes]
        if len(set(names)) != len(names):
            raise ValueError(f"node names must be unique, got {names}")
        if transport not in ("pty", "tcp"):
            raise ValueError(f"transport must be 'pty' or 'tcp', got {transport!r}")
        if not (rate > 0 and speed > 0):
            raise ValueError(f"rate and speed must be > 0, got {rate}, {speed}")
        self.nodes = list(nodes)
        self.rate = float(rate)
        self.seed = int(seed)
        self.realtime = realtime
        self.loop = loop
        self.speed = float(speed)
        self.transport = transport
        self._runs: dict[str, SimResult] = {}
        self._traces: dict[str, NodeTrace] = {}
        self._ids: dict[str, int] = {}
        for spec in self.nodes:
            if spec.scenario not in self._runs:
                self._runs[spec.scenario] = simulate(spec.scenario, duration=duration, seed=seed, rate=rate)
            run = self._runs[spec.scenario]
            role = spec.role or (spec.name if spec.name in run.nodes else next(iter(run.nodes)))
            if role not in run.nodes:
                raise ValueError(f"scenario {spec.scenario!r} has no node {role!r}; it has {', '.join(run.nodes)}")
            self._traces[spec.name] = run.nodes[role]
            self._ids[spec.name] = run.nodes[role].node_id if spec.node_id is None else int(spec.node_id)
        self._own_dir = link_dir is None
        self._link_dir = Path(link_dir) if link_dir is not None else None
        self._links: dict[str, _Link] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._index = 0
        self._garbage_rng = np.random.default_rng([seed, 99])

    # ---- public API -------------------------------------------------------------------------
    def start(self) -> dict[str, str]:
        """Open every link and start sending; returns ``{name: url}``."""
        if self._thread is not None:
            return self.urls
        if self.transport == "pty":
            if self._link_dir is None:
                self._link_dir = Path(tempfile.mkdtemp(prefix="hmcs-sim-"))
            self._link_dir.mkdir(parents=True, exist_ok=True)
        for spec in self.nodes:
            link: _Link = (_PtyLink(spec.name, self._link_dir, discard_stale=self.realtime)
                           if self.transport == "pty" else _TcpLink(spec.name))
            link.open()
            self._links[spec.name] = link
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="hmcs-sim-server", daemon=True)
        self._thread.start()
        return self.urls

    @property
    def urls(self) -> dict[str, str]:
        return {name: link.url for name, link in self._links.items()}

    def stop(self) -> None:
        """Stop sending and close every link. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            for link in self._links.values():
                link.close()
        if self.transport == "pty" and self._link_dir is not None:
            for link in self._links.values():
                p = Path(link.url)
                if p.is_symlink():
                    p.unlink()
            if self._own_dir:
                shutil.rmtree(self._link_dir, ignore_errors=True)

    def truth(self, name: str) -> NodeTrace:
        """The served node's trace for one period of the scenario (truth and measurements)."""
        return self._traces[self._check(name)]

    def result(self, name: str) -> SimResult:
        """The whole scenario run the node belongs to (for scenario-level truth such as the elbow angle)."""
        spec = next(s for s in self.nodes if s.name == self._check(name))
        return self._runs[spec.scenario]

    def drop(self, name: str, seconds: float) -> None:
        """Close ``name``'s link now (the reader sees the device vanish) and reopen it after ``seconds``."""
        if not seconds >= 0:
            raise ValueError(f"seconds must be >= 0, got {seconds}")
        with self._lock:
            link = self._links[self._check(name)]
            link.close()
            link.pending.clear()
            link.down_until = time.monotonic() + seconds

    def inject_garbage(self, name: str, nbytes: int) -> None:
        """Send ``nbytes`` random bytes on ``name``'s link before its next frame."""
        if nbytes < 0:
            raise ValueError(f"nbytes must be >= 0, got {nbytes}")
        with self._lock:
            self._links[self._check(name)].pending += self._garbage_rng.integers(0, 256, nbytes, dtype=np.uint8).tobytes()

    def stats(self) -> dict[str, dict[str, int]]:
        """Per node: frames generated so far, bytes sent, frames dropped because the reader lagged."""
        return {n: {"frames": self._index, "bytes_sent": lk.sent, "dropped_frames": lk.dropped_frames}
                for n, lk in self._links.items()}

    def wait_done(self, timeout: float | None = None) -> bool:
        """Wait until a non-looping server has sent its last frame; ``True`` when it has."""
        return self._done.wait(timeout)

    def __enter__(self) -> "SimulatedNodeServer":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- internals ----------------------------------------------------------------------------
    def _check(self, name: str) -> str:
        if name not in self._traces:
            raise ValueError(f"no served node {name!r}; nodes are {', '.join(self._traces)}")
        return name

    def _frame(self, name: str, i: int) -> bytes:
        tr = self._traces[name]
        n = len(tr)
        j = i % n
        t_us = int(tr.t_dev_us[0]) + int(round(i * 1e6 / self.rate))
        return encode_frame(tr, j, seq=i & 0xFFFF, t_dev_us=t_us & 0xFFFFFFFF, node_id=self._ids[name])

    def _run(self) -> None:
        period = 1.0 / (self.rate * self.speed)
        n_total = min(len(tr) for tr in self._traces.values())
        t0 = time.monotonic()
        try:
            while not self._stop.is_set():
                i = self._index
                if not self.loop and i >= n_total:
                    self._done.set()
                    self._idle()
                    continue
                if self.realtime:
                    wait = t0 + i * period - time.monotonic()
                    if wait > 0:
                        self._stop.wait(wait)
                        if self._stop.is_set():
                            break
                with self._lock:
                    now = time.monotonic()
                    for name, link in self._links.items():
                        self._reopen_if_due(link, now)
                        link.poll()
                        if link.down_until > now or link._write_fd() is None:
                            continue  # no link, or no client: the node's frame goes nowhere
                        if len(link.pending) > PENDING_LIMIT:
                            link.dropped_frames += 1
                        else:
                            link.pending += self._frame(name, i)
                        link.flush()
                    self._index = i + 1
                if not self.realtime:
                    self._drain_blocking()
        except Exception:  # keep the failure visible; the links are closed by stop()
            log.exception("simulated node server failed")
            raise

    def _reopen_if_due(self, link: _Link, now: float) -> None:
        if link.down_until and link.down_until <= now:
            link.down_until = 0.0
            link.open()

    def _idle(self) -> None:
        with self._lock:
            now = time.monotonic()
            for link in self._links.values():
                self._reopen_if_due(link, now)
                link.poll()
                link.flush()
        self._stop.wait(0.02)

    def _drain_blocking(self) -> None:
        """Without real-time pacing, wait for readers to take the bytes (flow control)."""
        while not self._stop.is_set():
            with self._lock:
                busy = [lk for lk in self._links.values() if lk.pending and lk._write_fd() is not None]
                for lk in busy:
                    lk.poll()
                    lk.flush()
                busy = [lk for lk in busy if lk.pending]
            if not busy:
                return
            busy[0].writable(0.05)
