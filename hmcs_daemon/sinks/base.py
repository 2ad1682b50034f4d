"""What the per-node pipeline hands to every output, the output interface, and the outputs policy.

The interface (what a new output implements)
--------------------------------------------
An output is a :class:`Sink`:

- ``handle(out)`` receives every :class:`NodeOutput`; ``handle_skeleton(t_dev, joints, angles)`` the
  body's joints when a body is configured; ``close()`` flushes and closes (idempotent). Each may raise:
  an exception is the output's failure (see below), never the run's.
- ``lossless`` (class attribute) declares the kind: ``True`` for files (``.rrd``, raw recorder, CSV,
  exports), which must keep every row; ``False`` for live views (a Rerun viewer, LSL, VMC), which
  may shed rows when they cannot keep up.
- ``queued`` (class attribute, default ``False``): ``True`` for an output that already runs its own
  thread behind its own bounded queue and applies the policy below itself (it must then never block
  in ``handle`` and must report through :attr:`Sink.failure` and :attr:`Sink.shed`). Every other
  output is run by an :class:`OutputRunner`.
- ``name``: how messages call it (the class name unless set).
- Sinks are context managers: ``with CsvSink(d) as sink: ...`` closes it.

The policy (``../shared/decisions.md``, "Outputs: which may lose rows")
-----------------------------------------------------------------------
The supervisor's fusion workers never call an output directly: each output has its own thread and
bounded queue (:class:`OutputRunner`), so nothing an output does runs in the reader or fusion path.

==========  =================================================  ==========================
kind        live run, queue full                               replay (``replay=True``)
==========  =================================================  ==========================
lossless    the output fails (stopped, reported, exit 1)       the caller waits for room
live        the row is shed and counted (``shed``)             the caller waits for room
==========  =================================================  ==========================

An output whose call raises (disk full, permission, a path that cannot be written) is failed: its
runner stops calling it, closes it, keeps the reason (:attr:`OutputRunner.failure`, one line naming
the file and the OS error), and the run goes on with the other outputs and acquisition. The CLI
shows failed outputs in the status line and the summary, and exits 1.
"""

from __future__ import annotations

import abc
import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from drivers.sample import Sample

log = logging.getLogger(__name__)

#: rows an output's queue holds before the policy applies (about 20 s of two nodes at 100 Hz)
DEFAULT_OUTPUT_QUEUE = 4096


class NodeOutput:
    """One fused sample of one node.

    :param node: the node's configured name (also its Rerun entity name).
    :param segment: body segment the node drives, or ``""``.
    :param sample: the calibrated input sample (SI units).
    :param q_sensor: filter output, sensor to ENU earth, ``[w, x, y, z]``, (4,).
    :param q_segment: segment orientation after sensor-to-segment alignment, (4,); equals
        ``q_sensor`` when the node has no alignment.
    :param euler_deg: ``[roll, pitch, yaw]`` of ``q_segment``, degrees, (3,); ``None`` (the pipeline's
        choice): computed from ``q_segment`` when first read (:func:`hmcs_daemon.fusion.quaternion.
        euler_deg_one`), since most outputs never read it and the Rerun output takes a whole chunk's
        at once (:func:`~hmcs_daemon.fusion.quaternion.euler_deg_rows`, the same values).
    :param internals: the filter's read-only internal values (see ``OrientationFilter.internals``): a
        mapping, which the pipeline gives as ``OrientationFilter.internals_snapshot()`` (its values are
        built when first read).
    :param counters: the node's health counters (frames, crc_errors, resyncs, seq_gaps, drops, ...).
    :param t_arrival: host time the sample's bytes arrived, seconds (``time.monotonic()`` domain).
    """

    __slots__ = ("node", "segment", "sample", "q_sensor", "q_segment", "_euler", "internals", "counters",
                 "t_arrival")

    def __init__(self, node: str, segment: str, sample: Sample, q_sensor: np.ndarray, q_segment: np.ndarray,
                 euler_deg: np.ndarray | None = None, internals: Mapping[str, Any] | None = None,
                 counters: dict | None = None, t_arrival: float = float("nan")) -> None:
        self.node = node
        self.segment = segment
        self.sample = sample
        self.q_sensor = q_sensor
        self.q_segment = q_segment
        self._euler = euler_deg
        self.internals = {} if internals is None else internals
        self.counters = {} if counters is None else counters
        self.t_arrival = t_arrival

    @property
    def euler_deg(self) -> np.ndarray:
        e = self._euler
        if e is None:
            from hmcs_daemon.fusion.quaternion import euler_deg_one

            e = self._euler = euler_deg_one(self.q_segment)
        return e

    @euler_deg.setter
    def euler_deg(self, value: np.ndarray | None) -> None:
        self._euler = value

    @property
    def euler_known(self) -> bool:
        """True when ``euler_deg`` was given or has been computed (read it without computing it)."""
        return self._euler is not None

    def __repr__(self) -> str:
        return (f"NodeOutput(node={self.node!r}, segment={self.segment!r}, seq={self.sample.seq}, "
                f"t_dev={self.sample.t_dev!r}, q_sensor={self.q_sensor!r})")


class Sink(abc.ABC):
    """Receives every node's outputs (see the module docstring for the contract)."""

    #: True: a file that must keep every row; False: a live view that may shed rows
    lossless: bool = True
    #: True: the sink runs its own thread and queue and applies the outputs policy itself
    queued: bool = False

    @property
    def name(self) -> str:
        """How messages and the status line call this output."""
        return type(self).__name__

    @property
    def failure(self) -> str | None:
        """Why the output failed, or ``None`` (only sinks with ``queued = True`` report it here)."""
        return None

    @property
    def shed(self) -> int:
        """Rows a live output has shed (only sinks with ``queued = True`` count them here)."""
        return 0

    @abc.abstractmethod
    def handle(self, out: NodeOutput) -> None: ...

    def handle_batch(self, outs: list[NodeOutput]) -> None:
        """Several outputs at once, in order (the supervisor hands each read pass's rows in one call);
        the same as ``handle`` on each, which is what the default does."""
        for out in outs:
            self.handle(out)

    def handle_blocks(self, blocks: list) -> None:
        """A read pass's fused samples as one :class:`hmcs_daemon.sinks.block.NodeBlock` per node (what
        the supervisor calls); the default hands their rows to :meth:`handle_batch`, built as they are
        read (:class:`~hmcs_daemon.sinks.block.BlockRows`). An output that takes the blocks' arrays
        overrides it. The list is the sink's to keep (queued as it is): the supervisor hands a new
        one every pass."""
        from hmcs_daemon.sinks.block import BlockRows

        self.handle_batch(BlockRows(blocks))

    def handle_skeleton(self, t_dev: float, joints: dict[str, np.ndarray], angles: dict[str, float],
                        subject: str = "") -> None:
        """Optional: the body's joint positions (m, ENU) and joint angles (degrees) at device time ``t_dev``;
        ``subject`` names the body when the config has several (``[[bodies]]``), else ``""``."""

    def handle_body(self, t_dev: float, q_segments: dict[str, np.ndarray]) -> None:
        """Optional: every node-driven segment's orientation ``q_GB`` (4,) (segment to ENU) paired at device
        time ``t_dev`` (the exports' frames; see :class:`hmcs_daemon.pipeline.BodyTracker`)."""

    def close(self) -> None:
        """Flush and close. Idempotent."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def describe_error(err: BaseException) -> str:
    """One line for an output's failure: the OS error's text, errno and file when it is one."""
    if isinstance(err, OSError) and err.strerror:
        where = f"{err.filename}: " if err.filename else ""
        return f"{where}{err.strerror} (errno {err.errno})"
    return f"{type(err).__name__}: {err}"


_END = object()


class OutputRunner:
    """Runs one output's calls in its own thread behind a bounded queue, with the outputs policy.

    :param name: the output's name in messages.
    :param lossless: the kind (see the module docstring).
    :param close: called once after the last queued call (also after a failure).
    :param replay: callers wait for room instead of the live policy (a replay applies back-pressure).
    :param queue_size: calls waiting before the policy applies.
    """

    def __init__(self, name: str, *, lossless: bool, close: Callable[[], Any] | None = None,
                 replay: bool = False, queue_size: int = DEFAULT_OUTPUT_QUEUE) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size!r}")
        self.name = name
        self.lossless = bool(lossless)
        self.replay = bool(replay)
        self.queue_size = int(queue_size)
        self._close_fn = close
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._put_lock = threading.Lock()
        self._queued = 0  # calls put (under _put_lock)
        self._done = 0  # calls taken by the thread (its own counter)
        self.calls = 0  # calls made successfully
        self.shed = 0
        self.failure: str | None = None
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=f"hmcs-out-{name}", daemon=True)
        self._thread.start()

    @property
    def failed(self) -> bool:
        return self.failure is not None

    @property
    def kind(self) -> str:
        return "lossless" if self.lossless else "live"

    def put(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)`` (one row) for the output's thread; never raises, never blocks a live run."""
        if self.failure is not None or self._closing:
            return
        with self._put_lock:
            if self._admit(1):
                self._queued += 1
                self._q.put((fn, args, 1))

    def put_rows(self, fn: Callable[[list], Any], rows: list) -> None:
        """Queue ``fn(rows)``, one call for several rows, with the policy applied per row as :meth:`put`
        would: the rows that fit are queued (a live output sheds the rest, counted; a lossless one
        fails), and a replay waits until all of them fit (or the queue is empty)."""
        n = len(rows)
        if n == 0 or self.failure is not None or self._closing:
            return
        with self._put_lock:
            k = self._admit(n)
            if k:
                self._queued += k
                self._q.put((fn, (rows if k == n else rows[:k],), k))

    def _admit(self, n: int) -> int:
        """How many of ``n`` rows to queue now, the output's policy applied (call under ``_put_lock``):
        all when they fit; a replay waits until they fit or the queue is empty; a lossless output fails
        (0); a live one keeps what fits and sheds the rest (counted)."""
        room = self.queue_size - (self._queued - self._done)
        if room >= n:
            return n
        if self.replay:
            while (self._queued - self._done > self.queue_size - n and self._queued > self._done
                   and self.failure is None and self._thread.is_alive()):
                time.sleep(0.001)
            return 0 if self.failure is not None else n
        if self.lossless:
            self.fail(f"cannot keep up: {self._queued - self._done} rows waiting (acquisition goes on "
                      f"without it)")
            return 0
        keep = max(0, room)
        self._shed(n - keep)
        return keep

    def _shed(self, n: int) -> None:
        before = self.shed
        self.shed += n
        if before == 0 or before // 1000 != self.shed // 1000:
            log.warning("%s cannot keep up: %d rows shed so far", self.name, self.shed)

    def fail(self, reason: str) -> None:
        """Mark the output failed (first reason kept); its thread stops calling it and closes it."""
        if self.failure is None:
            self.failure = reason
            log.error("output %s failed: %s", self.name, reason)
            self._q.put((_END, (), 0))

    def _run(self) -> None:
        q = self._q
        try:
            while True:
                fn, args, n = q.get()
                self._done += n
                if fn is _END:
                    break
                if self.failure is not None:
                    continue
                try:
                    fn(*args)
                    self.calls += n
                except Exception as err:
                    self.fail(describe_error(err))
                    log.debug("output %s failed", self.name, exc_info=True)
        finally:
            self._do_close()

    def _do_close(self) -> None:
        fn, self._close_fn = self._close_fn, None
        if fn is None:
            return
        try:
            fn()
        except Exception as err:
            self.fail(f"closing: {describe_error(err)}")
            log.debug("closing output %s failed", self.name, exc_info=True)

    def close(self, timeout: float | None = 30.0) -> None:
        """Run every queued call, then close the output. Idempotent."""
        with self._put_lock:
            if not self._closing:
                self._closing = True
                self._q.put((_END, (), 0))
        self._thread.join(timeout)
        if self._thread.is_alive():
            self.fail(f"still writing after {timeout:g} s; abandoned")

    def __enter__(self) -> "OutputRunner":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class OutputStatus:
    """A snapshot of one output for the status line and the summary."""

    name: str
    kind: str  # "lossless" | "live"
    rows: int
    shed: int
    failure: str | None


class SinkOutput:
    """A :class:`Sink` as the supervisor drives it: through an :class:`OutputRunner` unless the sink
    queues itself (``queued = True``)."""

    def __init__(self, sink: Sink, *, replay: bool, queue_size: int = DEFAULT_OUTPUT_QUEUE) -> None:
        self.sink = sink
        self.name = sink.name
        self.runner = None if sink.queued else OutputRunner(sink.name, lossless=sink.lossless, close=sink.close,
                                                            replay=replay, queue_size=queue_size)

    def handle(self, out: NodeOutput) -> None:
        r = self.runner
        if r is None:
            self.sink.handle(out)
        else:
            r.put(self.sink.handle, out)

    def handle_batch(self, outs: list[NodeOutput]) -> None:
        """Several rows in one call to the sink (and one queue operation)."""
        r = self.runner
        if r is None:
            self.sink.handle_batch(outs)
        else:
            r.put_rows(self.sink.handle_batch, outs)

    def handle_rows(self, outs: list[NodeOutput]) -> None:
        """A read pass's rows made one by one: to :meth:`handle_batch`, or as blocks of rows (one per
        node) to a sink that takes blocks."""
        if type(self.sink).handle_blocks is Sink.handle_blocks:
            self.handle_batch(outs)
        else:
            self.handle_blocks(_blocks_of_rows(outs))

    def handle_blocks(self, blocks: list) -> None:
        """A read pass's blocks (one per node) in one call to the sink (and one queue operation); the
        rows are counted for the outputs policy, and built, if the sink reads rows, in its thread."""
        r = self.runner
        if r is None:
            self.sink.handle_blocks(blocks)
        else:
            from hmcs_daemon.sinks.block import BlockRows

            rows = BlockRows(blocks)
            if type(self.sink).handle_blocks is Sink.handle_blocks:
                r.put_rows(self.sink.handle_batch, rows)
            else:  # the sink takes blocks: partly admitted, it gets the rows that fit as blocks of rows
                r.put_rows(lambda rs: self.sink.handle_blocks(rs.blocks if isinstance(rs, BlockRows) else
                                                              _blocks_of_rows(rs)), rows)

    def close(self, timeout: float | None = 30.0) -> None:
        if self.runner is None:
            self.sink.close()
        else:
            self.runner.close(timeout)

    def status(self) -> OutputStatus:
        r = self.runner
        if r is None:
            return OutputStatus(self.name, "lossless" if self.sink.lossless else "live", -1, self.sink.shed,
                                self.sink.failure)
        return OutputStatus(self.name, r.kind, r.calls, r.shed, r.failure)


def _blocks_of_rows(rows: list) -> list:
    """Rows (in pass order) as one block per run of rows of the same node."""
    from hmcs_daemon.sinks.block import NodeBlock

    out, run = [], []
    for r in rows:
        if run and r.node != run[-1].node:
            out.append(NodeBlock.from_rows(run))
            run = []
        run.append(r)
    if run:
        out.append(NodeBlock.from_rows(run))
    return out
