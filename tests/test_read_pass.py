"""The shared I/O thread's compiled pass (``hmcs_daemon._pass_accel.read_pass``: read, decode and fuse
the ready links) against the Python pass it stands for (``_Link.pump``, ``Supervisor._fuse_item``):
every frame arrives, the blocks are the Python pipeline's value for value, and what it does not take
(an end of data, frames of a node id nobody has, a link carrying several nodes) goes the Python way."""

from __future__ import annotations

import os
import random
import select
import threading
import time

import numpy as np
import pytest

from drivers.formats import node_frame
from drivers.formats.node_frame import encode_imu_frame
from hmcs_daemon import supervisor as supervisor_mod
from hmcs_daemon.fusion import base
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.sinks.base import Sink
from hmcs_daemon.supervisor import LinkSpec, Supervisor, _Link
from tests.test_supervisor_shared_io import PipeTransport
from tests.waiting import wait_for

pytestmark = pytest.mark.skipif(supervisor_mod._pass_compiled is None or not node_frame.compiled(),
                                reason="the compiled read pass or node-frame decoder is not built")


class RawPipeTransport(PipeTransport):
    """A pipe the compiled pass reads itself (``raw_read``), as it reads a serial device. Hanging up
    (the test's thread) and closing (the link's thread) take a lock: both close the write end."""

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()

    def open(self) -> None:
        with self._lock:
            super().open()
            os.set_blocking(self._r, False)

    def hang_up(self) -> None:
        with self._lock:
            super().hang_up()

    def close(self) -> None:
        with self._lock:
            super().close()

    def raw_read(self):
        return None if self._r is None else (self._r, 65536)


class BlockSink(Sink):
    """Keeps every list of blocks it is handed, as handed (takes blocks: the links decode into columns).
    It queues itself (``queued``): called in the I/O thread, as the Rerun sink is, and it keeps the
    lists themselves, as the default Sink.handle_blocks's queued rows do, so a list the supervisor
    reused would show."""

    queued = True

    def __init__(self) -> None:
        self.lists: list[list] = []

    @property
    def blocks(self) -> list:
        return [b for got in self.lists for b in got]

    def handle(self, out) -> None:  # pragma: no cover - blocks only
        raise AssertionError("rows were asked for")

    def handle_blocks(self, blocks) -> None:
        self.lists.append(blocks)


def _frame(node_id: int, k: int, rng: random.Random) -> bytes:
    return encode_imu_frame(node_id, k & 0xFFFF, (1_000_000 + k * 10_000) & 0xFFFFFFFF,
                            (rng.randint(-900, 900), rng.randint(-900, 900), 16000 + rng.randint(-900, 900)),
                            rng.randint(-2000, 2000), tuple(rng.randint(-300, 300) for _ in range(3)),
                            tuple(rng.randint(-300, 300) for _ in range(3)), 1, 0)


FRAME = len(_frame(1, 0, random.Random(0)))  # bytes of one frame


def _supervisor(transports: dict, nodes: dict, compiled: bool, **kw):
    """``nodes``: url -> {node id: name}; AHF pipelines (the compiled chunk's case)."""
    specs, pipes = [], {}
    for url, route in nodes.items():
        specs.append(LinkSpec(name="+".join(route.values()), url=url, format="hmcs", nodes=route))
        for name in route.values():
            pipes[name] = NodePipeline(name, base.create("ahf", sample_rate=100.0))
    sink = BlockSink()
    sup = Supervisor(specs, pipes, [sink], transport_factory=lambda url: transports[url], watchdog_s=0,
                     rng=random.Random(0), backoff_initial_s=0.01, backoff_max_s=0.05, **kw)
    if not compiled:
        sup.read_pass_compiled = None
    return sup, sink


class _CountingPumps:
    """Counts _Link.pump calls per link name while installed (and route_frames calls, ``routed``: the
    chunks the compiled pass handed to the pass buffer instead of fusing them itself)."""

    def __init__(self, monkeypatch) -> None:
        self.calls: dict[str, int] = {}
        self.routed: dict[str, int] = {}
        pump, route_frames = _Link.pump, _Link.route_frames

        def counting(link, timeout):
            self.calls[link.spec.name] = self.calls.get(link.spec.name, 0) + 1
            return pump(link, timeout)

        def counting_routes(link, frames):
            self.routed[link.spec.name] = self.routed.get(link.spec.name, 0) + 1
            return route_frames(link, frames)

        monkeypatch.setattr(_Link, "pump", counting)
        monkeypatch.setattr(_Link, "route_frames", counting_routes)


def _write_in_bursts(transports: dict, streams: dict, rng: random.Random) -> None:
    """Each url's bytes in chunks of 1-4 frames, cut at random byte offsets now and then (a frame split
    across two reads), the links interleaved."""
    pos = {url: 0 for url in streams}
    while any(pos[u] < len(streams[u]) for u in streams):
        for url, data in streams.items():
            if pos[url] >= len(data) or rng.random() < 0.3:
                continue
            step = FRAME * rng.randint(1, 4) + (rng.randint(-20, 20) if rng.random() < 0.2 else 0)
            transports[url].write(data[pos[url]:pos[url] + step])
            pos[url] += step
        time.sleep(0.002)


@pytest.mark.parametrize("compiled", [True, False])
def test_the_compiled_pass_fuses_what_the_python_pipeline_fuses(monkeypatch, compiled):
    """Three links read and fused by the compiled pass (no pump call for them; the Python pass when
    off): every frame once, in order, and each block is what the Python pipeline (frames_compiled off)
    makes of the same frames, to the bit."""
    rng = random.Random(5)
    urls = [f"/dev/raw{i}" for i in range(3)]
    transports = {u: RawPipeTransport() for u in urls}
    sup, sink = _supervisor(transports, {u: {i + 1: f"n{i}"} for i, u in enumerate(urls)}, compiled)
    pumps = _CountingPumps(monkeypatch)
    n = 400
    streams = {u: b"".join(_frame(i + 1, k, rng) for k in range(n)) for i, u in enumerate(urls)}
    sup.start()
    try:
        for t in transports.values():
            assert t.opened.wait(5)
        _write_in_bursts(transports, streams, rng)
        assert wait_for(lambda: sum(b.n for b in sink.blocks) == 3 * n)
    finally:
        sup.stop()
    if compiled:
        assert pumps.calls == {}, "the compiled pass did not take the links"
        assert pumps.routed == {}, "the compiled pass left chunks of a one-node link to route_frames"
    else:
        assert set(pumps.calls) == {"n0", "n1", "n2"}
    for i in range(3):
        name = f"n{i}"
        blocks = [b for b in sink.blocks if b.node == name]
        nh = sup.node_health[name]
        assert nh.outputs == nh.processed == nh.queued == n and nh.drops == 0
        assert sup.link_health[name].bytes_in == len(streams[urls[i]])
        assert len(nh.latencies) == n and min(nh.latencies) >= 0.0
        seqs = [s for b in blocks for s in b.frames.seq]
        assert seqs == list(range(n))
        ref = NodePipeline(name, base.create("ahf", sample_rate=100.0))
        ref.frames_compiled = None  # the Python loop and filter call: the reference
        for b in blocks:
            r = ref.process_block(b.frames, dict(b.link))
            np.testing.assert_array_equal(r.states, b.states)
            np.testing.assert_array_equal(r.q_sensor, b.q_sensor)
            assert r.t_mapped == b.t_mapped
            assert r.counters == b.counters
            assert r.t_arrival == b.t_arrival
        assert ref.counters == sup.pipelines[name].counters
        assert dict(blocks[-1].link) == {"drops": 0, "reconnects": 0, "watchdog_trips": 0, "crc_errors": 0,
                                         "resyncs": 0}


def test_the_compiled_pass_leaves_foreign_ids_shared_links_and_ends_to_python(monkeypatch):
    """A link carrying two nodes (their frames mixed in a chunk) and frames of an unknown node id go
    through route_frames into the pass buffer; a hung-up link is pumped, counted as lost and reopened.
    Nothing is lost or fused twice."""
    rng = random.Random(9)
    transports = {"/dev/shared": RawPipeTransport(), "/dev/single": RawPipeTransport()}
    sup, sink = _supervisor(transports, {"/dev/shared": {1: "a", 2: "b"}, "/dev/single": {3: "c"}}, True)
    pumps = _CountingPumps(monkeypatch)
    sup.start()
    try:
        for t in transports.values():
            assert t.opened.wait(5)
        n = 120
        shared = b"".join(_frame(1, k, rng) + _frame(2, k, rng) for k in range(n))
        single = b"".join(_frame(3, k, rng) for k in range(n))
        foreign = b"".join(_frame(9, k, rng) for k in range(5))  # node id 9: nobody's
        _write_in_bursts(transports, {"/dev/shared": shared, "/dev/single": single[:FRAME * 60] + foreign
                                      + single[FRAME * 60:]}, rng)
        assert wait_for(lambda: sum(b.n for b in sink.blocks) == 3 * n)
        assert sup.link_health["c"].foreign == 5
        for name in "abc":
            assert [o.sample.seq for b in sink.blocks if b.node == name for o in b.rows()] == list(range(n)), name
        assert pumps.calls == {}  # every read was the compiled pass's
        transports["/dev/single"].hang_up()
        assert wait_for(lambda: sup.link_health["c"].reconnects >= 1)
        assert pumps.calls.get("c", 0) >= 1  # the end went to pump(), which reported the lost link
        assert sup.link_health["c"].link_losses >= 1
        assert transports["/dev/single"].opened.wait(5)
        transports["/dev/single"].write(b"".join(_frame(3, k, rng) for k in range(n, n + 10)))
        assert wait_for(lambda: sum(b.n for b in sink.blocks if b.node == "c") == n + 10)
    finally:
        sup.stop()
    assert [o.sample.seq for b in sink.blocks if b.node == "c" for o in b.rows()] == list(range(n + 10))
    for name in "abc":
        nh = sup.node_health[name]
        assert nh.drops == 0 and nh.outputs == nh.processed == nh.queued


def test_a_saved_rrd_holds_every_row_of_the_compiled_pass(monkeypatch, tmp_path):
    """Two links through the compiled pass into the Rerun sink saving a file: the file holds every
    node's orientation of every frame, the values the blocks carried (the sink keeps the lists it is
    handed: nothing of a pass may be reused for the next)."""
    from hmcs_daemon.sinks.rerun import RerunSink
    from tests.rrd_reader import read_rrd

    rng = random.Random(3)
    urls = ["/dev/rr0", "/dev/rr1"]
    transports = {u: RawPipeTransport() for u in urls}
    path = tmp_path / "pass.rrd"
    specs, pipes = [], {}
    for i, u in enumerate(urls):
        specs.append(LinkSpec(name=f"n{i}", url=u, format="hmcs", nodes={i + 1: f"n{i}"}))
        pipes[f"n{i}"] = NodePipeline(f"n{i}", base.create("ahf", sample_rate=100.0))
    sink = RerunSink(save=path, nodes=list(pipes))
    sup = Supervisor(specs, pipes, [sink], transport_factory=lambda url: transports[url], watchdog_s=0,
                     rng=random.Random(0))
    assert not sup.rows_wanted and sup.read_pass_compiled is not None
    pumps = _CountingPumps(monkeypatch)
    n = 300
    streams = {u: b"".join(_frame(i + 1, k, rng) for k in range(n)) for i, u in enumerate(urls)}
    sup.start()
    try:
        for t in transports.values():
            assert t.opened.wait(5)
        _write_in_bursts(transports, streams, rng)
        assert wait_for(lambda: all(nh.outputs == n for nh in sup.node_health.values()))
        q_last = {name: nh.last_block.q_sensor[-1].copy() for name, nh in sup.node_health.items()}
    finally:
        sup.stop()
    assert pumps.calls == {}
    assert sink.dropped == 0
    got = read_rrd(path).orientations()
    for name in pipes:
        t, q = got[name]
        assert len(t) == n, name
        np.testing.assert_allclose(q[-1], q_last[name], atol=1e-6)


@pytest.mark.parametrize("serve", [True, False])
def test_the_compiled_passes_fuse_row_for_row_what_the_per_pass_loop_fuses(monkeypatch, serve):
    """One recording (three links, the same bursts) read by the compiled passes in one call
    (``_pass_accel.serve``) and by the Python loop calling ``read_pass`` once a pass: the same rows,
    value for value (the filter's states, orientations, counters, sequence numbers; where the passes
    cut the chunks and the arrival times differ from run to run), the same node and link counters, and
    the watchdog (on here) still looks at every link."""
    rng = random.Random(11)
    n = 500
    urls = [f"/dev/rs{i}" for i in range(3)]
    streams = {u: b"".join(_frame(i + 1, k, rng) for k in range(n)) for i, u in enumerate(urls)}
    got = {}
    for mode in (serve, not serve):
        transports = {u: RawPipeTransport() for u in urls}
        sup, sink = _supervisor(transports, {u: {i + 1: f"n{i}"} for i, u in enumerate(urls)}, True)
        sup.watchdog_s = 5.0  # on (the passes return to the loop for its look ten times a second), never tripped
        sup.serve_compiled = mode
        pumps = _CountingPumps(monkeypatch)
        looks = []
        expired = _Link.watchdog_expired

        def counting_looks(link, now, expired=expired, looks=looks):
            looks.append(now)
            return expired(link, now)

        monkeypatch.setattr(_Link, "watchdog_expired", counting_looks)
        sup.start()
        try:
            for t in transports.values():
                assert t.opened.wait(5)
            _write_in_bursts(transports, streams, random.Random(2))
            assert wait_for(lambda sink=sink: sum(b.n for b in sink.blocks) == 3 * n)
            time.sleep(0.35)  # the watchdog looks at least twice more
        finally:
            sup.stop()
        assert pumps.calls == {} and pumps.routed == {}
        assert len(looks) >= 6, "the watchdog did not look at the links"
        rows = {}
        for i in range(3):
            name = f"n{i}"
            blocks = [b for b in sink.blocks if b.node == name]
            rows[name] = (np.concatenate([b.states for b in blocks]), np.concatenate([b.q_sensor for b in blocks]),
                          [c for b in blocks for c in b.counters], [s for b in blocks for s in b.frames.seq])
            nh = sup.node_health[name]
            assert nh.outputs == nh.processed == nh.queued == n and nh.drops == 0
            assert len(nh.latencies) == n and min(nh.latencies) >= 0.0
            assert sup.link_health[name].bytes_in == len(streams[urls[i]])
            assert sup.link_health[name].watchdog_trips == 0
            rows[name] += (dict(blocks[-1].link), sup.pipelines[name].counters)
        got[mode] = rows
    for name in got[True]:
        a, b = got[True][name], got[False][name]
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert a[2:] == b[2:]
        assert a[3] == list(range(n))


class _FakeSupervisor:
    """What ``_pass_accel.serve`` reads of a supervisor, with no link known (every event is of a
    descriptor no connection has, as one handed back in the pass)."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._io_new: list = []
        self.read_pass_s = 0.002
        self.read_timeout_s = 0.05
        self.outputs: list = []
        self.measure_latency = True
        self._clock = time.monotonic
        self.queue_size = 100
        self._work: dict = {}


def _serve(sup, ep, conns, lock, done, pending, settle, next_watch=float("inf")):
    from drivers.formats.frames import FrameRows
    from hmcs_daemon.clock import ClockMapper
    from hmcs_daemon.sinks.block import NodeBlock

    return supervisor_mod._pass_compiled.serve(sup, ep.fileno(), conns, set(), lock, done, [], pending, settle,
                                               0.0, next_watch, None, FrameRows, ClockMapper, np.empty, NodeBlock)


def test_serve_returns_for_stop_new_links_pending_chunks_and_the_watchdog():
    """The compiled passes give the loop back its turn: before a pass (not the first) when stop is set or
    a link waits to be registered, after a pass that left a chunk in ``pending`` or when the watchdog's
    look is due; the value returned is the next pass's time (read_pass_s after the pass's poll)."""
    r, w = os.pipe()
    ep = select.epoll()
    ep.register(r, select.EPOLLIN)
    os.write(w, b"x")  # always ready: the passes do not wait for the read timeout
    lock = threading.Lock()
    calls = []

    def settle(done, now):
        calls.append(now)
        assert lock.locked()

    try:
        conns = {-1: None}  # not empty, and no link of the ready descriptor
        for make_it_return in ("stop", "io_new", "pending", "watchdog"):
            sup = _FakeSupervisor()
            pending: dict = {}
            next_watch = float("inf")
            if make_it_return == "stop":
                sup._stop.set()
            elif make_it_return == "io_new":
                sup._io_new.append(object())
            elif make_it_return == "pending":
                pending[0] = [("work", "samples")]
            else:
                next_watch = time.monotonic() + 0.02
            calls.clear()
            t0 = time.monotonic()
            nxt = _serve(sup, ep, conns, lock, [], pending, settle, next_watch)
            t1 = time.monotonic()
            assert t0 + sup.read_pass_s <= nxt <= t1 + sup.read_pass_s, make_it_return
            if make_it_return == "watchdog":
                assert nxt >= next_watch and len(calls) >= 2  # passes until the look is due
            else:
                assert len(calls) == 1, make_it_return  # the first pass, then back
            assert calls == [None] * len(calls)  # no block: no latency clock read
            assert not lock.locked()
    finally:
        ep.close()
        os.close(r)
        os.close(w)


def test_serve_says_what_is_wrong_with_the_supervisors_queue_size():
    """The pass reads ``sup.queue_size`` as a C integer: anything but an int is a ``TypeError`` that
    names it, a missing one the ``AttributeError`` of the lookup, and the worker's lock is released."""
    r, w = os.pipe()
    ep = select.epoll()
    ep.register(r, select.EPOLLIN)
    os.write(w, b"x")
    lock = threading.Lock()
    try:
        for bad, error, match in (("100", TypeError, "sup.queue_size is not an int"),
                                  (None, AttributeError, "queue_size")):
            sup = _FakeSupervisor()
            if bad is None:
                del sup.queue_size
            else:
                sup.queue_size = bad
            with pytest.raises(error, match=match):
                _serve(sup, ep, {-1: None}, lock, [], {}, lambda done, now: None)
            assert not lock.locked()
    finally:
        ep.close()
        os.close(r)
        os.close(w)


def test_serve_releases_the_lock_and_clears_the_pass_on_an_error():
    """An exception in a pass (here its settle) comes out of serve with the worker's lock released and the
    pass's ``done`` cleared, as the Python loop's ``with``/``finally`` leave them."""
    r, w = os.pipe()
    ep = select.epoll()
    ep.register(r, select.EPOLLIN)
    os.write(w, b"x")
    lock = threading.Lock()
    done = [("nh", "frames", None)]

    def settle(done, now):
        raise RuntimeError("settle failed")

    try:
        with pytest.raises(RuntimeError, match="settle failed"):
            _serve(_FakeSupervisor(), ep, {-1: None}, lock, done, {}, settle)
        assert not lock.locked()
        assert done == []
    finally:
        ep.close()
        os.close(r)
        os.close(w)
