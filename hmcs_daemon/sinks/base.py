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
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from drivers.sample import Sample

log = logging.getLogger(__name__)

#: rows an output's queue holds before the policy applies (about 20 s of two nodes at 100 Hz)
DEFAULT_OUTPUT_QUEUE = 4096


@dataclass(slots=True)
class NodeOutput:
    """One fused sample of one node.

    :param node: the node's configured name (also its Rerun entity name).
    :param segment: body segment the node drives, or ``""``.
    :param sample: the calibrated input sample (SI units).
    :param q_sensor: filter output, sensor to ENU earth, ``[w, x, y, z]``, (4,).
    :param q_segment: segment orientation after sensor-to-segment alignment, (4,); equals
        ``q_sensor`` when the node has no alignment.
    :param euler_deg: ``[roll, pitch, yaw]`` of ``q_segment``, degrees, (3,).
    :param internals: the filter's read-only internal values (see ``OrientationFilter.internals``).
    :param counters: the node's health counters (frames, crc_errors, resyncs, seq_gaps, drops, ...).
    :param t_arrival: host time the sample's bytes arrived, seconds (``time.monotonic()`` domain).
    """

    node: str
    segment: str
    sample: Sample
    q_sensor: np.ndarray
    q_segment: np.ndarray
    euler_deg: np.ndarray
    internals: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)
    t_arrival: float = float("nan")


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
        """Queue ``fn(*args)`` for the output's thread; never raises, never blocks a live run."""
        if self.failure is not None or self._closing:
            return
        with self._put_lock:
            if self._queued - self._done >= self.queue_size:
                if self.replay:
                    while (self._queued - self._done >= self.queue_size and self.failure is None
                           and self._thread.is_alive()):
                        time.sleep(0.001)
                    if self.failure is not None:
                        return
                elif self.lossless:
                    self.fail(f"cannot keep up: {self._queued - self._done} rows waiting (acquisition goes on "
                              f"without it)")
                    return
                else:
                    self.shed += 1
                    if self.shed == 1 or self.shed % 1000 == 0:
                        log.warning("%s cannot keep up: %d rows shed so far", self.name, self.shed)
                    return
            self._queued += 1
            self._q.put((fn, args))

    def fail(self, reason: str) -> None:
        """Mark the output failed (first reason kept); its thread stops calling it and closes it."""
        if self.failure is None:
            self.failure = reason
            log.error("output %s failed: %s", self.name, reason)
            self._q.put((_END, ()))

    def _run(self) -> None:
        q = self._q
        try:
            while True:
                fn, args = q.get()
                self._done += 1
                if fn is _END:
                    break
                if self.failure is not None:
                    continue
                try:
                    fn(*args)
                    self.calls += 1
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
                self._q.put((_END, ()))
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
