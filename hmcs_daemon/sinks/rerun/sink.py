"""The Rerun output of the daemon: fans rows out to a file output and a live output, each on its own
recording stream (:class:`~hmcs_daemon.sinks.rerun.output.StreamOutput`), watches the viewer, and says
at the end what was delivered and what was not.

- A file (``save``): lossless. Rows are written in chunks of ``file_period`` seconds (20 s): each chunk
  costs the same CPU whatever its rows, and bigger chunks make a smaller file. The nodes take turns
  within the period (one step of it each), so the work does not come in one burst. The file has no chunk
  manifest in its footer by default (``file_manifest``): to write one at the end, the SDK keeps about
  1 KiB of memory per chunk for the whole run (17 nodes: about 720 chunks and 0.7 MiB a minute,
  40 MiB an hour), and memory must stay flat however long the run. ``rerun rrd optimize`` adds the
  manifest afterwards (see ``docs/rerun.md``).
- A viewer (``spawn``, ``connect``, ``serve``): every node's newest orientation in one entity after
  every read pass (:mod:`~hmcs_daemon.sinks.rerun.poses`: one SDK call for all nodes), each node's own
  orientations and other series every ``live_series_period`` (1 s; longer for more than 25 nodes:
  :func:`live_series_period_for`); a full queue sheds rows (counted, not a failure).
- ``connect``: the URL is checked at start (:class:`~hmcs_daemon.sinks.rerun.viewer.ViewerUnreachable`),
  and watched while running: when it stops answering the sink warns (within about 1.5 s), stops
  sending there (a stream whose peer is gone blocks after some 700k rows), and writes the rows of the
  last seconds and all that follow to a fallback ``.rrd`` file; the run counts as failed.
- In a replay (``replay=True``) every output applies back-pressure: :meth:`RerunSink.handle` waits.
"""

from __future__ import annotations

import collections
import logging
import os
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from hmcs_daemon.sinks.base import NodeOutput, Sink
from hmcs_daemon.sinks.rerun.entities import PACK_ROWS, EntityWriter, SkeletonRow, live_pack_rows
from hmcs_daemon.sinks.rerun.layout import APPLICATION_ID, EntityLayout
from hmcs_daemon.sinks.rerun.output import StreamOutput
from hmcs_daemon.sinks.rerun.plan import OutputPlan, check_writable, fallback_path, plan_outputs
from hmcs_daemon.sinks.rerun.rrd import verify_rrd
from hmcs_daemon.sinks.rerun.viewer import check_endpoint, endpoint_of, grpc_url, port_open, spawn_viewer

log = logging.getLogger(__name__)

#: the SDK's log filter when the user set none: warnings and errors, as the SDK shows by default, but
#: not the one warning a file output without manifest (on purpose, see the module text) gets from it
RUST_LOG_DEFAULT = "warn,re_log_encoding::rrd::file_sink=error"
if "rerun" not in sys.modules:  # the SDK reads RUST_LOG once, when it is first imported
    os.environ.setdefault("RUST_LOG", RUST_LOG_DEFAULT)

#: seconds between two checks that the viewer still answers; lost after two failed checks
WATCH_PERIOD_S = 0.5
#: seconds of rows a live output keeps after writing them, for the fallback file
KEEP_RECENT_S = 2.0
#: seconds between two writes of a node to a file: every write is one chunk per entity, and a chunk
#: costs about 0.25 ms of CPU whatever its rows (docs/rerun.md), so 20 s costs half the chunks of 10 s
#: (17 nodes: about 12 a second) and makes a smaller file; a SIGKILL loses at most this much
FILE_PERIOD_S = 20.0
#: a live view's nodes whose series are written per second at most. Each node's series are about 14
#: entities, one SDK call each per write, and a call costs about 0.25 ms of CPU whatever its rows
#: (``send_columns`` with a gRPC server sink, about 0.15 ms of it in the calling thread): at 100 nodes
#: and a 1 s period that was 1 400 calls and about 35 % of a core a second, and the interpreter held
#: that long made the other threads late. 25 nodes a second is about 350 calls (under a tenth of a
#: core): with more nodes the live series period grows (:func:`live_series_period_for`; 100 nodes: 4 s),
#: the 3D view's orientations do not (after every read pass). Nothing is left out: a period's rows go
#: in bigger chunks.
LIVE_SERIES_NODES_PER_S = 25.0


def live_series_period_for(least: float, nodes: int) -> float:
    """Seconds between two writes of each node's series to a viewer: ``least``, or longer for more
    nodes than :data:`LIVE_SERIES_NODES_PER_S` (``nodes`` the nodes named in advance)."""
    return max(float(least), nodes / LIVE_SERIES_NODES_PER_S)


class RerunSink(Sink):
    """Streams every node's output (and the skeleton) to Rerun without holding up acquisition.

    It queues itself (``queued = True``, see :mod:`hmcs_daemon.sinks.base`): each of its outputs has
    its own thread, queue and policy, and :attr:`failure` / :attr:`shed` report them to the supervisor.
    It counts as ``lossless`` when it writes a file.

    :param plan: the outputs (see :func:`~hmcs_daemon.sinks.rerun.plan.plan_outputs`); or give
        ``spawn``/``connect``/``save``/``serve`` as keyword arguments and the plan is made here.
    :param nodes: node names known in advance (for the blueprint's per-node views and colours).
    :param bones: skeleton bones as ``(joint_a, joint_b)`` pairs (see :class:`EntityWriter`).
    :param layout: entity paths (host and subject prefixes); default: one host, one body.
    :param blueprint: send the default layout (:mod:`hmcs_daemon.sinks.rerun.blueprint`).
    :param replay: a replay, not a live run: every output waits for room instead of dropping.
    :param raw_sensors: also plot the calibrated gyroscope, accelerometer and magnetometer values.
    :param counter_period: seconds of device time between two values of the health counters.
    :param diagnostics_every: write the filter internals and raw sensor series of every k-th row only
        (default 2: 50 Hz for 100 Hz nodes, which keeps a file within 1.2 MB per node-minute).
    :param file_period: seconds between two writes of a node to a file (each of its entities gets one
        chunk per write; the nodes take turns within the period). A SIGKILL loses at most this much.
    :param live_pose_period: least seconds between two writes of the viewer's 3D orientations (0, the
        default: after every read pass).
    :param live_series_period: seconds between two writes of the other series to a viewer.
    :param capacity: rows each output holds at most, queued or taken and not written yet (400 000:
        about 4 minutes of 17 nodes, 40 s of 100; a file holds up to ``file_period`` of rows anyway).
    :param flush_timeout: seconds the final flush of each output may take.
    :param file_manifest: end a file with the manifest of every chunk (``FileSink(write_footer=True)``):
        faster random access for readers, but memory that grows by about 1 KiB per chunk until the
        file is closed. Default off (see the module text); the file is complete and readable either way.
    :param recording_id: the Rerun recording id (several hosts sharing one recording); default: new.
    :param neutral: node -> ``(q_neutral, forward)`` of its body segment, for Euler angles that read
        0 / 0 / 0 in the N-pose (:class:`~hmcs_daemon.sinks.rerun.entities.EntityWriter`).
    :param joints: subject (``None``: the single body) -> joint names, known in advance, for a panel per
        joint in the first layout (a file opens with its first one).
    :param stream: a ready recording stream (or a stand-in) as the only output, live unless ``lossless``;
        for tests.
    :param lossless: with ``stream``: treat it as a file.

    :raises ViewerUnreachable: ``connect`` names a URL where nothing answers.
    :raises OSError: ``save`` names a file that cannot be written (one line naming it and why).
    """

    def __init__(
        self,
        plan: OutputPlan | None = None,
        *,
        nodes: Sequence[str] = (),
        bones: Sequence[tuple[str, str]] | None = None,
        layout: EntityLayout | None = None,
        blueprint: bool = True,
        replay: bool = False,
        raw_sensors: bool = True,
        counter_period: float = 0.5,
        diagnostics_every: int = 2,
        file_period: float = FILE_PERIOD_S,
        live_pose_period: float = 0.0,
        live_series_period: float = 1.0,
        capacity: int = 400_000,
        flush_timeout: float = 2.0,
        file_manifest: bool = False,
        recording_id: str | None = None,
        neutral: dict[str, tuple[np.ndarray, Any]] | None = None,
        joints: dict[str | None, Sequence[str]] | None = None,
        stream: Any = None,
        lossless: bool = False,
        **plan_kwargs: Any,
    ) -> None:
        for key, value in (("file_period", file_period), ("live_series_period", live_series_period),
                           ("flush_timeout", flush_timeout)):
            if not value > 0:
                raise ValueError(f"{key} must be positive seconds, got {value!r}")
        if not live_pose_period >= 0:
            raise ValueError(f"live_pose_period must be >= 0 seconds, got {live_pose_period!r}")
        if not counter_period >= 0:
            raise ValueError(f"counter_period must be >= 0 seconds, got {counter_period!r}")
        if int(diagnostics_every) != diagnostics_every or diagnostics_every < 1:
            raise ValueError(f"diagnostics_every must be a whole number >= 1, got {diagnostics_every!r}")
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1 row, got {capacity!r}")
        if plan is None:
            plan = plan_outputs(**plan_kwargs) if stream is None else OutputPlan()
        elif plan_kwargs:
            raise ValueError(f"give either a plan or output arguments, not both: {sorted(plan_kwargs)}")
        self.plan = plan
        self.layout = layout if layout is not None else EntityLayout()
        self.recording_id = recording_id or str(uuid.uuid4())
        self._nodes_hint = list(nodes)
        self._neutral = dict(neutral or {})
        self._joints = {k: list(v) for k, v in (joints or {}).items()}
        self._blueprint = blueprint
        self._replay = bool(replay)
        self._writer_args = dict(nodes=self._nodes_hint, bones=bones, raw_sensors=raw_sensors,
                                 counter_period=counter_period, diagnostics_every=int(diagnostics_every),
                                 neutral=neutral)
        self._file_period = float(file_period)
        self._capacity = int(capacity)
        self._flush_timeout = float(flush_timeout)
        self.file_manifest = bool(file_manifest)
        self._bp_sent: dict[int, tuple] = {}
        self._bp_first = time.monotonic()
        self._closed = False
        self._close_lock = threading.Lock()
        self._lost: str | None = None  # why the viewer counts as lost
        self._fallback: StreamOutput | None = None
        self._verified: dict[Path, str | None] = {}  # file -> None when complete, else why not
        self.file: StreamOutput | None = None
        self.live: StreamOutput | None = None
        self._notes: list[str] = []  # lines for the start of a run besides the plan's

        # checks that fail at once, with one clear line, before any thread starts
        if plan.connect is not None and stream is None:
            check_endpoint(plan.connect)
        if plan.save is not None and stream is None:
            check_writable(plan.save)

        if stream is not None:
            out = self._output("test stream", lambda: stream, lossless=lossless)
            if lossless:
                self.file = out
            else:
                self.live = out
        else:
            if plan.save is not None:
                self.file = self._output(f"file {plan.save}", lambda: self._open_file(plan.save), lossless=True,
                                         path=plan.save)
            if plan.live:
                series_s = live_series_period_for(live_series_period, len(self._nodes_hint))
                if series_s > live_series_period:
                    self._notes.append(f"{len(self._nodes_hint)} nodes: the viewer's plots are written every "
                                       f"{series_s:g} s (the 3D view after every read pass)")
                # a lost viewer's fallback file gets the rows of the last seconds and every row held for
                # the series not written yet: a period's
                self.live = self._output(self._live_name(), self._open_live, lossless=False,
                                         pose_period=live_pose_period, series_period=series_s,
                                         keep_recent=KEEP_RECENT_S + series_s if plan.connect is not None else 0.0,
                                         live_poses=True)
        self._watch_stop = threading.Event()
        self._watcher: threading.Thread | None = None
        if stream is None and plan.viewer_url is not None:
            self._watcher = threading.Thread(target=self._watch, name="hmcs-rerun-watch", daemon=True)
            self._watcher.start()

    @property
    def messages(self) -> list[str]:
        """Lines for the start of a run: the plan's (what goes where), then how the outputs write."""
        return [*self.plan.messages, *self._notes]

    # ------------------------------------------------------------------ the Sink interface
    queued = True

    @property
    def lossless(self) -> bool:  # type: ignore[override]
        """True when the sink writes a file (the kind the outputs policy and the status line use)."""
        return self.file is not None

    @property
    def name(self) -> str:
        """``Rerun`` and where its data goes, e.g. ``Rerun file x.rrd + viewer at URL``."""
        return "Rerun " + " + ".join(o.name for o in self.outputs) if self.outputs else "Rerun"

    @property
    def failure(self) -> str | None:
        """Why the sink failed, or ``None``: a file output that stopped or did not read back, or a
        connected viewer that stopped answering."""
        for o in self.outputs:
            if o.lossless and o.failed is not None:
                return f"{o.name}: {o.failed}"
        for path, why in self._verified.items():
            if why is not None:
                return f"file {path} is incomplete: {why}"
        return self._lost

    @property
    def shed(self) -> int:
        """Rows the live view shed because it could not keep up (not a failure)."""
        return self.live.shed if self.live is not None else 0

    # ------------------------------------------------------------------ outputs
    @property
    def outputs(self) -> list[StreamOutput]:
        return [o for o in (self.file, self.live, self._fallback) if o is not None]

    def _live_name(self) -> str:
        p = self.plan
        if p.connect is not None:
            return f"viewer at {p.connect}"
        if p.spawn:
            return f"viewer at {grpc_url('127.0.0.1', p.spawn_port)}"
        return f"server at {grpc_url('127.0.0.1', p.serve_port)}"

    def _output(self, name: str, open_stream, *, lossless: bool, pose_period: float | None = None,
                series_period: float | None = None, keep_recent: float = 0.0,
                path: Path | None = None, live_poses: bool = False) -> StreamOutput:
        period = self._file_period
        return StreamOutput(
            name, open_stream, lambda rec: self._make_writer(rec, live_poses), lossless=lossless,
            backpressure=self._replay, capacity=self._capacity,
            pose_period=pose_period if live_poses else pose_period or period,
            series_period=series_period or period, flush_timeout=self._flush_timeout, keep_recent=keep_recent,
            path=path, live_poses=live_poses)

    def _make_writer(self, rec: Any, live_poses: bool = False) -> EntityWriter:
        return _BlueprintWriter(self, rec, self.layout, live_poses=live_poses,
                                pack_rows=live_pack_rows(len(self._nodes_hint)) if live_poses else PACK_ROWS,
                                **self._writer_args)

    def _new_stream(self, batcher: Any = None) -> Any:
        import rerun as rr

        rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id, batcher_config=batcher)
        # rows carry device time only: Rerun's wall-clock log_time would differ between a live run and
        # its replay and costs encoding and space
        rec.set_log_time_enabled(False)
        return rec

    def _default_blueprint(self) -> Any:
        if not self._blueprint:
            return None
        from hmcs_daemon.sinks.rerun.blueprint import default_blueprint

        return default_blueprint(self.layout, self._nodes_hint, joints=self._joints or None,
                                 rotation_nodes=list(self._neutral))

    def _open_file(self, path: Path) -> Any:
        import rerun as rr

        # the batcher holds only the few ``log`` calls (static parts, health names): every chunk comes
        # through ``send_columns``, which bypasses it. Its default tick (200 ms) woke its thread five
        # times a second for nothing; a file needs them only by the next period (and ``flush`` at close)
        rec = self._new_stream(rr.ChunkBatcherConfig(flush_tick=self._file_period))
        # without the footer's manifest the SDK keeps nothing per chunk: memory stays flat (module text)
        rec.set_sinks(rr.FileSink(str(path), write_footer=self.file_manifest),
                      default_blueprint=self._default_blueprint())
        return rec

    def _open_live(self) -> Any:
        import rerun as rr

        p = self.plan
        sinks: list[Any] = []
        if p.spawn:
            spawn_viewer(p.spawn_port)
            sinks.append(rr.GrpcSink(grpc_url("127.0.0.1", p.spawn_port)))
        if p.connect is not None and not (p.spawn and p.connect == grpc_url("127.0.0.1", p.spawn_port)):
            sinks.append(rr.GrpcSink(p.connect))
        if p.serve_port is not None:
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=p.serve_port))
        rec = self._new_stream()
        rec.set_sinks(*sinks, default_blueprint=self._default_blueprint())
        return rec

    def _send_blueprint(self, writer: EntityWriter) -> None:
        """Send the layout again when the writer met nodes or joints the last one did not show; it
        becomes active only within the first seconds (nodes starting a little apart all get views)."""
        if not self._blueprint:
            return
        key = (tuple(writer.nodes), tuple((s, tuple(j)) for s, j in writer.joint_names.items()))
        if self._bp_sent.get(id(writer)) == key:
            return
        self._bp_sent[id(writer)] = key
        from hmcs_daemon.sinks.rerun.blueprint import default_blueprint

        names = list(self._nodes_hint) + [n for n in writer.nodes if n not in self._nodes_hint]
        joints = {k: list(v) for k, v in self._joints.items()}
        for subject, met in writer.joint_names.items():
            joints[subject] = joints.get(subject, []) + [j for j in met if j not in joints.get(subject, [])]
        try:
            # a file has no viewer to disturb: its newest layout is the one it opens with
            active = writer.rec is not (self.live.rec if self.live is not None else None) \
                or time.monotonic() - self._bp_first < 5.0
            writer.rec.send_blueprint(default_blueprint(self.layout, names, joints=joints,
                                                        rotation_nodes=list(self._neutral)),
                                      make_active=active, make_default=True)
        except Exception:
            writer.errors += 1
            log.exception("could not send the Rerun blueprint")

    # ------------------------------------------------------------------ the viewer
    def _watch(self) -> None:
        """Check every :data:`WATCH_PERIOD_S` that the viewer still accepts connections."""
        url = self.plan.viewer_url
        host, port = endpoint_of(url)
        live = self.live
        if live is None or not live.wait_ready(30):
            return
        misses = 0
        while not self._watch_stop.wait(WATCH_PERIOD_S):
            if port_open(port, host, timeout=0.3):
                misses = 0
                continue
            misses += 1
            if misses >= 2:
                self._viewer_lost(url)
                return

    def _viewer_lost(self, url: str) -> None:
        live = self.live
        if live is None or self._closed:
            return
        if self.plan.connect is None:  # a spawned viewer closed by its user: a live view, not a failure
            log.warning("the Rerun viewer at %s was closed; rows from now on are not shown", url)
            live.fail("the viewer was closed")
            return
        self._lost = f"the Rerun viewer at {url} stopped answering"
        if self.file is None:
            path = fallback_path(self.plan.fallback_dir, "hmcs-fallback")
            try:
                check_writable(path)
                fb = self._output(f"fallback file {path}", lambda: self._open_file(path), lossless=True,
                                  path=path)
            except OSError as err:
                log.error("%s; no fallback file either: %s", self._lost, err)
            else:
                # new rows go to the fallback from now on; then the recent ones (a row may come twice,
                # none is missed between the two)
                self._fallback = fb
                for row in live.recent():
                    fb.put(row)
                log.warning("%s; writing the last %.0f s and everything from now on to %s", self._lost,
                            live.keep_recent, path)
        else:
            log.warning("%s; the data goes on to %s", self._lost, self.plan.save)
        live.fail(self._lost)

    # ------------------------------------------------------------------ producer side
    def handle(self, out: NodeOutput) -> None:
        """Queue one output for every Rerun output; waits only in a replay (back-pressure)."""
        for o in (self.file, self.live, self._fallback):
            if o is not None:
                o.put(out)

    def handle_batch(self, outs: list[NodeOutput]) -> None:
        """Queue several outputs for every Rerun output at once (the same as ``handle`` on each)."""
        for o in (self.file, self.live, self._fallback):
            if o is not None:
                o.put_batch(outs)

    def handle_blocks(self, blocks: list) -> None:
        """Queue a read pass's blocks (one node's rows each, ``hmcs_daemon.sinks.block.NodeBlock``) whole
        for every Rerun output: the writer takes their arrays as they are (the same as ``handle`` on
        each of their rows)."""
        try:
            n = sum([b.n for b in blocks])  # NodeBlock.n: len() without a Python call per block
        except AttributeError:  # blocks of another kind
            n = sum(map(len, blocks))
        for o in (self.file, self.live, self._fallback):
            if o is not None:
                o.put_batch(blocks, n)

    def handle_skeleton(self, t_dev: float, joints: dict[str, np.ndarray], angles: dict[str, float],
                        subject: str = "") -> None:
        """Queue a body's joint positions (m, ENU) and joint angles (deg) at device time ``t_dev``;
        ``subject`` names the body when there are several (``""``: the single body)."""
        row = SkeletonRow(float(t_dev), joints, angles, subject or None)
        for o in (self.file, self.live, self._fallback):
            if o is not None:
                o.put(row)

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait until every output is open (a viewer spawned, a file created); True when they are."""
        end = None if timeout is None else time.monotonic() + timeout
        return all(o.wait_ready(None if end is None else max(0.0, end - time.monotonic())) for o in self.outputs)

    # ------------------------------------------------------------------ what happened
    @property
    def dropped(self) -> int:
        """Rows some output did not write (shed by a live view, or lost by a failed output)."""
        return sum(o.shed + o.stats()["unwritten"] for o in self.outputs)

    def not_written_by_node(self) -> dict[str, int]:
        """Node name (or ``"skeleton"``) -> rows some output shed or did not write."""
        total: collections.Counter = collections.Counter()
        for o in self.outputs:
            total.update(o.not_written_by_node())
        return dict(total)

    @property
    def failed(self) -> bool:
        """True when a file output failed or is incomplete, or a connected viewer was lost."""
        return self.failure is not None

    def stats(self) -> dict[str, Any]:
        """Totals over the outputs (``dropped``, ``queued``, ``written``, ``errors``) and each output's own."""
        per = {o.name: o.stats() for o in self.outputs}
        return {"dropped": self.dropped, "queued": sum(o.queued for o in self.outputs),
                "logged": max((s["written"] for s in per.values()), default=0),
                "errors": sum(s["errors"] for s in per.values()), "outputs": per}

    def latencies(self) -> np.ndarray:
        """Seconds from each row's arrival to the return of the call that handed its orientation to Rerun,
        of the live output when there is one, else of the file output."""
        out = self.live or self.file
        return out.latencies() if out is not None else np.array([])

    def summary(self) -> list[str]:
        """Lines for the end of a run: what each output delivered, shed, or failed to write."""
        lines: list[str] = []
        for o in self.outputs:
            s = o.stats()
            if o.lossless:
                why = o.failed or self._verified.get(o.path)
                if why is not None:
                    lines.append(f"the Rerun {o.name} is incomplete: {why}; {s['unwritten']} rows not written")
                elif o.path is not None:
                    size = o.path.stat().st_size / 1e6 if o.path.exists() else 0.0
                    lines.append(f"saved {o.path} ({s['written']} rows, {size:.1f} MB); open it with: rerun {o.path}")
                else:
                    lines.append(f"Rerun {o.name}: {s['written']} rows written")
                continue
            text = f"Rerun {o.name}: {s['written']} rows delivered"
            poses = o.writer.poses if o.writer is not None else None
            if poses is not None and poses.behind:
                text += (f" (the 3D view drew each node's newest orientation of every read pass; {poses.behind} "
                         "rows that came with a newer one are in the nodes' own entities only)")
            if s["shed"]:
                text += f", {s['shed']} shed (the view could not keep up)"
            if o.failed is not None:
                text += f", {s['unwritten']} not delivered ({o.failed})"
            lines.append(text)
        return lines

    # ------------------------------------------------------------------ closing
    def close(self, timeout: float | None = None) -> None:
        """Write what is queued, flush and disconnect every output (writes the ``.rrd`` footer), then
        check that each file reads back. Idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._watch_stop.set()
        for o in self.outputs:
            o.close(timeout)
        for o in self.outputs:
            if o.path is not None and o.failed is None:
                self._verified[o.path] = why = verify_rrd(o.path, footer=self.file_manifest)
                if why is not None:
                    log.error("the Rerun file %s is incomplete: %s", o.path, why)

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _BlueprintWriter(EntityWriter):
    """An :class:`EntityWriter` that has its sink send the layout again when it meets new nodes or joints."""

    def __init__(self, sink: RerunSink, rec: Any, layout: EntityLayout, **kwargs: Any) -> None:
        super().__init__(rec, layout, **kwargs)
        self._sink = sink

    def write_series(self, names: Sequence[str] | None = None, bodies: bool = True) -> int:
        n = super().write_series(names, bodies)
        self._sink._send_blueprint(self)
        return n
