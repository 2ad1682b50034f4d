"""The Rerun output: node orientations, the skeleton and time series, streamed without stalling acquisition.

Where the data goes is chosen by :func:`plan_outputs` (live viewer, remote viewer over gRPC, ``.rrd`` file,
a gRPC server that viewers connect to, or several at once). :class:`RerunSink` owns one
``rerun.RecordingStream`` (application id ``"hmcs"``). ``handle`` only appends to a bounded queue and wakes
a logger thread, so a slow or vanished viewer costs dropped rows (counted in :meth:`RerunSink.stats`),
never a blocked reader. The logger works in two rhythms:

- orientations at once: every row's ``Transform3D`` is logged as soon as the logger has it (each
  wake-up takes every row queued by then; ``pose_period`` can space the rounds out). Rerun's own
  batcher then merges each node's rows into chunks (``batcher_tick``).
- everything else (the time series, counters, skeleton) in passes every ``batch_period`` seconds or more
  (see ``max_chunk_rate``): one chunk (a ``send_columns`` call or its native equivalent) per entity per
  pass, because each costs about the same CPU whatever its number of rows.

"Logged", in :meth:`RerunSink.latencies` and ``tools/bench_load.py``, is the moment the SDK call that
carries a row's orientation returns: the row is then in Rerun's hands (its batcher), not yet encoded,
written or displayed.

Timeline: ``device_time``, a *duration* timeline holding :attr:`Sample.t_dev` (seconds of the node's own
unwrapped clock). A duration rather than a timestamp because device clocks count from the node's power-up,
not from an epoch. The series are sent with explicit time columns; the orientation rows are logged with
the stream's per-thread ``set_time``, from the logger thread only, so no other thread's time is involved.

Entities (ENU world, ``/world`` has ``ViewCoordinates.RIGHT_HAND_Z_UP``):

- ``/world/nodes/<name>``: ``Transform3D`` per sample: quaternion of ``q_sensor`` and a fixed translation
  (the nodes stand in a row beside the body); a box the size of a node and axes (static). Logged row by
  row with the stream's ``set_time`` (in the logger thread only), where everything else has explicit
  time columns.
- ``/world/skeleton/bones`` (``LineStrips3D``), ``/world/skeleton/joints`` (``Points3D``): metres, ENU.
- ``/joints/<angle>``: joint angles, degrees.
- ``/nodes/<name>/euler``: roll, pitch, yaw of ``q_segment``, degrees (three named series on one entity).
- ``/nodes/<name>/filter/lambda``, ``/filter/errors`` (every ``*_error`` internal), ``/filter/flags``
  (boolean internals as 0/1), ``/filter/values`` (other numbers), ``/filter/<key>`` (3-vectors such as
  ``bias``, rad/s): the filter's internals, grouped so that a node costs few chunks.
- ``/nodes/<name>/gyr`` (rad/s), ``/acc`` (m/s^2), ``/mag`` (uT, only samples with a fresh reading).
- ``/nodes/<name>/counters/<key>``: the node's health counters, ``rate_hz`` (derived from device time
  when the counters carry no rate) and ``temp`` (deg C), every ``counter_period`` seconds of device time.
- ``/sink/{dropped,queued}``: this sink's own health.

Series with several values per row are named with ``SeriesLines`` (static), so a plot's legend reads
e.g. ``forearm roll``.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

from hmcs_daemon.sinks.base import NodeOutput, Sink

log = logging.getLogger(__name__)

APPLICATION_ID = "hmcs"
TIMELINE = "device_time"
DEFAULT_GRPC_PORT = 9876

#: half extents of the box drawn for a node, metres (about the size of a node's board)
NODE_HALF_SIZE = (0.04, 0.025, 0.01)
#: where the row of node boxes starts and how far apart they stand, metres ENU
NODE_ROW_ORIGIN = (0.0, -0.6, 1.0)
NODE_ROW_SPACING = 0.25

_PALETTE = [
    (230, 97, 1), (94, 60, 153), (27, 158, 119), (217, 95, 2), (117, 112, 179), (231, 41, 138),
    (102, 166, 30), (230, 171, 2), (166, 118, 29), (31, 120, 180), (51, 160, 44), (227, 26, 28),
]
#: a counter that has not changed is logged again after this many seconds of device time only (often
#: enough to stay in the plots' 10 s window)
COUNTER_HOLD_S = 4.0
#: seconds of series logging between two rounds of orientations, at most (one node's series can exceed it)
_SERIES_SLICE_S = 0.0005
_XYZ_COLORS = [(220, 50, 47), (60, 170, 60), (38, 110, 210)]
_EULER = ("roll", "pitch", "yaw")


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder quaternions from the project's scalar-first ``[w, x, y, z]`` to Rerun's ``[x, y, z, w]``.

    :param q: (..., 4) array.
    :returns: a new (..., 4) array.
    """
    q = np.asarray(q)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions must have a last axis of 4, got shape {q.shape}")
    return q[..., [1, 2, 3, 0]]


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`wxyz_to_xyzw`: Rerun's ``[x, y, z, w]`` to ``[w, x, y, z]``, (..., 4)."""
    q = np.asarray(q)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions must have a last axis of 4, got shape {q.shape}")
    return q[..., [3, 0, 1, 2]]


def seconds_to_duration(t: np.ndarray) -> np.ndarray:
    """Seconds (float) to ``timedelta64[ns]``, rounded to the nearest nanosecond, (N,)."""
    return np.round(np.asarray(t, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def display_available(env: dict | None = None) -> bool:
    """True when a local viewer window can open: X11 or Wayland on Linux, always on macOS and Windows."""
    env = os.environ if env is None else env
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def grpc_url(host: str, port: int) -> str:
    """The URL a viewer or SDK uses for a Rerun gRPC endpoint."""
    return f"rerun+http://{host}:{port}/proxy"


def port_open(port: int, host: str = "127.0.0.1", timeout: float = 0.2) -> bool:
    """True when something accepts TCP connections at ``host:port``."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def spawn_viewer(port: int = DEFAULT_GRPC_PORT, *, timeout: float = 15.0) -> subprocess.Popen | None:
    """Start a Rerun viewer listening on 127.0.0.1:``port``, detached from this process's session (so
    Ctrl-C here does not close it), and wait until it listens. A viewer already listening there is reused
    (returns ``None``). ``rerun.spawn`` would bind the viewer to every interface; this binds loopback only.

    :raises RuntimeError: when the viewer exits or does not listen within ``timeout`` seconds.
    """
    if port_open(port):
        return None
    exe = shutil.which("rerun")
    cmd = [exe] if exe else [sys.executable, "-m", "rerun"]
    cmd += ["--port", str(port), "--bind", "127.0.0.1", "--expect-data-soon", "--hide-welcome-screen",
            "--memory-limit", "75%"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if port_open(port):
            return proc
        if proc.poll() is not None:
            raise RuntimeError(f"the Rerun viewer exited with status {proc.returncode} ({' '.join(cmd)})")
        time.sleep(0.05)
    raise RuntimeError(f"the Rerun viewer did not listen on 127.0.0.1:{port} within {timeout:.0f} s")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on right now (Rerun's port 0 would report ``:0`` in its URL)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class OutputPlan:
    """Where a :class:`RerunSink` sends its data, after the headless rule has been applied.

    :param spawn: start a local viewer (or reuse one on ``spawn_port``) and stream to it.
    :param connect: gRPC URL of a remote viewer, or ``None``.
    :param save: path of an ``.rrd`` file, or ``None``.
    :param serve_port: serve gRPC on 127.0.0.1 at this port for viewers to connect, or ``None``.
    :param messages: human-readable lines: what goes where and how to view it.
    """

    spawn: bool = False
    spawn_port: int = DEFAULT_GRPC_PORT
    connect: str | None = None
    save: Path | None = None
    serve_port: int | None = None
    messages: tuple[str, ...] = field(default_factory=tuple)

    @property
    def message(self) -> str:
        """All of :attr:`messages` on one line each."""
        return "\n".join(self.messages)


def plan_outputs(
    spawn: bool = False,
    connect: str | None = None,
    save: str | os.PathLike | None = None,
    serve: bool | int = False,
    *,
    spawn_port: int = DEFAULT_GRPC_PORT,
    fallback_dir: str | os.PathLike = ".",
    env: dict | None = None,
) -> OutputPlan:
    """Decide the outputs and say how to view them.

    With nothing asked for, a live viewer is spawned when a display is available; otherwise (and also
    when ``spawn`` is asked for without a display, since the viewer would fail to open) the data is
    saved to ``fallback_dir/hmcs-YYYYmmdd-HHMMSS.rrd`` and the message says ``rerun PATH``.

    :param serve: ``True`` serves on :data:`DEFAULT_GRPC_PORT`, an int on that port (0: a free port).
    """
    if connect is not None and not str(connect).startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise ValueError(f"connect URL must look like rerun+http://HOST:PORT/proxy, got {connect!r}")
    if serve is True:
        serve_port: int | None = DEFAULT_GRPC_PORT
    elif serve is False or serve is None:
        serve_port = None
    else:
        serve_port = int(serve)
        if not 0 <= serve_port <= 65535:
            raise ValueError(f"serve port must be 0..65535, got {serve!r}")
        if serve_port == 0:
            serve_port = free_port()
    messages: list[str] = []
    nothing_asked = not spawn and connect is None and save is None and serve_port is None
    has_display = display_available(env)
    if (spawn or nothing_asked) and not has_display:
        if spawn:
            messages.append("no display (DISPLAY/WAYLAND_DISPLAY unset): not spawning a viewer")
        spawn = False
        if save is None and connect is None and serve_port is None:
            save = Path(fallback_dir) / time.strftime("hmcs-%Y%m%d-%H%M%S.rrd")
    elif nothing_asked:
        spawn = True
    save_path = Path(save) if save is not None else None
    if save_path is not None and save_path.suffix != ".rrd":
        raise ValueError(f"Rerun save path must end in .rrd, got {str(save_path)!r}")
    if spawn:
        messages.append(f"streaming to a local Rerun viewer ({grpc_url('127.0.0.1', spawn_port)})")
    if connect is not None:
        messages.append(f"streaming to the Rerun viewer at {connect}")
    if serve_port is not None:
        url = grpc_url("127.0.0.1", serve_port)
        messages.append(f"serving Rerun data at {url}; view it with: rerun --connect {url}")
    if save_path is not None:
        messages.append(f"saving Rerun data to {save_path}; open it with: rerun {save_path}")
    return OutputPlan(spawn=bool(spawn), spawn_port=spawn_port, connect=connect, save=save_path,
                      serve_port=serve_port, messages=tuple(messages))


class _Writer:
    """The two calls the sink repeats thousands of times a second, by the cheapest route the stream offers.

    For a ``rerun.RecordingStream`` the Arrow arrays go straight to the SDK's native layer
    (``rerun_bindings.log_arrow_msg`` and ``send_arrow_chunk``, which ``rr.log`` and ``send_columns`` call
    after building the same arrays and descriptors, taken here from the SDK's own archetypes): on the
    measured machine the public calls spend 25-40 us of Python on conversions and checks per
    orientation row and about 70 us per series chunk, these about 10. Any other stream (a test double)
    gets the public ``send_columns``, one call per orientation row.
    """

    def __init__(self, rec: Any) -> None:
        import rerun as rr

        self.rec = rec
        self.fast = False
        to_native = getattr(rec, "to_native", None)
        if to_native is None:
            return
        try:
            import pyarrow as pa
            import rerun_bindings

            batches = rr.Transform3D(translation=np.zeros(3, np.float32),
                                     quaternion=rr.Quaternion(xyzw=[0.0, 0.0, 0.0, 1.0])).as_component_batches()
            by_name = {str(b.component_descriptor()): b for b in batches}
            tb, qb = by_name["Transform3D:translation"], by_name["Transform3D:quaternion"]
            sb = list(rr.Scalars.columns(scalars=np.zeros(1)))[0]
            self._q_desc, self._q_type = qb.component_descriptor(), qb.as_arrow_array().type
            self._t_desc, self._t_type = tb.component_descriptor(), tb.as_arrow_array().type
            self._s_desc = sb.component_descriptor()
            self._native = to_native()
            # rows carry device time only: the wall-clock log_time Rerun stamps on every logged row by
            # default costs about a third of a row's logging and means nothing here (a replay's would
            # differ from the live run's); send_columns chunks never had it
            rerun_bindings.set_log_time_enabled(False, recording=self._native)
            self._b, self._pa = rerun_bindings, pa
            self._f32, self._f64, self._dur = pa.float32(), pa.float64(), pa.duration("ns")
            self.fast = True
        except Exception as err:  # another SDK layout: the public calls still work
            log.info("Rerun: using the public logging calls (%s)", err)

    def node_pose(self, path: str, position: np.ndarray) -> Any:
        """What :meth:`transform` needs per node: its translation, made once."""
        if not self.fast:
            return None
        pa = self._pa
        return pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(position, np.float32), self._f32),
                                                 type=self._t_type)

    def transforms(self, sts: list, t_ns: list[int], q_wxyz: list) -> list[float]:
        """Log one ``Transform3D`` row per node state in ``sts``: device time ``t_ns[i]`` (ns), the
        quaternion ``q_wxyz[i]`` ``[w, x, y, z]`` and, with every row, the node's translation: the viewer
        (0.41) places a row only with a translation of its own, neither a static one nor one logged on an
        earlier row takes effect (checked by rendering), although the translation is half a row's cost.

        :returns: for each row, ``time.monotonic()`` when the call that logged it returned.
        """
        n = len(sts)
        q = np.array(q_wxyz, dtype=np.float32).reshape(n, 4)[:, [1, 2, 3, 0]]
        done: list[float] = []
        if self.fast:
            pa, b, native, tl = self._pa, self._b, self._native, TIMELINE
            qdesc, tdesc = self._q_desc, self._t_desc
            # one Arrow array for the round, a zero-copy slice of it per row
            qa = pa.FixedSizeListArray.from_arrays(pa.array(q.reshape(-1), self._f32), type=self._q_type)
            for i in range(n):
                st = sts[i]
                b.set_time_duration_nanos(tl, t_ns[i], recording=native)
                b.log_arrow_msg(st.path, components={qdesc: qa.slice(i, 1), tdesc: st.pose}, static_=False,
                                recording=native)
                done.append(time.monotonic())
            return done
        import rerun as rr

        for i in range(n):
            st = sts[i]
            self.rec.send_columns(
                st.path, indexes=[rr.TimeColumn(TIMELINE, duration=np.array([t_ns[i]], "timedelta64[ns]"))],
                columns=rr.Transform3D.columns(translation=st.position.reshape(1, 3), quaternion=q[i:i + 1]))
            done.append(time.monotonic())
        return done

    def scalars(self, path: str, t_ns: np.ndarray, values: Any) -> None:
        """One ``Scalars`` chunk: device times (N,) ns, values (N,) or (N, k)."""
        v = np.asarray(values, dtype=float)
        n = len(t_ns)
        if self.fast:
            pa = self._pa
            k = 1 if v.ndim == 1 else v.shape[1]
            col = pa.ListArray.from_arrays(pa.array(np.arange(0, n * k + 1, k, dtype=np.int32)),
                                           pa.array(v.reshape(-1), self._f64))
            self._b.send_arrow_chunk(path, timelines={TIMELINE: pa.array(np.asarray(t_ns, np.int64), self._dur)},
                                     components={self._s_desc: col}, recording=self._native)
            return
        import rerun as rr

        self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(t_ns, "timedelta64[ns]"))],
                              columns=rr.Scalars.columns(scalars=v))


@dataclass
class _NodeState:
    index: int
    position: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.float32))
    path: str = ""  # the node's transform entity
    pose: Any = None  # what the writer keeps per node for logging its transform
    internal_kinds: dict[str, int] = field(default_factory=dict)  # key -> 0 (not shown), 1 or 3 values
    groups: dict[str, list[str]] = field(default_factory=dict)  # entity suffix -> scalar keys, in order
    counter_keys: set[str] = field(default_factory=set)
    counter_sent: dict[str, tuple[float, float]] = field(default_factory=dict)  # key -> (value, t) last sent
    last_counter_t: float = -math.inf
    rate_t: float = math.nan
    rate_rows: int = 0


class RerunSink(Sink):
    """Streams every node's output to Rerun from a logger thread.

    :param plan: the outputs (see :func:`plan_outputs`); or give ``spawn``/``connect``/``save``/``serve``
        as keyword arguments and the plan is made here.
    :param nodes: node names known in advance (for the blueprint's per-node views), optional.
    :param bones: skeleton bones as ``(joint_a, joint_b)`` pairs of the names passed to
        :meth:`handle_skeleton`; ``None`` pairs every ``<segment>`` with its ``<segment>.end`` (the names
        of ``Skeleton.joint_positions``) and, when there are no such pairs, draws one strip through the
        joints in the order given.
    :param blueprint: send the default blueprint (:mod:`hmcs_daemon.sinks.blueprint`).
    :param queue_size: rows held at most between ``handle`` and the logger; beyond it rows are dropped.
    :param batch_period: seconds between logger passes, at least; ``None``: 0.05 s when a viewer watches
        (spawn, connect, serve), 0.5 s when only saving (each pass adds one chunk per entity, and small
        chunks make big files: 2 nodes take about 590 kB/s at 0.05 s, 140 kB/s at 0.5 s).
    :param max_chunk_rate: each entity's series rows of one pass become one Rerun chunk, and each chunk
        costs about 0.1 ms of CPU whatever its size; the pass period grows so that no more than this many
        chunks are sent per second (two nodes, about 50 entities: 0.25 s; 17 nodes: about 2 s). The
        orientations are not held back by it.
    :param pose_period: seconds between two rounds of orientation logging, at least (a round logs every
        row that came meanwhile); 0: none. Bounds the logger's wake-ups and adds at most this to the
        latency; measured with 17 nodes, 1 ms saved no CPU and added about 1 ms to the 99th percentile.
    :param batcher_tick: how long Rerun's batcher may hold logged orientation rows before it encodes and
        sends them, seconds; ``None``: 0.02 s when a viewer watches, 1 s when only saving.
    :param raw_sensors: also plot the calibrated gyroscope, accelerometer and magnetometer values.
    :param counter_period: seconds of device time between two logged values of the health counters.
    :param flush_timeout: seconds ``close`` waits for the logger, and again for flushing and disconnecting.
    :param lossless: when the queue is full, ``handle`` waits for room instead of dropping. Only for
        offline work (a replay as fast as possible, where a complete file matters more than pace); never
        on live links, where it would let a slow viewer hold up acquisition.
    :param stream: a ready ``rerun.RecordingStream`` (or an object with its ``send_columns``/``log``/
        ``flush``/``disconnect``) instead of one made from ``plan``; for tests.

    The :class:`NodeOutput` objects handed to :meth:`handle` are kept by reference until logged: the
    caller must not modify them afterwards.
    """

    def __init__(
        self,
        plan: OutputPlan | None = None,
        *,
        nodes: Sequence[str] = (),
        bones: Sequence[tuple[str, str]] | None = None,
        blueprint: bool = True,
        queue_size: int = 20000,
        batch_period: float | None = None,
        max_chunk_rate: float = 200.0,
        pose_period: float = 0.0,
        batcher_tick: float | None = None,
        raw_sensors: bool = True,
        counter_period: float = 0.5,
        flush_timeout: float = 2.0,
        lossless: bool = False,
        stream: Any = None,
        **plan_kwargs: Any,
    ) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, got {queue_size!r}")
        if batch_period is not None and not batch_period > 0:
            raise ValueError(f"batch_period must be positive seconds, got {batch_period!r}")
        if not max_chunk_rate > 0:
            raise ValueError(f"max_chunk_rate must be positive, got {max_chunk_rate!r}")
        if not pose_period >= 0:
            raise ValueError(f"pose_period must be >= 0 seconds, got {pose_period!r}")
        if batcher_tick is not None and not batcher_tick > 0:
            raise ValueError(f"batcher_tick must be positive seconds, got {batcher_tick!r}")
        if not counter_period >= 0:
            raise ValueError(f"counter_period must be >= 0 seconds, got {counter_period!r}")
        if not flush_timeout > 0:
            raise ValueError(f"flush_timeout must be positive seconds, got {flush_timeout!r}")
        if plan is None:
            plan = plan_outputs(**plan_kwargs) if stream is None else OutputPlan()
        elif plan_kwargs:
            raise ValueError(f"give either a plan or output arguments, not both: {sorted(plan_kwargs)}")
        if plan.save is not None:
            plan.save.parent.mkdir(parents=True, exist_ok=True)
        self.plan = plan
        self._nodes_hint = list(nodes)
        self._bones = [tuple(b) for b in bones] if bones is not None else None
        self._blueprint = blueprint
        self._maxsize = int(queue_size)
        live = stream is not None or plan.spawn or plan.connect is not None or plan.serve_port is not None
        if batch_period is None:
            batch_period = 0.05 if live else 0.5
        if batcher_tick is None:
            # when only saving, a long tick makes fewer, bigger chunks: measured with 17 nodes, 1 s instead
            # of Rerun's 0.2 s saves about 1 % of a core and makes the orientations' share of the file
            # about 2.5 times smaller; a crash without the clean shutdown loses up to that much
            batcher_tick = 0.02 if live else 1.0
        self._period = float(batch_period)
        self._pose_period = float(pose_period)
        self._batcher_tick = batcher_tick
        self._max_chunk_rate = float(max_chunk_rate)
        self._raw = bool(raw_sensors)
        self._chunks = 0  # chunks sent in the current pass
        self._wait = self._period
        self._counter_period = float(counter_period)
        self._flush_timeout = float(flush_timeout)
        self._lossless = bool(lossless)

        self._queue: collections.deque = collections.deque()
        self._wake = threading.Event()  # set by handle(): rows wait
        self._held: list[Any] = []  # rows whose orientation is logged, waiting for the next series pass
        self._pending: collections.deque = collections.deque()  # (node or None, rows) of the pass under way
        self._pass_nodes: set[str] = set()
        self._gen: Iterator[None] | None = None  # the entity-by-entity logging of one pending item
        self._gen_what: tuple[str, int] = ("", 0)
        self._writer: _Writer | None = None
        self._drop_lock = threading.Lock()
        self._last_drop_warning = -math.inf
        self._busy_since: float | None = None
        self._dropped = 0
        self._accepted = 0  # counted by the logger (rows taken off the queue)
        self._logged = 0
        self._batches = 0
        self._errors = 0
        self._latency = collections.deque(maxlen=200_000)
        self._nodes: dict[str, _NodeState] = {}
        self._health_node: str | None = None
        self._skeleton_static: set[str] = set()  # subjects whose skeleton style is logged
        self._angle_names: set[str] = set()
        self._last_t = -math.inf
        self._bp_nodes: set[str] = set(self._nodes_hint)
        self._bp_first: float | None = time.monotonic() if self._nodes_hint else None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._closed = False
        self._close_lock = threading.Lock()

        self._rec = stream
        self._thread = threading.Thread(target=self._run, name="hmcs-rerun", daemon=True)
        for line in plan.messages:
            log.info("%s", line)
        self._thread.start()

    # ------------------------------------------------------------------ producer side
    def handle(self, out: NodeOutput) -> None:
        """Queue one output for logging; never blocks (unless ``lossless``). Drops (and counts) when the
        queue is full."""
        self._put(out)
        if not self._wake.is_set():
            self._wake.set()

    def handle_skeleton(self, t_dev: float, joints: dict[str, np.ndarray], angles: dict[str, float],
                        subject: str = "") -> None:
        """Queue the body's joint positions (m, ENU) and joint angles (degrees) at device time ``t_dev``;
        a named ``subject`` (several bodies) logs under ``/world/subjects/<subject>/skeleton`` and
        ``/subjects/<subject>/joints``."""
        self._put((float(t_dev), joints, angles, subject))

    def _put(self, item: Any) -> None:
        if len(self._queue) >= self._maxsize and self._lossless:
            while len(self._queue) >= self._maxsize and not self._closed and self._thread.is_alive():
                time.sleep(0.001)
        if self._closed or len(self._queue) >= self._maxsize:
            self._count_drop()
            return
        self._queue.append(item)

    def _count_drop(self) -> None:
        with self._drop_lock:
            self._dropped += 1
            now = time.monotonic()
            if now - self._last_drop_warning < 10.0:
                return
            self._last_drop_warning = now
        state = "stalled (a viewer not accepting data?)" if self.stalled else "behind"
        log.warning("Rerun output %s: its queue is full, %d rows dropped so far (acquisition is not affected)",
                    state, self._dropped)

    @property
    def stalled(self) -> bool:
        """True while one logger pass has been running for more than 5 s: Rerun is blocking (a gRPC
        peer that never accepted the data makes ``send_columns`` block once Rerun's buffer is full)."""
        since = self._busy_since
        return since is not None and time.monotonic() - since > 5.0

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait until the outputs are open (a viewer spawned, a peer connected or given up on after
        about 5 s); True when they are. Rows handed over before that are queued, not lost."""
        return self._ready.wait(timeout)

    @property
    def dropped(self) -> int:
        """Rows dropped because the queue was full (or the sink closed)."""
        return self._dropped

    def stats(self) -> dict[str, int]:
        """Counters: ``dropped``, ``queued``, ``taken`` (rows the logger took), ``logged`` (node rows sent),
        ``batches`` (logger passes), ``errors`` (passes of one node or the skeleton that failed) and
        ``stalled`` (1 while Rerun blocks the logger, see :attr:`stalled`)."""
        return {"dropped": self._dropped, "queued": len(self._queue), "taken": self._accepted,
                "logged": self._logged, "batches": self._batches, "errors": self._errors,
                "stalled": int(self.stalled)}

    @property
    def period(self) -> float:
        """The current pass period, seconds (see ``max_chunk_rate``)."""
        return self._wait

    def latencies(self) -> np.ndarray:
        """Seconds from each row's ``t_arrival`` to the return of the SDK call that logged its orientation
        (the most recent 200 000 rows with a finite arrival time)."""
        return np.array(self._latency, dtype=float)

    # ------------------------------------------------------------------ closing
    def close(self, timeout: float | None = None) -> None:
        """Log what is queued, flush and disconnect (which writes the ``.rrd`` footer). Idempotent.

        The logger thread does the flushing (with ``flush_timeout``) and the disconnect; ``close`` waits
        for it at most ``timeout`` seconds (default ``2 * flush_timeout + batch_period``). A gRPC peer that
        never answers makes Rerun's disconnect wait about 5 s more in the background; ``close`` does not.
        """
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._wake.set()
        limit = 2 * self._flush_timeout + self._wait if timeout is None else float(timeout)
        self._thread.join(limit)
        if self._thread.is_alive():
            log.warning("Rerun output did not finish within %.1f s (viewer not answering?); %d rows left "
                        "unlogged", limit, len(self._queue))

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ logger thread
    def _run(self) -> None:
        try:
            if self._rec is None:
                self._rec = self._open_stream()
            self._writer = _Writer(self._rec)
            self._log_world_static()
            self._ready.set()
        except Exception:
            log.exception("could not start the Rerun output; its rows are dropped")
            while not self._stop.wait(self._period):
                self._discard()
            self._discard()
            self._finish()
            return
        try:
            next_pass = time.monotonic() + self._wait
            in_pass = False
            while True:
                self._wake.wait(0.0 if in_pass else max(0.0, next_pass - time.monotonic()))
                self._wake.clear()
                stopping = self._stop.is_set()
                self._busy_since = time.monotonic()
                self._take()
                if not in_pass and (stopping or time.monotonic() >= next_pass):
                    self._chunks = 0
                    self._start_pass()
                    in_pass = True
                if in_pass and self._series_step(None if stopping else _SERIES_SLICE_S):
                    in_pass = False
                    self._wait = max(self._period, self._chunks / self._max_chunk_rate)
                    next_pass = time.monotonic() + self._wait
                self._busy_since = None
                if stopping:
                    self._take()
                    self._start_pass()
                    self._series_step(None)
                    break
                if self._pose_period:
                    # rows arriving meanwhile set the event, so the wait above returns at once for them:
                    # one wake-up per round instead of one per row
                    time.sleep(self._pose_period)
        finally:
            self._finish()

    def _finish(self) -> None:
        rec = self._rec
        if rec is None:
            return
        try:
            rec.flush(timeout_sec=self._flush_timeout)
        except Exception as err:  # raised after the timeout when a gRPC peer never answered
            log.warning("Rerun flush did not complete: %s", err)
        try:
            rec.disconnect()
        except Exception as err:
            log.warning("Rerun disconnect failed: %s", err)

    def _discard(self) -> None:
        n = 0
        while True:
            try:
                self._queue.popleft()
            except IndexError:
                break
            n += 1
        if n:
            with self._drop_lock:
                self._dropped += n

    def _open_stream(self) -> Any:
        import rerun as rr

        plan = self.plan
        batcher = None
        if self._batcher_tick is not None:
            batcher = rr.ChunkBatcherConfig(flush_tick=self._batcher_tick)
        rec = rr.RecordingStream(APPLICATION_ID, batcher_config=batcher)
        sinks: list[Any] = []
        if plan.spawn:
            # start (or find) the viewer only; the gRPC sink below streams to it with any other outputs
            spawn_viewer(plan.spawn_port)
            sinks.append(rr.GrpcSink(grpc_url("127.0.0.1", plan.spawn_port)))
        if plan.connect is not None and not (plan.spawn and plan.connect == grpc_url("127.0.0.1", plan.spawn_port)):
            sinks.append(rr.GrpcSink(plan.connect))
        if plan.serve_port is not None:
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=plan.serve_port))
        if plan.save is not None:
            sinks.append(rr.FileSink(str(plan.save)))
        bp = None
        if self._blueprint:
            from hmcs_daemon.sinks.blueprint import default_blueprint

            bp = default_blueprint(self._nodes_hint)
        # with an unreachable gRPC peer this waits about 5 s for the connection: acceptable here, in the
        # logger thread, while handle() keeps queueing
        rec.set_sinks(*sinks, default_blueprint=bp)
        return rec

    def _log_world_static(self) -> None:
        import rerun as rr

        self._rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._rec.log("/sink/dropped", rr.SeriesLines(names=["dropped rows"]), static=True)
        self._rec.log("/sink/queued", rr.SeriesLines(names=["queued rows"]), static=True)

    def _take(self) -> None:
        """Take every queued row and log its orientation now; keep the rows for the next series pass."""
        pop = self._queue.popleft
        held = self._held
        n0 = len(held)
        try:
            while True:
                held.append(pop())
        except IndexError:
            pass
        if len(held) == n0:
            return
        self._accepted += len(held) - n0
        nodes = self._nodes
        sts, tns, qs, arrivals = [], [], [], []
        for i in range(n0, len(held)):
            o = held[i]
            if isinstance(o, tuple):
                continue  # the skeleton goes with the series
            st = nodes.get(o.node)
            if st is None:
                try:
                    st = self._new_node(o.node)
                except Exception:
                    self._errors += 1
                    log.exception("Rerun set-up of node %s failed", o.node)
                    continue
            t = o.sample.t_dev
            if not math.isfinite(t):
                continue  # no place on the timeline: dropped and counted with its series
            sts.append(st)
            tns.append(round(t * 1e9))
            qs.append(o.q_sensor)
            arrivals.append(o.t_arrival)
        if not sts:
            return
        try:
            done = self._writer.transforms(sts, tns, qs)
        except Exception:
            self._errors += 1
            log.exception("Rerun logging of %d orientations failed", len(sts))
            return
        lat = self._latency
        for t_arr, t_done in zip(arrivals, done):
            if t_arr == t_arr:  # not NaN
                lat.append(t_done - t_arr)

    def _start_pass(self) -> None:
        """Group the held rows by node for a series pass (sent by :meth:`_series_step`)."""
        items, self._held = self._held, []
        if not items:
            return
        by_node: dict[str, list[NodeOutput]] = {}
        skeletons: dict[str, list[tuple]] = {}  # per subject
        for it in items:
            if isinstance(it, tuple):
                skeletons.setdefault(it[3], []).append(it)
            else:
                by_node.setdefault(it.node, []).append(it)
        self._pending.extend(by_node.items())
        for rows in skeletons.values():
            self._pending.append((None, rows))
        self._pass_nodes = set(by_node)

    def _series_step(self, budget: float | None) -> bool:
        """Send pending series for about ``budget`` seconds (``None``: all of them), an entity at a time
        (the ``_log_*`` generators yield after each chunk), so that orientations are never held up for
        long; True when the pass is complete."""
        pending = self._pending
        end = None if budget is None else time.monotonic() + budget
        while pending or self._gen is not None:
            if self._gen is None:
                name, rows = pending.popleft()
                self._gen_what = (name or "the skeleton", len(rows))
                self._gen = self._log_skeleton(rows) if name is None else self._log_node(name, rows)
            try:
                next(self._gen)
            except StopIteration:
                self._gen = None
            except Exception:
                self._gen = None
                self._errors += 1
                log.exception("Rerun logging of %s failed for %d rows", *self._gen_what)
            if end is not None and time.monotonic() >= end:
                break
        if pending or self._gen is not None:
            return False
        self._batches += 1
        if self._blueprint and not self._bp_nodes.issuperset(self._pass_nodes):
            self._send_blueprint(self._pass_nodes)
        return True

    def _send_blueprint(self, new_nodes: Iterable[str]) -> None:
        """Send the layout again with the nodes met so far; it becomes active only within the first
        seconds (so that nodes starting a little apart all get views) and after that only the default."""
        from hmcs_daemon.sinks.blueprint import default_blueprint

        names = list(self._nodes_hint) + [n for n in self._nodes if n not in self._nodes_hint]
        self._bp_nodes.update(new_nodes)
        now = time.monotonic()
        if self._bp_first is None:
            self._bp_first = now
        try:
            self._rec.send_blueprint(default_blueprint(names), make_active=now - self._bp_first < 5.0,
                                     make_default=True)
        except Exception:
            self._errors += 1
            log.exception("could not send the Rerun blueprint")

    # ---------------------------------------------------------------- per node
    def _send(self, entity: str, indexes: list, columns: Any) -> None:
        self._rec.send_columns(entity, indexes=indexes, columns=columns)
        self._chunks += 1

    def _scalars(self, entity: str, t_ns: np.ndarray, values: Any) -> None:
        """One chunk of ``Scalars``: device times (N,) ns and values (N,) or (N, k)."""
        self._writer.scalars(entity, t_ns, values)
        self._chunks += 1

    def _new_node(self, name: str) -> _NodeState:
        import rerun as rr

        # nodes named in advance keep their order (colours, place in the row); others follow
        if name in self._nodes_hint:
            index = self._nodes_hint.index(name)
        else:
            index = len(self._nodes_hint) + sum(1 for n in self._nodes if n not in self._nodes_hint)
        st = _NodeState(index=index)
        if self._health_node is None:
            self._health_node = name
        color = _PALETTE[st.index % len(_PALETTE)]
        base = f"/world/nodes/{name}"
        pos = [NODE_ROW_ORIGIN[0] + NODE_ROW_SPACING * st.index, NODE_ROW_ORIGIN[1], NODE_ROW_ORIGIN[2]]
        rec = self._rec
        st.position = np.array(pos, dtype=np.float32)
        rec.log(base, rr.Boxes3D(half_sizes=[NODE_HALF_SIZE], colors=[color], labels=[name],
                                 fill_mode="solid"), static=True)
        rec.log(base, rr.TransformAxes3D(axis_length=0.12), static=True)
        rec.log(f"/nodes/{name}/euler", rr.SeriesLines(names=[f"{name} {a}" for a in _EULER], colors=_XYZ_COLORS),
                static=True)
        if self._raw:
            for key, unit in (("gyr", "rad/s"), ("acc", "m/s^2"), ("mag", "uT")):
                rec.log(f"/nodes/{name}/{key}",
                        rr.SeriesLines(names=[f"{name} {key} {a} ({unit})" for a in "xyz"], colors=_XYZ_COLORS),
                        static=True)
        st.path = base
        st.pose = self._writer.node_pose(base, st.position)
        self._nodes[name] = st
        return st

    def _log_node(self, name: str, outs: list[NodeOutput]) -> Iterator[None]:
        st = self._nodes.get(name) or self._new_node(name)
        t = np.fromiter((o.sample.t_dev for o in outs), dtype=float, count=len(outs))
        if not np.all(np.isfinite(t)):  # no place on the timeline: dropped, counted
            keep = np.isfinite(t)
            with self._drop_lock:
                self._dropped += int((~keep).sum())
            outs = [o for o, k in zip(outs, keep) if k]
            t = t[keep]
            if not outs:
                return
        n = len(outs)
        tns = np.round(t * 1e9).astype(np.int64)
        base = f"/nodes/{name}"

        eul = np.array([o.euler_deg for o in outs], dtype=float).reshape(n, 3)
        self._scalars(f"{base}/euler", tns, eul)
        yield

        yield from self._log_internals(st, name, outs, tns)

        if self._raw:
            gyr = np.array([o.sample.gyr for o in outs], dtype=float).reshape(n, 3)
            acc = np.array([o.sample.acc for o in outs], dtype=float).reshape(n, 3)
            self._scalars(f"{base}/gyr", tns, gyr)
            yield
            self._scalars(f"{base}/acc", tns, acc)
            yield
            has_mag = [i for i, o in enumerate(outs) if o.sample.mag is not None]
            if has_mag:
                mag = np.array([outs[i].sample.mag for i in has_mag], dtype=float).reshape(len(has_mag), 3)
                self._scalars(f"{base}/mag", tns[has_mag], mag)
                yield

        yield from self._log_counters(st, name, outs, t)
        self._logged += n
        self._last_t = max(self._last_t, float(t.max()))

    def _classify_internals(self, st: _NodeState, name: str, internals: dict) -> None:
        """Put keys not met before into their entity: ``filter/lambda``, ``filter/errors`` (``*_error``),
        ``filter/flags`` (booleans as 0/1), ``filter/values`` (other numbers), ``filter/<key>`` (3-vectors)."""
        import rerun as rr

        changed: set[str] = set()
        for key, value in internals.items():
            if key in st.internal_kinds:
                continue
            kind = _numeric_kind(value)
            if kind == 0 and value is None:
                continue  # not known yet (e.g. a reference not measured so far): look again next time
            st.internal_kinds[key] = kind
            if kind == 3:
                self._rec.log(f"/nodes/{name}/filter/{key}",
                              rr.SeriesLines(names=[f"{name} {key} {a}" for a in "xyz"], colors=_XYZ_COLORS),
                              static=True)
            elif kind == 1:
                if key == "lambda":
                    group = "lambda"
                elif key.endswith("_error"):
                    group = "errors"
                elif isinstance(value, (bool, np.bool_)):
                    group = "flags"
                else:
                    group = "values"
                st.groups.setdefault(group, []).append(key)
                changed.add(group)
        for group in changed:
            keys = st.groups[group]
            self._rec.log(f"/nodes/{name}/filter/{group}", rr.SeriesLines(names=[f"{name} {k}" for k in keys]),
                          static=True)

    def _log_internals(self, st: _NodeState, name: str, outs: list[NodeOutput], tns: np.ndarray) -> Iterator[None]:
        first = outs[0].internals or {}
        if any(k not in st.internal_kinds for k in first):
            self._classify_internals(st, name, first)
        n = len(outs)
        rows = [o.internals or {} for o in outs]
        for group, keys in st.groups.items():
            get = [r.get for r in rows]
            try:  # numbers, booleans and None (NaN) convert in one go
                vals = np.array([[g(k) for k in keys] for g in get], dtype=float).reshape(n, len(keys))
            except (TypeError, ValueError):  # something else among them: value by value
                vals = np.array([[_as_float(g(k)) for k in keys] for g in get], dtype=float).reshape(n, len(keys))
            self._scalars(f"/nodes/{name}/filter/{group}", tns, vals[:, 0] if len(keys) == 1 else vals)
            yield
        for key, kind in st.internal_kinds.items():
            if kind != 3 or key not in first:
                continue
            vecs = [r.get(key) for r in rows]
            try:
                vals = np.array(vecs, dtype=float).reshape(n, 3)
            except (TypeError, ValueError):  # some rows without it
                vals = np.full((n, 3), np.nan)
                for i, v in enumerate(vecs):
                    if v is not None:
                        vals[i] = np.asarray(v, dtype=float).reshape(3)
            self._scalars(f"/nodes/{name}/filter/{key}", tns, vals)
            yield

    def _log_counters(self, st: _NodeState, name: str, outs: list[NodeOutput], t: np.ndarray) -> Iterator[None]:
        """The rows of this pass that are ``counter_period`` of device time apart; each counter's values
        in one chunk (a pass can be seconds long, the counters keep their own pace). A counter whose
        value did not change is sent again only every :data:`COUNTER_HOLD_S`."""
        import rerun as rr

        picked: list[int] = []
        rates: list[float] = []
        last = st.last_counter_t
        for i, ti in enumerate(t.tolist()):
            st.rate_rows += 1
            if math.isnan(st.rate_t):
                st.rate_t, st.rate_rows = ti, 0
            if ti - last < self._counter_period:
                continue
            last = ti
            picked.append(i)
            span = ti - st.rate_t
            rates.append(round(st.rate_rows / span, 3) if span > 0 else math.nan)  # no float noise to magnify
            st.rate_t, st.rate_rows = ti, 0
        st.last_counter_t = last
        if not picked:
            return
        columns: dict[str, list[float]] = {}
        for j, i in enumerate(picked):
            o = outs[i]
            row = {key: float(v) for key, v in (o.counters or {}).items() if _numeric_kind(v) == 1}
            if not any("rate" in k for k in row) and rates[j] == rates[j]:
                row["rate_hz"] = rates[j]
            if o.sample.temp == o.sample.temp:
                row["temp"] = float(o.sample.temp)
            for key, v in row.items():
                columns.setdefault(key, [math.nan] * len(picked))[j] = v
        tns = np.round(t[picked] * 1e9).astype(np.int64)
        t_end = float(t[picked[-1]])
        for key, vals in columns.items():
            keep = [j for j, v in enumerate(vals) if v == v]  # a key missing in some rows: only where it is
            if not keep:
                continue
            kept = [vals[j] for j in keep]
            sent = st.counter_sent.get(key)
            if sent is not None and all(v == sent[0] for v in kept) and t_end - sent[1] < COUNTER_HOLD_S:
                continue  # unchanged (most counters are 0 for hours): a chunk costs as much as a busy one
            st.counter_sent[key] = (kept[-1], float(t[picked[keep[-1]]]))
            path = f"/nodes/{name}/counters/{key}"
            if key not in st.counter_keys:
                st.counter_keys.add(key)
                self._rec.log(path, rr.SeriesLines(names=[f"{name} {key}"]), static=True)
            self._scalars(path, tns[keep], np.array(kept))
            yield
        if name == self._health_node:  # the sink's own health, once per pass with counters of one node
            self._scalars("/sink/dropped", tns[-1:], np.array([float(self._dropped)]))
            self._scalars("/sink/queued", tns[-1:], np.array([float(len(self._queue))]))

    # ---------------------------------------------------------------- skeleton
    def _log_skeleton(self, rows: list[tuple]) -> Iterator[None]:
        import rerun as rr

        rec = self._rec
        subject = rows[0][3]
        world = f"/world/subjects/{subject}/skeleton" if subject else "/world/skeleton"
        joints_root = f"/subjects/{subject}/joints" if subject else "/joints"
        names = list(rows[0][1].keys())
        same = [r for r in rows if list(r[1].keys()) == names]
        if len(same) != len(rows):  # the joint set changed within one pass: keep the first set's rows
            with self._drop_lock:
                self._dropped += len(rows) - len(same)
            rows = same
        n = len(rows)
        t = np.array([r[0] for r in rows], dtype=float)
        tcol = [rr.TimeColumn(TIMELINE, duration=seconds_to_duration(t))]
        pos = np.array([[np.asarray(r[1][j], dtype=float).reshape(3) for j in names] for r in rows])  # (n, J, 3)
        idx = {j: i for i, j in enumerate(names)}
        bones = self._bones
        if bones is None:
            bones = [(j, j + ".end") for j in names if j + ".end" in idx] or None
        if bones is not None:
            pairs = [(idx[a], idx[b]) for a, b in bones if a in idx and b in idx]
            strips = pos[:, [p for pair in pairs for p in pair], :].reshape(n * len(pairs), 2, 3)
            per_row = len(pairs)
        else:
            strips = pos  # one strip per row through all joints
            per_row = 1
        if subject not in self._skeleton_static:
            self._skeleton_static.add(subject)
            rec.log(f"{world}/bones", rr.LineStrips3D.from_fields(radii=[0.015], colors=[(200, 200, 200)]),
                    static=True)
            rec.log(f"{world}/joints", rr.Points3D.from_fields(radii=[0.025], colors=[(250, 200, 40)]),
                    static=True)
        if per_row:
            self._send(f"{world}/bones", tcol,
                       rr.LineStrips3D.columns(strips=strips).partition([per_row] * n))
        self._send(f"{world}/joints", tcol,
                   rr.Points3D.columns(positions=pos.reshape(-1, 3)).partition([len(names)] * n))
        angle_keys = [k for k in rows[0][2].keys()]
        for key in angle_keys:
            path = f"{joints_root}/{key}"
            if path not in self._angle_names:
                self._angle_names.add(path)
                rec.log(path, rr.SeriesLines(names=[key]), static=True)
            vals = np.array([float(r[2].get(key, np.nan)) for r in rows])
            self._scalars(path, np.round(t * 1e9).astype(np.int64), vals)
            yield


def _as_float(value: Any) -> float:
    """A scalar internal as float (NaN when missing or not a number)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _numeric_kind(value: Any) -> int:
    """1 for a real scalar (bool included), 3 for a 3-vector, 0 for anything else."""
    if isinstance(value, (bool, int, float, np.bool_, np.integer, np.floating)):
        return 1
    if isinstance(value, (list, tuple, np.ndarray)):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            return 0
        if arr.size == 1:
            return 1
        if arr.size == 3:
            return 3
    return 0
