"""One Rerun recording stream fed from its own bounded queue by its own thread, with a loss policy.

Two kinds (the sink policy of the project):

- ``lossless`` (an ``.rrd`` file): nothing may be dropped. In a replay (``backpressure``) a full queue
  makes :meth:`StreamOutput.put` wait; in a live run it never waits: a file output that cannot keep up
  is stopped and marked failed (its reason says why), and every row after that counts as not written.
- ``live`` (a viewer): a full queue sheds the row (counted as shed, not a failure); in a replay it waits.

Each output has its own stream, so a viewer whose gRPC peer is gone (a stream that blocks once Rerun's
buffer is full) cannot hold up a file written beside it.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from hmcs_daemon.sinks.rerun.entities import EntityWriter, rows_in
from hmcs_daemon.sinks.rerun.heap import TRIM_PERIOD_S, release_free_heap

log = logging.getLogger(__name__)

#: the series of the nodes are written in this many steps per series period, each node in one of them
#: (by its place in the row of nodes), so the work of a period is spread over it instead of coming in
#: one burst that holds the interpreter for a long time (the other threads wait for it: latency)
SLOTS = 20
#: the least seconds between two steps (a shorter period gets fewer steps)
MIN_STEP_S = 0.05
#: the writer's turns: it works at most this many seconds (checked after every chunk and every pack of
#: rows) from the moment a read pass handed its rows, then waits for the next pass's rows (at most
#: :data:`TURN_WAIT_S`). So it works while the reading thread sleeps between its passes, and the reading
#: thread, waking for its next pass, waits for the interpreter for at most a turn's end, not for the
#: interpreter's switch interval (5 ms) at every read of the pass while the writer is busy.
TURN_S = 0.002
TURN_WAIT_S = 0.02
#: seconds the writer sleeps after a turn instead when it holds a quarter of its capacity (it is behind,
#: far more than a file period's rows: it catches up, working nearly all the time, and gives the other
#: threads only short breaks)
CATCH_UP_SLEEP_S = 0.0002


class StreamOutput:
    """A recording stream, its :class:`EntityWriter`, a queue and the thread between them.

    :param name: what the output is, for messages (``"file x.rrd"``, ``"viewer at URL"``).
    :param open_stream: makes the ``rerun.RecordingStream`` (called in the output's thread).
    :param make_writer: makes the :class:`EntityWriter` for a stream.
    :param lossless: a file (True) or a live view (False), see the module text.
    :param backpressure: wait for room instead of failing or shedding (replays).
    :param capacity: rows the output holds at most: queued, and taken by the writer but not written yet
        (a file writes each row within ``series_period``).
    :param pose_period: a live view's (``live_poses``) least seconds between two writes of its
        orientations; an output without ``live_poses`` writes each node's orientations with its series.
    :param series_period: seconds between two writes of everything else. The nodes are spread over it
        (:data:`SLOTS`): each node's series and its own orientations are written once per period, the
        nodes in turn.
    :param flush_timeout: seconds the final flush may take.
    :param keep_recent: seconds of rows (by arrival) kept after they were written, for a fallback file
        when a viewer is lost (0: none).
    :param path: the file a lossless output writes, if any.
    :param trim_period: least seconds between two returns of the process's free heap pages to the
        system, checked once per series period (:mod:`~hmcs_daemon.sinks.rerun.heap`; 0: never).
    :param live_poses: a live view's orientations: the writer's one entity of every node's newest
        orientation (:meth:`EntityWriter.write_live_poses`) is written as soon as a read pass's rows come, also
        between two chunks of the series (at most ``pose_period`` apart, 0: after every pass); each node's
        own orientations go with its series, once per ``series_period``.
    """

    def __init__(self, name: str, open_stream: Callable[[], Any], make_writer: Callable[[Any], EntityWriter], *,
                 lossless: bool, backpressure: bool = False, capacity: int = 300_000, pose_period: float = 1.0,
                 series_period: float = 1.0, flush_timeout: float = 2.0, keep_recent: float = 0.0,
                 path: Path | None = None, trim_period: float = TRIM_PERIOD_S, live_poses: bool = False) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1 row, got {capacity!r}")
        if not (pose_period > 0 or (live_poses and pose_period == 0)) or not series_period > 0:
            raise ValueError(f"periods must be positive seconds, got {pose_period!r} and {series_period!r}")
        self.name = name
        self.path = path
        self.lossless = lossless
        self.backpressure = backpressure
        self.capacity = int(capacity)
        self.pose_period = float(pose_period)
        self.series_period = max(float(series_period), self.pose_period)
        self.slots = max(1, min(SLOTS, int(self.series_period / MIN_STEP_S)))
        self.flush_timeout = float(flush_timeout)
        self.trim_period = float(trim_period)
        self.trims = 0  # times this output returned the free heap pages
        self.live_poses = bool(live_poses)
        self._in_poses = False  # taking rows and writing the live orientations (no second one inside)
        self._packing = False  # packing the nodes whose rows filled a pack (after the orientations)
        self._last_poses = -math.inf
        self._open_stream = open_stream
        self._make_writer = make_writer
        self._queue: collections.deque = collections.deque()  # (items, rows in them, time.monotonic() queued)
        self._count_lock = threading.Lock()
        self._rows_queued = 0  # rows ever queued (producers, under _count_lock)
        self._rows_taken = 0  # of those, rows taken off the queue (the output's thread)
        self._room = threading.Condition(threading.Lock())
        self._stop = threading.Event()
        self._wake = threading.Event()  # set by close() and by a producer waiting for room
        self._rows_in = threading.Event()  # set when rows come (a read pass): the writer's next turn
        self._ready = threading.Event()
        self.rec: Any = None
        self.writer: EntityWriter | None = None
        self.failed: str | None = None  # why the output stopped, or None
        self.accepted = 0
        self.shed = 0  # live: rows dropped on purpose (queue full)
        self.unwritten = 0  # rows that did not reach the stream for any other reason
        self.by_node: collections.Counter = collections.Counter()  # node -> rows shed or not written
        self.waited_s = 0.0  # back-pressure: seconds put() waited
        self.latency = collections.deque(maxlen=20_000)  # arrival -> orientation handed to Rerun, s (latest rows)
        #: live orientations: per write, seconds from the oldest rows' queueing (the producer's put) to
        #: the return of the call that carried them: the part of the latency this output adds
        self.queue_wait = collections.deque(maxlen=20_000)
        self._taken_since: float | None = None  # when the oldest rows taken since the last write were queued
        self._keep = self.keep_recent = float(keep_recent)
        self._recent: collections.deque = collections.deque()
        self._last_t = -math.inf
        self._turn_start = 0.0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"hmcs-rerun-{name.split()[0]}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ producer side
    def put(self, item: Any) -> None:
        """Queue a row (or a block of one node's rows); never blocks unless ``backpressure``. A full
        output sheds (live), fails (lossless, live run) or waits (replay)."""
        k = rows_in(item)
        if self.failed is not None or self._closed:
            self._count(item, shed=False)
            return
        if self.queued >= self.capacity:
            if self.backpressure:
                t0 = time.monotonic()
                self._wake.set()  # the writer makes room now rather than at its next step
                self._rows_in.set()
                with self._room:
                    while self.queued >= self.capacity and self.failed is None and not self._closed:
                        self._room.wait(0.05)
                self.waited_s += time.monotonic() - t0
                if self.failed is not None or self._closed:
                    self._count(item, shed=False)
                    return
            elif self.lossless:
                self.fail(f"could not keep up ({self.capacity} rows waiting)")
                self._count(item, shed=False)
                return
            else:
                self._count(item, shed=True)
                return
        self._enqueue([item], k)

    def put_batch(self, items: Sequence[Any], n_rows: int | None = None) -> None:
        """:meth:`put` of each item (rows, or blocks of one node's rows with ``n_rows`` their rows in
        all), in one step when they all fit (the common case)."""
        n = len(items) if n_rows is None else n_rows
        if self.failed is None and not self._closed and self.queued + n <= self.capacity:
            self._enqueue(list(items), n)  # its own list: a caller may reuse or clear the one it handed
            return
        for item in items:
            self.put(item)

    def _enqueue(self, items: Sequence[Any], n: int) -> None:
        with self._count_lock:  # several fusion threads may hand rows at once
            self._rows_queued += n
            self.accepted += n
        self._queue.append((items, n, time.monotonic()))
        ev = self._rows_in
        if not ev.is_set():  # set once until the writer waits again (Event.set takes a lock and notifies)
            ev.set()

    def _count(self, item: Any, *, shed: bool) -> None:
        k = rows_in(item)
        if shed:
            self.shed += k
        else:
            self.unwritten += k
        node = getattr(item, "node", None)
        self.by_node[node if node is not None else "skeleton"] += k

    def fail(self, reason: str) -> None:
        """Stop the output: what is queued and all that follows counts as not written."""
        if self.failed is not None:
            return
        self.failed = reason
        log.error("Rerun %s stopped: %s", self.name, reason)
        self._discard()
        with self._room:
            self._room.notify_all()

    def _discard(self) -> None:
        while True:
            try:
                items, n, _ = self._queue.popleft()
            except IndexError:
                break
            self._rows_taken += n
            for item in items:
                self._count(item, shed=False)

    # ------------------------------------------------------------------ state
    def wait_ready(self, timeout: float | None = None) -> bool:
        """True once the stream is open (or the output failed trying)."""
        return self._ready.wait(timeout)

    def _held(self) -> int:
        w = self.writer
        return w.held if w is not None else 0

    @property
    def queued(self) -> int:
        """Rows the output holds: in its queue, and taken by its writer but not written yet."""
        return self._rows_queued - self._rows_taken + self._held()

    @property
    def written(self) -> int:
        """Node rows whose series were handed to Rerun."""
        return self.writer.written if self.writer is not None else 0

    def recent(self) -> list:
        """The rows of the last ``keep_recent`` seconds already written, and every row still queued."""
        return [it for _, items in list(self._recent) for it in items] + \
            [it for items, _, _ in list(self._queue) for it in items]

    def not_written_by_node(self) -> collections.Counter:
        """Node name (or ``"skeleton"``) -> rows shed or not written by this output."""
        total = collections.Counter(self.by_node)
        if self.writer is not None:
            total.update(self.writer.not_written_by)
        return total

    def latencies(self) -> np.ndarray:
        return np.array(self.latency, dtype=float)

    def stats(self) -> dict[str, Any]:
        w = self.writer
        return {"accepted": self.accepted, "written": self.written, "queued": self.queued, "shed": self.shed,
                "unwritten": self.unwritten + (w.not_written if w else 0), "errors": w.errors if w else 0,
                "chunks": w.cols.chunks if w else 0, "failed": self.failed, "waited_s": round(self.waited_s, 3)}

    # ------------------------------------------------------------------ closing
    def close(self, timeout: float | None = None) -> None:
        """Write what is queued, flush (bounded by ``flush_timeout``) and disconnect; idempotent."""
        self._closed = True
        self._stop.set()
        self._wake.set()
        self._rows_in.set()
        with self._room:
            self._room.notify_all()
        if timeout is not None:
            limit = timeout
        elif self.failed is not None:  # nothing more to write; a lost peer's disconnect may take seconds
            limit = 0.5
        else:
            limit = 2 * self.flush_timeout + self.series_period + 5.0
        self._thread.join(limit)
        if self._thread.is_alive():
            log.warning("Rerun %s did not finish within %.1f s; %d rows left unwritten", self.name, limit,
                        self._rows_queued - self._rows_taken)
            self._discard()

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        try:
            self.rec = self._open_stream()
            self.writer = self._make_writer(self.rec)
            self.writer.cols.pause = self._pause_live if self.live_poses else self._pause
        except Exception as err:
            log.debug("Rerun %s could not open", self.name, exc_info=True)
            self.fail(f"could not open: {err}")
            self._ready.set()
            return
        self._ready.set()
        try:
            (self._run_live if self.live_poses else self._run_periods)()
        except Exception as err:
            log.debug("Rerun %s failed", self.name, exc_info=True)
            self.fail(f"{type(err).__name__}: {err}")
        finally:
            if self.failed is not None:
                self.writer.discard()  # what it held is not written either (counted)
            self._finish()

    def _run_periods(self) -> None:
        """The loop of a file (and of any output without ``live_poses``): each node's orientations with
        its series, in steps."""
        step = self.series_period / self.slots
        next_step, slot = time.monotonic() + step, 0
        while True:
            self._wake.wait(max(0.0, next_step - time.monotonic()))
            self._wake.clear()
            stopping = self._stop.is_set()
            if self.failed is not None:
                break
            self._take()
            if stopping:  # everything held, every node
                self._take()
                self._poses()
                self._series()
                break
            if self.backpressure and self.queued >= self.capacity // 2:
                # a replay faster than the periods, half full: everything held goes out now (in
                # chunks bigger than a period's) to make room, instead of waiting for each node's turn
                self._poses()
                self._series()
                self._notify()
            if time.monotonic() >= next_step:
                self._next_turn()  # start right after a read pass, not in the middle of one
                slot, next_step = self._step_and_advance(slot, next_step, step)

    def _run_live(self) -> None:
        """The loop of a live view (``live_poses``): every node's newest orientation after every read pass,
        each node's series (and its own orientations) in its step of the series period."""
        step = self.series_period / self.slots
        next_step, slot = time.monotonic() + step, 0
        while True:
            now = time.monotonic()
            if self._rows_in.is_set() and now - self._last_poses < self.pose_period:
                # rows came within the pose period: written at its end (close() sets _wake)
                self._wake.wait(max(0.0, min(next_step, self._last_poses + self.pose_period) - now))
                self._wake.clear()
            else:
                self._rows_in.wait(max(0.0, next_step - now))
            stopping = self._stop.is_set()
            if self.failed is not None:
                break
            if stopping:  # everything held, every node
                self._take()
                self._take()
                self._live_poses(force=True)
                self._poses()
                self._series()
                break
            self._live_poses()
            if self.backpressure and self.queued >= self.capacity // 2:
                # a replay faster than the periods, half full: everything held goes out now
                self._poses()
                self._series()
                self._notify()
            if time.monotonic() >= next_step:
                self._turn_start = time.monotonic()
                slot, next_step = self._step_and_advance(slot, next_step, step)

    def _step_and_advance(self, slot: int, next_step: float, step: float) -> tuple[int, float]:
        """Write step ``slot`` (:meth:`_step`); returns the next slot and when its step is due (a writer
        more than a series period behind skips ahead rather than writing steps back to back)."""
        self._step(slot)
        return (slot + 1) % self.slots, max(next_step + step, time.monotonic() - self.series_period)

    def _live_poses(self, force: bool = False) -> None:
        """Take the rows that came and write every node's newest orientation (at most every ``pose_period``)."""
        if self._in_poses:
            return
        now = time.monotonic()
        if not force and now - self._last_poses < self.pose_period:
            return
        self._in_poses = True
        try:
            self._rows_in.clear()  # before taking: rows queued meanwhile set it again
            self._take(defer_packing=True)  # the orientations first, the packing of full nodes after
            arrival = self.writer.write_live_poses()
            self._last_poses = now
            if len(arrival):
                done = time.monotonic()
                lat = done - arrival
                self.latency.extend(lat[lat == lat].tolist())
                if self._taken_since is not None:
                    self.queue_wait.append(done - self._taken_since)
            self._taken_since = None
        finally:
            self._in_poses = False
        if not self._packing:  # (a pause inside writes the next orientations, and leaves its packing here)
            self._packing = True
            try:
                self.writer.pack_full()  # its pauses write the orientations of rows that came meanwhile
            finally:
                self._packing = False

    def _pause_live(self) -> None:
        """:meth:`_pause` of a live view: after a chunk or a pack, the rows a read pass handed meanwhile
        have their orientations written first; after :data:`TURN_S` of work it waits for the next pass
        (at most :data:`TURN_WAIT_S`) and writes those."""
        if self._in_poses or self._stop.is_set():
            return
        if time.monotonic() - self._turn_start >= TURN_S:
            if self.queued >= self.capacity // 4:
                time.sleep(CATCH_UP_SLEEP_S)
            else:
                self._rows_in.wait(TURN_WAIT_S)
            self._turn_start = time.monotonic()
        if self._rows_in.is_set():
            self._live_poses()

    def _take(self, defer_packing: bool = False) -> None:
        q = self._queue
        n = len(q)
        if not n:
            return
        items: list = []
        rows = 0
        first_put = None
        for _ in range(n):
            batch, k, t_put = q.popleft()
            if first_put is None:
                first_put = t_put
            items += batch
            rows += k
        # off the queue, held by the writer as it adds them (counted short of them meanwhile rather than
        # twice: a live run near capacity must not fail for rows counted twice)
        self._rows_taken += rows
        if self._taken_since is None:
            self._taken_since = first_put
        with self._room:
            self._room.notify_all()
        self.writer.add(items, defer_packing=defer_packing)
        if self._keep:
            rec = self._recent
            now = time.monotonic()
            rec.append((now, items))
            horizon = now - self._keep
            while rec and rec[0][0] < horizon:
                rec.popleft()

    def _step(self, slot: int) -> None:
        """Write the nodes of one step (``slot``): their orientations and series; the skeletons and the
        output's own health with the first step."""
        for name in self.writer.node_names(slot, self.slots):
            self._poses([name])
            self.writer.write_series([name], bodies=False)
            self._notify()
        if slot == 0:
            self._series([])
            if self.trim_period > 0 and release_free_heap(self.trim_period):
                self.trims += 1

    def _pause(self) -> None:
        """After a chunk or a pack of rows: once this turn has lasted :data:`TURN_S`, wait for the next
        (see :data:`TURN_S`), or only sleep :data:`CATCH_UP_SLEEP_S` when a quarter full; never while closing
        (everything held is written at once)."""
        if time.monotonic() - self._turn_start < TURN_S or self._stop.is_set():
            return
        if self.queued >= self.capacity // 4:
            time.sleep(CATCH_UP_SLEEP_S)
            self._turn_start = time.monotonic()
        else:
            self._next_turn()

    def _next_turn(self) -> None:
        """Wait until rows come (the next read pass), at most :data:`TURN_WAIT_S`; a turn starts."""
        self._rows_in.clear()
        self._rows_in.wait(TURN_WAIT_S)
        self._turn_start = time.monotonic()

    def _notify(self) -> None:
        """Wake a producer waiting for room (back-pressure)."""
        if self.backpressure:
            with self._room:
                self._room.notify_all()

    def _poses(self, names: list[str] | None = None) -> None:
        arrival, t_dev = self.writer.write_poses(names)
        if not len(t_dev):
            return
        if not self.live_poses:  # else the latency is that of the live orientations
            lat = time.monotonic() - arrival
            self.latency.extend(lat[lat == lat].tolist())
        self._last_t = max(self._last_t, float(t_dev.max()))

    def _series(self, names: list[str] | None = None) -> None:
        """The series of ``names`` (default every node) and of the skeletons, then the health rows."""
        w = self.writer
        w.write_series(names)
        w.health = {"dropped": float(self.shed + self.unwritten + w.not_written), "queued": float(self.queued)}
        w.write_health(self._last_t)

    def _finish(self) -> None:
        rec = self.rec
        if rec is None:
            return
        try:
            rec.flush(timeout_sec=self.flush_timeout)
        except Exception as err:  # raised after the timeout when a gRPC peer never answered
            log.warning("Rerun %s: flush did not complete: %s", self.name, err)
        try:
            rec.disconnect()
        except Exception as err:
            log.warning("Rerun %s: disconnect failed: %s", self.name, err)
