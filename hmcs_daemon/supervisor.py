r"""Threads, queues, reconnects and health: the running daemon.

One thread per transport (it opens, reconnects and, unless the shared I/O thread does it, reads the
link), and fusion workers that each run the pipelines of a group of nodes (by default one worker for
every node)::

    transport --read--> decoder --route by node id--> bounded queue --> worker --> output queues --> sinks
              \--> recorder queue --> recorder              (per node)        NodePipeline  (one thread each)

- The reader never waits for fusion or output: it puts samples into the node's bounded queue without
  blocking, and a full queue drops the sample and counts it (``drops``), never silently. Replays run
  with ``lossless=True`` instead, where the reader waits for room so that no sample is lost.
- A worker serves its nodes' queues in arrival order, each node's samples strictly in sequence. Why
  not one thread per node: Python runs one thread at a time anyway (the GIL), and on the machines
  measured every wake-up of a thread that slept costs about as much as fusing a sample (cold caches,
  the hand-over of the GIL), so 17 nodes at 100 Hz spent more CPU waking 17 workers than fusing
  (``tools/bench_load.py`` measures it; ``fusion_threads`` gives more workers).
- For the same reason the bytes of every link whose transport has a file descriptor (serial ports,
  ptys, sockets) are read by one shared I/O thread (``hmcs-io``) that waits on all of them at once,
  in passes at least ``read_pass_s`` apart. What one pass read from every link goes to each worker as
  one queue item (a list of ``(node, samples)`` pairs), and the worker hands every output the pass's
  rows in one call (``handle_batch``): one wake-up and one queue operation per pass, not per link or row.
  When no output reads rows (every sink takes blocks, :meth:`Sink.handle_blocks`, or there is none:
  :attr:`Supervisor.rows_wanted` is False) the links decode into columns
  (:class:`drivers.formats.frames.FrameRows`), each node's frames of a pass go through its filter in one
  call and the outputs get one :class:`hmcs_daemon.sinks.block.NodeBlock` per node, with no per-sample
  objects unless something reads the rows.
  With one fusion worker (the default) the I/O thread runs that worker's pipelines itself at the end
  of each pass (``fuse_in_io``): with the GIL a second thread gives no parallelism, only a wake-up and
  a hand-over per pass. The worker thread then serves only the links read by their own threads.
  In that arrangement, with blocks for every output, a pass over the ready serial devices is one
  compiled call (``hmcs_daemon._pass_accel.read_pass``, :attr:`Supervisor.read_pass_compiled`): the
  reads, the decoding, the routing's common case and each chunk's fusion into its block, with no
  Python frame per link; what it does not take (a recorder, a URL transport, frames of an unknown or
  of several node ids, a full node queue, an end or error of the read) goes the Python way above.
  Each link's own thread still opens it, waits out the backoff and reconnects it: opening an
  ``/dev/rfcommN`` can block for seconds while Bluetooth connects, and must hold up no other link.
  Transports without a descriptor (I2C, replay) are read by their link's thread. ``shared_io=False``
  reads every link in its own thread.
- A link that raises :class:`drivers.errors.LinkLostError`, fails to open, or delivers no valid frame
  for ``watchdog_s`` (a Bluetooth link can take 20 s to report its loss) is closed and reopened after
  an exponential backoff with jitter (``backoff_initial_s`` doubling up to ``backoff_max_s``), while
  every other link keeps running.
- Workers never call an output: every sink, and the recorder, runs in its own thread behind its own
  bounded queue (:class:`hmcs_daemon.sinks.base.OutputRunner`), with the outputs policy of
  ``hmcs_daemon.sinks.base``: in a live run a live output sheds rows (counted) and a lossless one that
  cannot keep up or whose call raises (disk full, permission) is *failed*: stopped, closed and reported
  (:meth:`Supervisor.failed_outputs`), while acquisition and the other outputs go on. In a replay
  (``lossless=True``) every output applies back-pressure instead.
- There is one read path: both the shared I/O thread and a link's own thread call the link's
  :meth:`_Link.pump`, and a transport says "no more data" in one way only, by raising
  :class:`drivers.errors.EndOfData`. Whether a transport can be waited on is its
  :meth:`~drivers.transports.base.Transport.fileno` (``None``: read in its own thread).
- :meth:`Supervisor.stop` ends the readers, lets the workers drain their queues, then lets every
  output finish its queue and close, so every file is complete. ``with Supervisor(...) as sup:``
  starts and stops it.
"""

from __future__ import annotations

import gc
import logging
import math
import queue
import random
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

from drivers.errors import DeviceError, EndOfData, LinkLostError, TransportError
from drivers.formats.frames import FrameRows
from drivers.sample import Sample
from drivers.transports.base import Transport
from drivers.transports.samples import SampleSource
from hmcs_daemon.config import DaemonConfig
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.sinks.base import DEFAULT_OUTPUT_QUEUE, OutputRunner, OutputStatus, Sink, SinkOutput

try:  # the shared I/O thread's pass over its ready links, compiled (setup.py builds it; optional)
    from hmcs_daemon import _pass_accel as _pass_compiled

    if not hasattr(_pass_compiled, "read_pass"):  # an older build: the Python pass
        _pass_compiled = None
except ImportError:
    _pass_compiled = None

log = logging.getLogger(__name__)

_STOP = object()  # end-of-stream marker in a node queue
_DEFAULTS = DaemonConfig()  # the one source of the daemon's defaults (``[daemon]`` in docs/config.md)
#: seconds between two passes of the shared I/O thread over the links, at least (``[daemon]
#: read_pass_s``): each wake-up costs about as much as the reads it does, and nodes that deliver in
#: independent bursts would otherwise wake it hundreds of times a second; a pass reads whatever every
#: link has by then (adds at most this much to the latency)
READ_PASS_S = _DEFAULTS.read_pass_s
#: seconds between two looks of the shared I/O thread at its links' watchdogs (a fraction of watchdog_s)
WATCH_EVERY_S = 0.1
#: the shortest window the status's rate is measured over (a node's bursts make shorter ones read 0 or
#: far too high)
RATE_WINDOW_MIN_S = 0.5
#: the cyclic garbage collector's first threshold while a supervisor runs (Python's default is 700). The
#: per-sample objects hold no reference cycles (their reference counts free them), yet with the default
#: the collector ran about 25 times a second at 100 nodes, and its older generations, which also scan
#: every object of the start-up, held the I/O thread for up to tens of milliseconds (the p99 latency of
#: 100 nodes was 200-370 ms from that alone). The start-up's objects are frozen (``gc.freeze``) as well.
GC_THRESHOLD0 = 10_000
#: seconds a thread may hold the interpreter before another one waiting for it gets it, while a
#: supervisor runs (Python's default is 5 ms). The outputs' threads (the Rerun writer packing its rows)
#: otherwise keep the shared I/O thread waiting up to 5 ms at a time: at 100 nodes saving an ``.rrd``
#: the p99 of arrival -> handed to sinks was 11 ms with 5 ms and 5 ms with 1 ms, at the same CPU.
SWITCH_INTERVAL_S = 0.001
_gc_lock = threading.Lock()
_gc_state: dict = {"users": 0, "saved": None, "switch": None}


def _gc_running(on: bool) -> None:
    """Tune the interpreter for a running supervisor (``on``): the garbage collector's threshold and the
    threads' switch interval; undo that when the last one stops."""
    with _gc_lock:
        if on:
            _gc_state["users"] += 1
            if _gc_state["users"] == 1:
                saved = gc.get_threshold()
                _gc_state["saved"] = saved
                gc.freeze()  # the start-up's objects: never scanned again while running
                gc.set_threshold(max(saved[0], GC_THRESHOLD0), *saved[1:])
                _gc_state["switch"] = sys.getswitchinterval()
                sys.setswitchinterval(min(_gc_state["switch"], SWITCH_INTERVAL_S))
        else:
            _gc_state["users"] -= 1
            if _gc_state["users"] == 0 and _gc_state["saved"] is not None:
                gc.set_threshold(*_gc_state["saved"])
                gc.unfreeze()
                sys.setswitchinterval(_gc_state["switch"])
                _gc_state["saved"] = _gc_state["switch"] = None


class _Link:
    """One link as both read loops see it: the shared I/O thread and the link's own thread call the
    same :meth:`pump`, so there is one read path (read, record, decode, route) and one end-of-data
    signal (:class:`drivers.errors.EndOfData`)."""

    __slots__ = ("sup", "spec", "lh", "transport", "decoder", "route", "accept_any", "backoff", "fd",
                 "last_valid", "done", "ended", "t_last", "pending", "feed_rows", "fast")

    def __init__(self, sup: "Supervisor", spec: "LinkSpec", lh: "LinkHealth", transport: Transport, decoder,
                 route: dict, backoff: "Backoff") -> None:
        self.sup, self.spec, self.lh, self.transport, self.decoder = sup, spec, lh, transport, decoder
        self.route, self.accept_any, self.backoff = route, route.get(None), backoff
        self.fd = -1
        self.last_valid = 0.0
        self.done = threading.Event()  # set by the I/O thread once it no longer uses the transport
        self.ended = False  # end of data (True) or a broken link (False)
        self.t_last = math.nan  # arrival time of the last chunk
        #: while the shared I/O thread reads the link: its pass buffer (worker -> queue items of this
        #: pass), so that one pass over every link hands each worker one item; ``None``: routed at once
        self.pending: dict | None = None
        #: the decoder's columnar feed (the compiled node-frame decoder's ``feed_rows``), or ``None``: also
        #: when an output reads rows (the decoder's own samples are then cheaper than rows made from columns)
        self.feed_rows = None if sup.rows_wanted else getattr(decoder, "feed_rows", None)
        #: while the shared I/O thread reads the link: what its compiled pass needs to read, decode and
        #: fuse it (:meth:`fast_read`), else ``None`` (:meth:`pump`)
        self.fast: _FastRead | None = None

    def fast_read(self) -> "_FastRead | None":
        """What the compiled pass needs of this connection when it may take its reads (the transport is
        read by one ``os.read``, ``Transport.raw_read``; the frames decode into columns; no recorder,
        which gets every chunk from :meth:`chunk`), else ``None``."""
        raw = getattr(self.transport, "raw_read", None)
        if self.feed_rows is None or self.sup._recorder_out is not None or raw is None:
            return None
        got = raw()
        if got is None:
            return None
        fast = _FastRead()
        fast.fd, fast.read_size = got
        fast.stats, fast.lh, fast.feed_rows, fast.backoff = self.decoder.stats, self.lh, self.feed_rows, self.backoff
        # the one node every frame of the link goes to, if there is one (else the pass routes by node id)
        if self.accept_any is not None:
            fast.node_id, fast.name = -1, self.accept_any
        elif len(self.route) == 1:
            ((fast.node_id, fast.name),) = self.route.items()
        else:
            fast.node_id, fast.name = -2, None
        fast.work = w = None if fast.name is None else self.sup._work[fast.name]
        fast.failed = None if w is None else w.failed
        fast.link_counters = None
        return fast

    def connected(self, now: float) -> None:
        """A (re)opened connection: the watchdog starts again."""
        self.last_valid = now
        self.ended = False
        rec = self.sup._recorder_out
        if rec is not None:
            rec.put(self.sup.recorder.link_opened, self.spec.name, self.spec.url)

    def pump(self, timeout: float) -> bool | None:
        """Read once (waiting up to ``timeout`` s) and pass the chunk on; ``None`` while the link goes
        on, ``True`` at end of data, ``False`` when the link broke. A sample source (no decoder) is read
        with ``read_samples`` and its samples routed as decoded frames are."""
        lh = self.lh
        try:
            if self.decoder is None:
                samples = self.transport.read_samples(timeout)
                if samples:
                    self.route_samples(samples)
                return None
            data, t_host = self.transport.read(timeout)
        except EndOfData:
            # what the decoder still holds that needs no more bytes (a last line without its newline)
            if self.decoder is not None:
                self._route(self.decoder.flush(self.t_last))
            return True
        except (LinkLostError, DeviceError) as err:
            lh.link_losses += 1
            lh.last_error = str(err)
            log.warning("%s: link lost: %s", self.spec.name, err)
            return False
        if data:
            self.chunk(data, t_host)
        return None

    def chunk(self, data: bytes, t_host: float) -> None:
        """Record, decode and route one chunk of bytes."""
        sup = self.sup
        # whole nanoseconds, the resolution recordings keep: live and replay see equal times
        t_host = round(t_host * 1e9) / 1e9 if t_host == t_host else t_host
        self.lh.bytes_in += len(data)
        rec = sup._recorder_out
        if rec is not None:
            rec.put(sup.recorder.write, self.spec.name, data, t_host)
        self.t_last = t_host
        feed_rows = self.feed_rows
        if feed_rows is not None:  # the frames as columns: no Sample object per frame on the way
            frames = feed_rows(data, t_host, FrameRows)  # the FrameRows itself, made by the decoder
            if frames is not None:
                self.route_frames(frames)
            return
        samples = self.decoder.feed(data, t_host)
        if samples:
            self.route_samples(samples)

    def route_frames(self, frames: FrameRows) -> None:
        """Hand one chunk's decoded frames (columns) to their node as one batch (the watchdog sees valid
        data); frames of several nodes, or of a node id nobody has, go on as samples, one by one."""
        sup = self.sup
        self.last_valid = sup._clock()
        self.backoff._n = 0  # Backoff.reset() written out (this module's class): this runs for every chunk
        node = frames.node
        name = self.accept_any if self.accept_any is not None else self.route.get(node) if node >= 0 else None
        if name is None:
            self._route(frames.samples())
            return
        pending = self.pending
        w = sup._work[name]
        nh = w.nh
        n = frames.n
        if pending is not None and sup.queue_size - (nh.queued - nh.processed) >= n:
            # Supervisor._route_batch's common case (room in the node's queue, the pass buffer) written out
            nh.queued += n
            items = pending.get(w.worker)
            if items is None:
                pending[w.worker] = [(w, frames)]
            else:
                items.append((w, frames))
        else:
            sup._route_batch(name, frames, self.lh, pending)

    def route_samples(self, samples: list) -> None:
        """Hand decoded samples to their nodes' queues (the watchdog sees valid data)."""
        sup = self.sup
        if self.decoder is None:
            self.lh.samples_in += len(samples)
        self.last_valid = sup._clock()
        self.backoff.reset()
        self._route(samples)

    def _route(self, samples: list) -> None:
        if samples:
            self.sup._route_samples(samples, self.route, self.accept_any, self.lh, self.pending)

    def watchdog_expired(self, now: float) -> bool:
        """True (counted and logged) when no valid frame came for the supervisor's ``watchdog_s``."""
        sup = self.sup
        if not (sup.watchdog_s and sup.reconnect) or now - self.last_valid <= sup.watchdog_s:
            return False
        lh = self.lh
        lh.watchdog_trips += 1
        lh.last_error = f"no valid frame for {sup.watchdog_s:g} s"
        log.warning("%s: %s; reconnecting", self.spec.name, lh.last_error)
        return True


class _FastRead:
    """What the compiled read pass (``hmcs_daemon/_pass_accel.c``, ``read_pass``) needs of one connection,
    looked up once when the link is handed to the shared I/O thread (:meth:`_Link.fast_read`) instead of
    by name for every chunk: the read (``fd``, ``read_size``), the decoder's ``feed_rows`` and ``stats``,
    the link's health ``lh`` and ``backoff``, and the one node every frame of the link goes to, when
    there is one: ``node_id`` (-1: every id, the link's ``accept_any``; -2: none, the pass routes each
    chunk by its node id), ``name``, its ``work`` (:class:`_NodeWork`) and ``failed`` (the bound method);
    and ``link_counters``, the dict of :meth:`Supervisor._link_counters` the pass made for that node's
    last chunk (its blocks share it while the values stay the same), or ``None``.
    The C file reads these slots by their offsets: renaming one needs it changed too (its first call
    raises, and tests/test_read_pass.py fails)."""

    __slots__ = ("fd", "read_size", "stats", "lh", "feed_rows", "backoff", "node_id", "name", "work", "failed",
                 "link_counters")


class _NodeWork:
    """What a worker needs of one node. A worker's queue items are lists of ``(work, samples)`` pairs
    (one list per read pass, every node of the pass in it), or ``[(work, _STOP)]`` at a node's end."""

    __slots__ = ("name", "pipe", "nh", "queue", "worker")

    def __init__(self, name: str, pipe: NodePipeline, nh: "NodeHealth", q: queue.SimpleQueue, worker: int) -> None:
        self.name, self.pipe, self.nh, self.queue, self.worker = name, pipe, nh, q, worker

    def failed(self, sample: Sample) -> None:
        """A sample whose processing raised (called in the except block: the traceback is logged)."""
        nh = self.nh
        nh.pipeline_errors += 1
        if nh.pipeline_errors == 1:
            log.exception("%s: pipeline failed on a sample", self.name)


@dataclass(frozen=True)
class LinkSpec:
    """One transport and the nodes it carries.

    :param name: name for messages and recordings (the node's name when the link has one node).
    :param url: transport URL (``drivers.transports.open_transport``).
    :param format: wire-format name (``drivers.formats.create_decoder``).
    :param nodes: node id -> node name; the key ``None`` accepts every id (one node per link).
    :param decoder_options: keyword arguments for the decoder.
    :param transport_options: keyword arguments for the transport.
    """

    name: str
    url: str
    format: str
    nodes: dict
    decoder_options: dict = field(default_factory=dict)
    transport_options: dict = field(default_factory=dict)


class Backoff:
    """Exponential backoff with jitter: ``initial``, ``2 * initial``, ... capped at ``maximum`` seconds,
    each stretched by a random factor in ``[1, 1 + jitter]`` (never beyond ``maximum``)."""

    def __init__(self, initial: float = _DEFAULTS.backoff_initial_s, maximum: float = _DEFAULTS.backoff_max_s,
                 jitter: float = 0.25,
                 rng: random.Random | None = None) -> None:
        if not (0 < initial <= maximum):
            raise ValueError(f"backoff needs 0 < initial <= maximum, got {initial!r} and {maximum!r}")
        if jitter < 0:
            raise ValueError(f"jitter must be >= 0, got {jitter!r}")
        self.initial, self.maximum, self.jitter = float(initial), float(maximum), float(jitter)
        self._rng = rng or random.Random()
        self._n = 0

    def next(self) -> float:
        """The next delay in seconds."""
        base = min(self.maximum, self.initial * 2.0 ** self._n)
        self._n = min(self._n + 1, 60)
        return min(self.maximum, base * (1.0 + self.jitter * self._rng.random()))

    def reset(self) -> None:
        """After a link delivered data again: start from ``initial``."""
        self._n = 0


class LinkHealth:
    """Counters of one link, written by its reader thread only."""

    def __init__(self, spec: LinkSpec) -> None:
        self.spec = spec
        self.state = "starting"  # starting | connecting | up | down | done | failed | stopped
        self.connects = 0
        self.reconnects = 0
        self.link_losses = 0
        self.watchdog_trips = 0
        self.open_failures = 0
        self.bytes_in = 0
        self.foreign = 0  # samples whose node id no configured node has
        self.samples_in = 0  # samples a sample source (lsl://) delivered
        self.last_error = ""
        self.decoder = None  # the link's StreamDecoder once set up
        self.transport = None  # the link's Transport once set up

    @property
    def transport_counters(self) -> dict[str, int]:
        """What the transport skipped as damaged (``Transport.counters``); ``{}`` before set-up."""
        return self.transport.counters() if self.transport is not None else {}

    @property
    def decoder_stats(self) -> dict[str, int]:
        """The decoder's counters (crc_errors, resyncs, bytes_discarded, ...); ``{}`` before set-up."""
        return self.decoder.stats.as_dict() if self.decoder is not None else {}


class NodeHealth:
    """Counters of one node. The reader writes ``queued``/``drops``, the worker the rest."""

    def __init__(self, name: str, link: LinkHealth, latency_window: int = 2000) -> None:
        self.name = name
        self.link = link
        self.queued = 0
        self.drops = 0
        self.processed = 0
        self.outputs = 0
        self.pipeline_errors = 0
        self.latencies: deque[float] = deque(maxlen=latency_window)
        self._last_counters: dict = {}
        #: the node's latest block of fused samples (its last row's counters are :attr:`last_counters`)
        self.last_block = None

    @property
    def last_counters(self) -> dict:
        """The counters of the node's latest output (``{}`` before the first)."""
        b = self.last_block
        if b is not None:
            self._last_counters = b.counters_at(-1)
            self.last_block = None
        return self._last_counters

    @last_counters.setter
    def last_counters(self, value: dict) -> None:
        self.last_block = None
        self._last_counters = value


@dataclass(frozen=True)
class NodeStatus:
    """A snapshot for the status line (rates in Hz, latencies in milliseconds)."""

    name: str
    state: str
    rate_hz: float
    outputs: int
    drops: int
    lost: int  # samples the node sent that never arrived (sequence gaps)
    crc_errors: int
    resyncs: int
    reconnects: int
    errors: int  # pipeline errors, frames of unknown node ids, units the decoder rejected (bad, over-long)
    latency_ms_median: float
    latency_ms_p99: float
    last_error: str = ""
    #: samples dropped because their device time did not advance (received, unlike ``lost``)
    stale: int = 0


class Supervisor:
    """Runs every link's reader and every node's worker.

    :param links: the transports and the nodes on each.
    :param pipelines: node name -> its :class:`NodePipeline`.
    :param sinks: outputs fed by every worker.
    :param recorder: raw-byte recorder fed every chunk before decoding, through its own queue and thread
        (``write(link_name, data, t_host)``, ``link_opened(link_name, url)``, ``close()``), or ``None``.
    :param transport_factory: ``url, **options -> Transport`` (``drivers.transports.open_transport``).
    :param decoder_factory: ``format, **options -> StreamDecoder`` (``drivers.formats.create_decoder``).
    :param watchdog_s: seconds without a valid frame before a link is reopened; ``0`` disables it.
    :param reconnect: reopen failed links (live); ``False`` ends a link at its first failure or end of
        data (replay).
    :param lossless: a replay: readers wait for room in a full queue instead of dropping, and every
        output applies back-pressure instead of shedding or failing.
    :param measure_latency: record arrival-to-output latency (meaningless for replayed arrival times).
    :param clock: the host clock arrival times are stamped with (``time.monotonic``).
    :param fusion_threads: worker threads; node ``i`` goes to worker ``i % fusion_threads`` (at most one
        per node). Each node keeps its own bounded queue and drop count whatever the number.
    :param shared_io: read the links that have a file descriptor in one shared I/O thread (see above).
    :param output_queue_size: calls each output's queue holds before the outputs policy applies.
    :param tune_gc: while running, freeze the start-up's objects out of the cyclic garbage collector
        and run it less often (:data:`GC_THRESHOLD0`), and let threads take the interpreter from one
        another sooner (:data:`SWITCH_INTERVAL_S`); undone when the last such supervisor stops.
    :param fuse_in_io: the shared I/O thread fuses its pass's samples itself instead of handing them
        to the worker thread (each worker's pipelines still run one pass at a time, under the worker's
        lock); ``None``: when there is one worker. The reader then waits for fusion, which with one
        worker and the GIL it did anyway; the node queues' bound and drop counts do not apply to it.
    """

    def __init__(self, links: Sequence[LinkSpec], pipelines: dict[str, NodePipeline], sinks: Iterable[Sink], *,
                 recorder=None, transport_factory: Callable[..., Transport] | None = None,
                 decoder_factory: Callable | None = None, watchdog_s: float = _DEFAULTS.watchdog_s,
                 queue_size: int = _DEFAULTS.queue_size, backoff_initial_s: float = _DEFAULTS.backoff_initial_s,
                 backoff_max_s: float = _DEFAULTS.backoff_max_s, reconnect: bool = True,
                 lossless: bool = False, measure_latency: bool = True, read_timeout_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic, rng: random.Random | None = None,
                 fusion_threads: int = _DEFAULTS.fusion_threads, shared_io: bool = _DEFAULTS.shared_io,
                 output_queue_size: int = DEFAULT_OUTPUT_QUEUE, read_pass_s: float = READ_PASS_S,
                 fuse_in_io: bool | None = None, tune_gc: bool = True) -> None:
        if not (0 <= read_pass_s <= 0.1):
            raise ValueError(f"read_pass_s must be 0..0.1 seconds, got {read_pass_s!r}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size!r}")
        if not (isinstance(fusion_threads, int) and fusion_threads >= 1):
            raise ValueError(f"fusion_threads must be an integer >= 1, got {fusion_threads!r}")
        if watchdog_s < 0:
            raise ValueError(f"watchdog_s must be >= 0, got {watchdog_s!r}")
        if transport_factory is None:
            from drivers.transports import open_transport as transport_factory
        if decoder_factory is None:
            from drivers.formats import create_decoder as decoder_factory
        self.links = list(links)
        self.pipelines = dict(pipelines)
        self.sinks = list(sinks)
        self.recorder = recorder
        self._transport_factory = transport_factory
        self._decoder_factory = decoder_factory
        self.watchdog_s = float(watchdog_s)
        self.reconnect = reconnect
        self.lossless = lossless
        self.measure_latency = measure_latency
        self.read_timeout_s = read_timeout_s
        self.read_pass_s = float(read_pass_s)
        self._clock = clock
        self._rng = rng or random.Random()
        self._backoff_args = (backoff_initial_s, backoff_max_s)
        Backoff(backoff_initial_s, backoff_max_s)  # validate now, not in a thread
        self._stop = threading.Event()
        self._closed = False
        self._lock = threading.Lock()
        self.link_health: dict[str, LinkHealth] = {}
        self.node_health: dict[str, NodeHealth] = {}
        self._work: dict[str, _NodeWork] = {}
        self.queue_size = int(queue_size)
        self._route: dict[str, dict] = {}
        seen: set[str] = set()
        for spec in self.links:
            lh = LinkHealth(spec)
            self.link_health[spec.name] = lh
            route = {}
            for node_id, node in spec.nodes.items():
                if node not in self.pipelines:
                    raise ValueError(f"link {spec.name!r} names node {node!r}, which has no pipeline")
                if node in seen:
                    raise ValueError(f"node {node!r} is on more than one link")
                seen.add(node)
                self.node_health[node] = NodeHealth(node, lh)
                route[node_id] = node
            self._route[spec.name] = route
        # one queue per worker; each node's share of it is bounded by the node's reader (queued - processed).
        # SimpleQueue (C, unbounded) is several times cheaper per sample than queue.Queue.
        n_workers = max(1, min(int(fusion_threads), len(self.node_health)))
        self._worker_queues = [queue.SimpleQueue() for _ in range(n_workers)]
        self._worker_nodes: list[list[str]] = [[] for _ in range(n_workers)]
        for i, node in enumerate(self.node_health):
            k = i % n_workers
            self._worker_nodes[k].append(node)
            self._work[node] = _NodeWork(node, self.pipelines[node], self.node_health[node], self._worker_queues[k], k)
        # each worker's pipelines run one pass at a time, in its thread or (fuse_in_io) in the I/O thread
        self._worker_locks = [threading.Lock() for _ in range(n_workers)]
        self._worker_live = [set(nodes) for nodes in self._worker_nodes]  # nodes whose stream has not ended
        self.fuse_in_io = (n_workers == 1) if fuse_in_io is None else bool(fuse_in_io)
        self._readers: list[threading.Thread] = []
        self._workers: list[threading.Thread] = []
        self._shared_io = bool(shared_io)
        self._io_lock = threading.Lock()
        self._io_new: list[_Link] = []  # connections handed to the I/O thread, not yet picked up
        self._io_thread: threading.Thread | None = None
        #: per node: (host time, outputs) where the current rate window began, and the last full
        #: window's rate in Hz (``status``)
        self._rate_prev: dict[str, tuple[float, int, float]] = {}
        self._started_at: float | None = None
        self._stopped_at: float | None = None  # when stop() ended the reading (the last rate window ends there)
        self.output_queue_size = int(output_queue_size)
        self.outputs: list[SinkOutput] = []  # made in start(): each output's thread and queue
        self._recorder_out: OutputRunner | None = None
        self.tune_gc = bool(tune_gc)
        self._gc_tuned = False
        #: True when an output reads the fused samples as rows (``NodeOutput``), False when every output
        #: takes the pass's blocks (overrides :meth:`Sink.handle_blocks`) or there is none: the links then
        #: decode into columns and no per-sample object is made (see :mod:`hmcs_daemon.sinks.block`)
        self.rows_wanted = any(type(sink).handle_blocks is Sink.handle_blocks for sink in self.sinks)
        #: the compiled read pass (``hmcs_daemon._pass_accel.read_pass``: read, decode and fuse the ready
        #: links of a pass, :meth:`_io_loop`), used with one fusion worker fused in the I/O thread when no
        #: output reads rows; ``None``: the Python pass (:meth:`_Link.pump`, :meth:`_fuse_item`), the
        #: reference (set before :meth:`start`; the tests compare the two)
        self.read_pass_compiled = _pass_compiled
        #: with the compiled read pass, its passes run in one compiled call (``_pass_accel.serve``: the
        #: sleep, epoll, read_pass, the outputs' hand-over and settle) until a pass needs :meth:`_io_loop`'s
        #: Python part; False: each pass from the Python loop (the reference; the tests compare the two)
        self.serve_compiled = True

    # ------------------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start every output's thread, every worker, then every reader."""
        self._started_at = self._clock()
        if self.tune_gc and not self._gc_tuned:
            _gc_running(True)
            self._gc_tuned = True
        self.outputs = [SinkOutput(sink, replay=self.lossless, queue_size=self.output_queue_size)
                        for sink in self.sinks]
        if self.recorder is not None:
            self._recorder_out = OutputRunner("recorder", lossless=True, close=self.recorder.close,
                                              replay=self.lossless, queue_size=self.output_queue_size)
        for k, nodes in enumerate(self._worker_nodes):
            if not nodes:
                continue
            t = threading.Thread(target=self._worker, args=(k,), name=f"hmcs-fuse-{k}", daemon=True)
            self._workers.append(t)
            t.start()
        if self._shared_io and self.links:
            self._io_thread = threading.Thread(target=self._io_loop, name="hmcs-io", daemon=True)
            self._io_thread.start()
        for spec in self.links:
            t = threading.Thread(target=self._reader, args=(spec,), name=f"hmcs-read-{spec.name}", daemon=True)
            self._readers.append(t)
            t.start()

    @property
    def running(self) -> bool:
        """True while at least one reader is running."""
        return any(t.is_alive() for t in self._readers)

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until every link has ended (replay) or ``timeout`` passed; True when all ended."""
        deadline = None if timeout is None else self._clock() + timeout
        for t in self._readers:
            remaining = None if deadline is None else max(0.0, deadline - self._clock())
            t.join(remaining)
            if t.is_alive():
                return False
        return True

    def stop(self, timeout: float = 10.0) -> None:
        """Stop reading, drain every queue through the sinks, then close sinks and recorder. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._stopped_at = self._clock()
        for t in self._readers:
            t.join(timeout)
        if self._io_thread is not None:
            self._io_thread.join(timeout)
        for w in self._work.values():
            w.queue.put([(w, _STOP)])  # after the readers: every queued sample is processed first
        for t in self._workers:
            t.join(timeout)
        for output in self.outputs:  # each finishes its queue, then closes its sink
            output.close()
        if self._recorder_out is not None:
            self._recorder_out.close()
        if not self.outputs:  # stopped without a start: the sinks were never handed to their threads
            for sink in self.sinks:
                try:
                    sink.close()
                except Exception:
                    log.exception("closing %s failed", sink.name)
        if self._gc_tuned:
            self._gc_tuned = False
            _gc_running(False)

    def __enter__(self) -> "Supervisor":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def failed_outputs(self) -> list[OutputStatus]:
        """The outputs that failed (stopped, with the reason)."""
        return [o for o in self.output_status() if o.failure is not None]

    def output_status(self) -> list[OutputStatus]:
        """One snapshot per output (the recorder included)."""
        out = [o.status() for o in self.outputs]
        r = self._recorder_out
        if r is not None:
            out.append(OutputStatus(r.name, r.kind, r.calls, r.shed, r.failure))
        return out

    # ------------------------------------------------------------------------------ reader
    def _reader(self, spec: LinkSpec) -> None:
        """A link's own thread: set it up, open it, hand it to the shared I/O thread or read it here,
        and reopen it after a loss until the daemon stops (or, without ``reconnect``, until it ends)."""
        lh = self.link_health[spec.name]
        route = self._route[spec.name]
        backoff = Backoff(*self._backoff_args, rng=random.Random(self._rng.random()))
        try:
            transport = self._transport_factory(spec.url, **spec.transport_options)
            # a sample source (lsl://) hands on decoded samples: no frame decoder
            decoder = (None if isinstance(transport, SampleSource)
                       else self._decoder_factory(spec.format, **spec.decoder_options))
            lh.decoder, lh.transport = decoder, transport
        except (ValueError, TransportError) as err:
            lh.state, lh.last_error = "failed", str(err)
            log.error("%s: cannot set up link %s: %s", spec.name, spec.url, err)
            self._end_nodes(spec)
            return
        link = _Link(self, spec, lh, transport, decoder, route, backoff)
        ended = False
        try:
            while not self._stop.is_set() and not ended:
                lh.state = "connecting"
                try:
                    transport.open()
                except (TransportError, DeviceError) as err:  # DeviceError: an I2C chip missing or wrong
                    lh.open_failures += 1
                    if str(err) != lh.last_error:
                        log.warning("%s: cannot open %s: %s", spec.name, spec.url, err)
                    lh.last_error = str(err)
                    lh.state = "down"
                    if not self.reconnect:
                        lh.state = "failed"
                        break
                    self._stop.wait(backoff.next())
                    continue
                lh.connects += 1
                if lh.connects > 1:
                    lh.reconnects += 1
                    log.info("%s: reconnected to %s", spec.name, spec.url)
                lh.state = "up"
                # The decoder is deliberately not reset: a partial frame left from before the break
                # cannot pass the CRC (it is slid over and counted as a resync), and keeping the
                # sequence and clock-unwrap state makes a replay, which sees no reconnects, decode
                # exactly as the live run did.
                link.connected(self._clock())
                fd = transport.fileno() if self._io_thread is not None else None
                if fd is None or fd < 0:
                    ended = self._read_here(link)
                else:
                    ended = self._read_shared(link, fd)
                transport.close()
                if ended or self._stop.is_set():
                    break
                if not self.reconnect:
                    lh.state = "failed"
                    break
                lh.state = "down"
                self._stop.wait(backoff.next())
        except Exception as err:  # a bug in one link must not take the daemon down silently
            lh.state, lh.last_error = "failed", repr(err)
            log.exception("%s: reader failed", spec.name)
        finally:
            transport.close()
            if lh.state != "failed":
                lh.state = "done" if ended else "stopped" if self._stop.is_set() else lh.state
            if not self.reconnect or ended:
                self._end_nodes(spec)

    def _read_here(self, link: "_Link") -> bool:
        """Read one connection in the link's own thread; True at end of data, False when it broke."""
        timeout = self.read_timeout_s
        while not self._stop.is_set():
            result = link.pump(timeout)
            if result is not None:
                return result
            if link.watchdog_expired(self._clock()):
                return False
        return False

    def _read_shared(self, link: "_Link", fd: int) -> bool:
        """Hand one connection to the I/O thread and wait until it broke or ended (or the daemon stops);
        returns True at end of data. The transport is not touched by the I/O thread afterwards."""
        link.fd = fd
        link.done.clear()
        with self._io_lock:
            self._io_new.append(link)
        io = self._io_thread
        # a look every 2 s at whether the I/O thread still runs: each of these threads wakes for it
        while not link.done.wait(2.0):
            if io is None or not io.is_alive():  # the I/O thread failed: read here instead
                with self._io_lock:
                    if link in self._io_new:
                        self._io_new.remove(link)
                if not link.done.is_set():
                    return self._read_here(link)
        return link.ended

    def _io_loop(self) -> None:
        """The shared I/O thread: wait on every handed-over descriptor at once, read what is ready
        (the same :meth:`_Link.pump` a link's own thread calls), and give a connection back to its
        link's thread when it breaks, ends or falls silent. Closing a transport (pyserial's socket
        ``close()`` sleeps 0.3 s) is always left to the link's own thread."""
        import select
        import selectors

        # Linux: epoll itself (the selectors module's wrapper costs Python calls per pass and per ready
        # descriptor); elsewhere the selectors module
        ep = select.epoll() if hasattr(select, "epoll") else None
        sel = selectors.DefaultSelector() if ep is None else ep
        conns: dict[int, _Link] = {}
        next_pass = 0.0  # monotonic time of the next pass over the ready links (see read_pass_s)
        next_watch = 0.0  # ... and of the next look at every link's watchdog
        pending: dict[int, list] = {}  # worker -> (work, samples) pairs of this pass: one item per worker
        ended: list[tuple[_Link, bool]] = []  # links that broke or ended in this pass
        # the compiled pass (one worker, fused here, blocks for every output): it reads, decodes and fuses
        # the links whose transport it can read itself and hands the rest back in `slow`
        fast = self.read_pass_compiled
        serve = None
        if not (fast is not None and ep is not None and self.fuse_in_io and len(self._worker_queues) == 1
                and not self.rows_wanted):
            fast = None
        if fast is not None:
            import numpy as np

            from hmcs_daemon.clock import ClockMapper
            from hmcs_daemon.sinks.block import NodeBlock

            read_pass, settle = fast.read_pass, fast.settle
            # the passes themselves compiled (the sleep, epoll, read_pass, the outputs, settle) while no
            # pass needs this loop; None: each pass from this loop (the tests compare the two)
            serve = getattr(fast, "serve", None) if self.serve_compiled else None
            lock0, live0 = self._worker_locks[0], self._worker_live[0]
            blocks: list = []  # the pass's blocks, for every output
            done: list = []  # (node health, frames, block or None) of the pass, settled after the outputs
            slow: list[_Link] = []  # ready links the compiled pass left to pump()
            # the read's own time stands for the clock's (the watchdog) when the clock is time.monotonic
            extra = (None if self._clock is time.monotonic else self._clock, FrameRows, ClockMapper, np.empty,
                     NodeBlock)

        def release(link: _Link, result: bool) -> None:
            try:
                sel.unregister(link.fd)  # the same call on both
            except (KeyError, ValueError, OSError):
                pass
            conns.pop(link.fd, None)
            link.pending = None
            link.fast = None
            link.ended = result
            link.done.set()

        def end_pass() -> None:
            # the pass's samples go to the workers before any link of it is handed back: its thread
            # then queues the node's end marker, which must come after them
            try:
                if pending:
                    self._flush_pass(pending)
            finally:
                for link, result in ended:
                    release(link, result)
                ended.clear()

        try:
            while not self._stop.is_set():
                if self._io_new:
                    with self._io_lock:
                        new, self._io_new = self._io_new, []
                    for link in new:
                        try:
                            if ep is not None:
                                ep.register(link.fd, select.EPOLLIN)
                            else:
                                sel.register(link.fd, selectors.EVENT_READ, link)
                            conns[link.fd] = link
                            link.pending = pending
                            link.fast = link.fast_read() if fast is not None else None
                        except (KeyError, ValueError, OSError) as err:  # closed meanwhile: reopened
                            link.lh.last_error = str(err)
                            link.done.set()
                if not conns:
                    self._stop.wait(0.01)
                    continue
                if serve is not None:
                    # the passes, in one call until one leaves work to this loop (a link to pump, a chunk
                    # in `pending`), the watchdog's look is due, or stop or a new link shows
                    watch = next_watch if self.watchdog_s and self.reconnect else math.inf
                    next_pass = serve(self, ep.fileno(), conns, live0, lock0, done, slow, pending, settle,
                                      next_pass, watch, *extra)
                    ready, slow = slow, []
                else:
                    wait = next_pass - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)  # at most read_pass_s: cheaper than an Event's wait, and stop is seen next
                    events = (ep.poll(self.read_timeout_s, len(conns)) if ep is not None
                              else sel.select(self.read_timeout_s))
                    next_pass = time.monotonic() + self.read_pass_s
                    if fast is not None:
                        with lock0:
                            try:
                                read_pass(self, events, conns, live0, blocks, done, slow, *extra)
                                if blocks:  # every output gets the pass's blocks in one call, as _fuse_item
                                    for output in self.outputs:
                                        output.handle_blocks(blocks)
                                settle(done, self._clock() if self.measure_latency and blocks else None)
                            finally:
                                if blocks:
                                    blocks = []  # a new list: the outputs may keep the one they were handed
                                done.clear()
                        ready, slow = slow, []
                    elif ep is not None:
                        ready = [conns.get(fd) for fd, _ in events]
                    else:
                        ready = [key.data for key, _ in events]
                for link in ready:
                    if link is None:  # handed back in this pass already
                        continue
                    result = link.pump(0.0)
                    if result is not None:
                        ended.append((link, result))
                        conns.pop(link.fd, None)  # handed back at the end of the pass
                if self.watchdog_s and self.reconnect and next_pass >= next_watch:
                    # every link's silence, ten times a second (not every pass: that costs per link)
                    next_watch = next_pass + WATCH_EVERY_S
                    now = self._clock()
                    for link in list(conns.values()):
                        if link.watchdog_expired(now):
                            ended.append((link, False))
                            conns.pop(link.fd, None)
                end_pass()
        except Exception:  # the link threads notice and read their links themselves
            log.exception("the shared I/O thread failed; links are read by their own threads")
        finally:
            try:
                end_pass()
            finally:
                for link in list(conns.values()):
                    release(link, False)
                with self._io_lock:
                    for link in self._io_new:
                        link.done.set()
                    self._io_new = []
                sel.close()

    def _flush_pass(self, pending: dict[int, list]) -> None:
        """Hand a read pass's samples to the workers: one queue item per worker (one wake-up per pass),
        or, with ``fuse_in_io``, fuse them here (the shared I/O thread: no hand-over, no wake-up)."""
        if self.fuse_in_io:
            items_of = list(pending.items())
            pending.clear()  # before fusing: a failure must not hand the same samples on twice
            for k, items in items_of:
                with self._worker_locks[k]:
                    self._fuse_item(items, self._worker_live[k])
            return
        queues = self._worker_queues
        for k, items in pending.items():
            queues[k].put(items)
        pending.clear()

    def _route_samples(self, samples: list[Sample], route: dict, accept_any, lh: LinkHealth,
                       pending: dict[int, list] | None = None) -> None:
        """Hand one chunk's samples to their nodes' workers, one ``(work, samples)`` pair per node: into
        ``pending`` (the shared I/O thread's pass buffer, handed on once per pass) or, without one, to
        the worker's queue at once."""
        by_node: dict[str, list[Sample]] = {}
        for s in samples:
            name = accept_any if accept_any is not None else route.get(s.node_id)
            if name is None:
                if lh.foreign == 0:
                    log.warning("%s: frames from node id %d, which no configured node has", lh.spec.name, s.node_id)
                lh.foreign += 1
                continue
            batch = by_node.get(name)
            if batch is None:
                by_node[name] = [s]
            else:
                batch.append(s)
        for name, batch in by_node.items():
            self._route_batch(name, batch, lh, pending)

    def _route_batch(self, name: str, batch, lh: LinkHealth, pending: dict[int, list] | None) -> None:
        """Hand one node's samples of a chunk (a list of samples, or the decoded frames as columns) to its
        worker, within the node's queue bound (see :meth:`_route_samples`)."""
        w = self._work[name]
        nh = w.nh
        room = self.queue_size - (nh.queued - nh.processed)
        if room < len(batch):
            if self.lossless:
                if pending:  # what this pass holds must reach the worker before waiting for it
                    self._flush_pass(pending)
                while nh.queued - nh.processed > self.queue_size - len(batch) and nh.queued > nh.processed \
                        and not self._stop.is_set():
                    time.sleep(0.001)
            else:
                lost = len(batch) - max(0, room)
                batch = batch[:max(0, room)]
                first = nh.drops == 0
                nh.drops += lost
                if first or nh.drops // 1000 != (nh.drops - lost) // 1000:
                    log.warning("%s: fusion is behind, %d samples dropped so far", name, nh.drops)
                if not batch:
                    return
        nh.queued += len(batch)
        if pending is None:
            w.queue.put([(w, batch)])
        else:
            items = pending.get(w.worker)
            if items is None:
                pending[w.worker] = [(w, batch)]
            else:
                items.append((w, batch))

    def _end_nodes(self, spec: LinkSpec) -> None:
        for name in self._route[spec.name].values():
            w = self._work[name]
            w.queue.put([(w, _STOP)])

    # ------------------------------------------------------------------------------ worker
    def _worker(self, k: int) -> None:
        q = self._worker_queues[k]
        lock = self._worker_locks[k]
        live = self._worker_live[k]  # nodes whose stream has not ended
        while live:
            item = q.get()
            with lock:
                self._fuse_item(item, live)

    def _fuse_item(self, item: list, live: set) -> None:
        """One queue item (a read pass's ``(work, samples)`` pairs) through the pipelines and on to
        every output in one call (one queue operation, not one per row); ``live``: the nodes whose
        stream has not ended (an end marker takes its node out). Where an output reads rows
        (:attr:`rows_wanted`) the rows are made one by one (cheaper than blocks whose rows are built
        afterwards) and handed over as rows, else each node's samples become one block."""
        rows = self.rows_wanted
        made: list = []  # the pass's rows, or its blocks
        done = []  # (work, samples, its part of `made` from, to)
        for w, batch in item:
            if batch is _STOP:
                live.discard(w.name)
                continue
            if w.name not in live:  # queued behind the node's end marker: cannot happen, but never fuse late
                continue
            start = len(made)
            if rows:
                w.pipe.process_batch(batch, made, self._link_counters(w.nh), w.failed)
            else:
                block = w.pipe.process_block(batch, self._link_counters(w.nh), w.failed)
                if block is not None:
                    made.append(block)
            done.append((w, batch, start, len(made)))
        if made:
            for output in self.outputs:
                if rows:
                    output.handle_rows(made)
                else:
                    output.handle_blocks(made)
        now = self._clock() if self.measure_latency and made else None
        for w, batch, a, b in done:
            nh = w.nh
            if b > a:
                if rows:
                    nh.outputs += b - a
                    nh.last_counters = made[b - 1].counters
                    if now is not None:
                        nh.latencies.extend([now - o.t_arrival for o in made[a:b]])
                else:
                    block = made[a]
                    n = block.n
                    nh.outputs += n
                    nh.last_block = block
                    if now is not None:
                        fr = block.frames
                        if fr is not None:  # one chunk: one arrival time
                            nh.latencies.extend([now - fr.t_host] * n)
                        else:
                            nh.latencies.extend([now - t for t in block.t_arrival])
            # counted once the samples are through, so the reader's bound covers the ones in hand too
            nh.processed += batch.n if type(batch) is FrameRows else len(batch)

    @staticmethod
    def _link_counters(nh: NodeHealth) -> dict:
        """The link's health, as it goes with the node's own counters to the sinks (Rerun plots them)."""
        lh = nh.link
        link = {"drops": nh.drops, "reconnects": lh.reconnects, "watchdog_trips": lh.watchdog_trips}
        dec = lh.decoder
        if dec is not None:
            ds = dec.stats
            link["crc_errors"] = ds.crc_errors
            link["resyncs"] = ds.resyncs
        return link

    # ------------------------------------------------------------------------------ status
    def status(self) -> list[NodeStatus]:
        """One snapshot per node. The rate is the node's outputs per second over the window since the
        previous snapshot (the first since :meth:`start`), a window that ends where :meth:`stop` ended the
        reading (the time spent closing the outputs is not the node's); a window shorter than
        :data:`RATE_WINDOW_MIN_S` (a snapshot right after another, as the one at exit) keeps the last
        full window's rate instead of a figure from a few frames."""
        now = self._clock()
        if self._stopped_at is not None and self._stopped_at < now:
            now = self._stopped_at
        start = self._started_at if self._started_at is not None else now
        out = []
        for name, nh in self.node_health.items():
            lh = nh.link
            prev_t, prev_n, rate = self._rate_prev.get(name, (start, 0, 0.0))
            if now - prev_t >= RATE_WINDOW_MIN_S:
                rate = (nh.outputs - prev_n) / (now - prev_t)
                self._rate_prev[name] = (now, nh.outputs, rate)
            lat = sorted(nh.latencies)  # sorted once for both figures (up to 2000 values per node)
            med = _median_sorted(lat) * 1e3 if lat else float("nan")
            p99 = _percentile_sorted(lat, 99) * 1e3 if lat else float("nan")
            ds = lh.decoder_stats
            out.append(NodeStatus(
                name=name, state=lh.state, rate_hz=rate, outputs=nh.outputs, drops=nh.drops,
                lost=int(nh.last_counters.get("lost", 0)), crc_errors=int(ds.get("crc_errors", 0)),
                resyncs=int(ds.get("resyncs", 0)), reconnects=lh.reconnects,
                errors=nh.pipeline_errors + lh.foreign + int(ds.get("bad_frames", 0)) + int(ds.get("overflow", 0)),
                latency_ms_median=med, latency_ms_p99=p99, last_error=lh.last_error if lh.state != "up" else "",
                stale=int(nh.last_counters.get("stale", 0)),
            ))
        return out


def percentile(values: Sequence[float], p: float) -> float:
    """The ``p``-th percentile (0..100) by linear interpolation between order statistics."""
    if not values:
        raise ValueError("percentile of no values")
    if not 0 <= p <= 100:
        raise ValueError(f"percentile must be in 0..100, got {p!r}")
    return _percentile_sorted(sorted(values), p)


def _percentile_sorted(xs: Sequence[float], p: float) -> float:
    """:func:`percentile` of values already sorted."""
    k = (len(xs) - 1) * p / 100.0
    lo = int(k)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def _median_sorted(xs: Sequence[float]) -> float:
    """The median of values already sorted (``statistics.median``'s value)."""
    n = len(xs)
    i = n // 2
    return xs[i] if n % 2 else (xs[i - 1] + xs[i]) / 2


def _takes(fmt: str, option: str) -> bool:
    """True when the decoder of format ``fmt`` takes keyword ``option``."""
    import inspect

    from drivers.formats import decoder_class

    return option in inspect.signature(decoder_class(fmt)).parameters


def decoder_options(fmt: str, node) -> dict:
    """Decoder keyword arguments for configured node ``node`` (a :class:`hmcs_daemon.config.NodeConfig`):
    its magnetometer axis remap and full-scale ranges, each only where the format's decoder takes it
    (the HMCS frame carries its own ranges)."""
    import inspect

    from drivers.formats import decoder_class

    wanted = {"mag_remap": node.axis_remap, "gyro_dps": node.ranges.gyro_dps, "accel_g": node.ranges.accel_g,
              "mag_gain": node.ranges.mag_gain}
    params = inspect.signature(decoder_class(fmt)).parameters
    return {k: v for k, v in wanted.items() if k in params and v is not None}


#: decoder option -> the config key it comes from (for messages)
_OPTION_KEYS = {"mag_remap": "axis_remap", "gyro_dps": "ranges.gyro_dps", "accel_g": "ranges.accel_g",
                "mag_gain": "ranges.mag_gain"}


def links_from_config(cfg, urls: dict[str, str] | None = None) -> list[LinkSpec]:
    """One :class:`LinkSpec` per distinct transport of ``cfg`` (a :class:`hmcs_daemon.config.Config`).

    Nodes that share a transport share one decoder. Where the format names the node in every frame
    (the HMCS frame), each node keeps its own magnetometer ``axis_remap``; any other decoder option
    (ranges where the format does not carry them, the remap of other formats) must be the same for
    all of them.

    :param urls: node name -> transport URL overriding the configured one (the pty path of a
        simulated node, or ``replay:`` URLs of recorded dumps).
    :raises hmcs_daemon.errors.ConfigError: naming the nodes and the key when nodes on one link differ
        in a decoder option.
    """
    from hmcs_daemon.errors import ConfigError

    urls = urls or {}
    index = {n.name: i for i, n in enumerate(cfg.nodes)}
    groups: dict[str, list] = {}
    for node in cfg.nodes:
        groups.setdefault(urls.get(node.name, node.transport), []).append(node)
    links = []
    for url, nodes in groups.items():
        first = nodes[0]
        options = decoder_options(first.format, first)
        if len(nodes) > 1 and _takes(first.format, "node_mag_remaps") and len({n.axis_remap for n in nodes}) > 1:
            # the format names the node in every frame: each node keeps its own magnetometer remap
            options.pop("mag_remap", None)
            options["node_mag_remaps"] = {n.node_id: n.axis_remap for n in nodes}
        for n in nodes[1:]:
            theirs = decoder_options(n.format, n)
            if "node_mag_remaps" in options:
                theirs.pop("mag_remap", None)
            for key in sorted((set(options) | set(theirs)) - {"node_mag_remaps"}):
                if options.get(key) != theirs.get(key):
                    name = _OPTION_KEYS.get(key, key)
                    raise ConfigError(
                        f"{cfg.path or '<config>'}: nodes[{index[n.name]}].{name}: {theirs.get(key)!r} differs from "
                        f"nodes[{index[first.name]}].{name} ({options.get(key)!r}), but both nodes share transport "
                        f"{url!r} and so one {first.format} decoder: give every node on it the same {name}")
        if len(nodes) == 1:
            route = {first.node_id: first.name}
            name = first.name
        else:
            route = {n.node_id: n.name for n in nodes}
            name = "+".join(n.name for n in nodes)
        links.append(LinkSpec(name=name, url=url, format=first.format, nodes=route, decoder_options=options,
                              transport_options=transport_options(url, first)))
    return links


def transport_options(url: str, node) -> dict:
    """Transport keyword arguments for configured node ``node``: an I2C node's chips are set up with
    its ``ranges`` and ``node_id`` (options written in the URL itself win)."""
    from drivers.transports import scheme_of

    scheme = scheme_of(url)
    if scheme == "lsl":  # the samples get the node's id, so the link routes them to it
        return {"node_id": node.node_id} if node.node_id is not None else {}
    if scheme != "i2c":
        return {}
    from urllib.parse import parse_qsl

    in_url = {k for k, _ in parse_qsl(url.partition("?")[2])}
    opts = {"gyro_dps": node.ranges.gyro_dps, "accel_g": node.ranges.accel_g, "mag_gain": node.ranges.mag_gain,
            "node_id": node.node_id}
    return {k: v for k, v in opts.items() if v is not None and k not in in_url}
