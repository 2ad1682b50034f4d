"""Supervisor: links with a file descriptor are read by the shared I/O thread, several nodes share a
fusion worker, and neither changes what comes out (order, counts, reconnects, watchdog)."""

from __future__ import annotations

import os
import random
import select
import threading
import time

import pytest

from drivers.errors import LinkLostError
from drivers.formats.frames import FrameRows
from drivers.transports.base import Transport
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.supervisor import LinkSpec, Supervisor
from tests.test_pipeline import RecordingFilter
from tests.test_supervisor import ListSink, frame
from tests.waiting import wait_for


class PipeTransport(Transport):
    """A link behind an ``os.pipe``: the test writes frames into it; ``fileno`` lets the supervisor wait
    on it. Closing the write end (``hang_up``) makes the next read a lost link; the next ``open`` makes
    a new pipe."""

    def __init__(self) -> None:
        self.opens = 0
        self.closes = 0
        self.reads_with_timeout: list[float] = []
        self._r: int | None = None
        self._w: int | None = None
        self.opened = threading.Event()

    def open(self) -> None:
        self._r, self._w = os.pipe()
        self.opens += 1
        self.opened.set()

    def fileno(self) -> int | None:
        return self._r

    def write(self, data: bytes) -> None:
        os.write(self._w, data)

    def hang_up(self) -> None:
        self.opened.clear()
        os.close(self._w)
        self._w = None

    def read(self, timeout: float = 0.1):
        self.reads_with_timeout.append(timeout)
        if self._r is None:
            raise LinkLostError("not open")
        ready, _, _ = select.select([self._r], [], [], max(0.0, timeout))
        if not ready:
            return b"", time.monotonic()
        data = os.read(self._r, 65536)
        if not data:
            raise LinkLostError("the other end hung up")
        return data, time.monotonic()

    def close(self) -> None:
        if self._r is not None:
            os.close(self._r)
            self._r = None
            self.closes += 1
        if self._w is not None:
            os.close(self._w)
            self._w = None


def make(n_links: int, **kw):
    transports = {f"/dev/p{i}": PipeTransport() for i in range(n_links)}
    specs, pipes = [], {}
    for url in transports:
        name = url.strip("/").replace("/", "_")
        specs.append(LinkSpec(name=name, url=url, format="hmcs", nodes={None: name}))
        pipes[name] = NodePipeline(name, RecordingFilter())
    kw.setdefault("backoff_initial_s", 0.01)
    kw.setdefault("backoff_max_s", 0.05)
    sink = ListSink()
    sup = Supervisor(specs, pipes, [sink], transport_factory=lambda url: transports[url],
                     rng=random.Random(0), **kw)
    return sup, transports, sink


def test_links_with_a_descriptor_are_read_by_the_shared_thread_and_lose_nothing():
    sup, tr, sink = make(3, watchdog_s=0, fusion_threads=2)
    sup.start()
    for t in tr.values():
        assert t.opened.wait(5)
    for seq in range(50):
        for i, t in enumerate(tr.values()):
            t.write(frame(i + 1, seq))
    assert wait_for(lambda: len(sink.outputs) == 150)
    sup.stop()
    for t in tr.values():
        # the I/O thread only reads what select found ready: never with a waiting timeout
        assert t.reads_with_timeout and set(t.reads_with_timeout) == {0.0}
    for name in sup.node_health:
        seqs = [o.sample.seq for o in sink.outputs if o.node == name]
        assert seqs == list(range(50)), name
        assert sup.node_health[name].drops == 0
    assert len(sup._workers) == 2  # three nodes, two workers


def test_shared_reading_reconnects_a_lost_link_and_the_others_go_on():
    sup, tr, sink = make(2, watchdog_s=0)
    a, b = tr["/dev/p0"], tr["/dev/p1"]
    sup.start()
    assert a.opened.wait(5) and b.opened.wait(5)
    for seq in range(10):
        a.write(frame(1, seq))
        b.write(frame(2, seq))
    assert wait_for(lambda: len(sink.outputs) == 20)
    a.hang_up()
    assert wait_for(lambda: a.opens == 2 and a.opened.is_set())
    for seq in range(10, 20):
        a.write(frame(1, seq))
        b.write(frame(2, seq))
    assert wait_for(lambda: len(sink.outputs) == 40)
    sup.stop()
    assert sup.link_health["dev_p0"].reconnects == 1 and sup.link_health["dev_p0"].link_losses == 1
    assert sup.link_health["dev_p1"].reconnects == 0
    for name in ("dev_p0", "dev_p1"):
        assert [o.sample.seq for o in sink.outputs if o.node == name] == list(range(20))
    assert a.closes == 2 and b.closes == 1


def test_shared_reading_watchdog_reopens_a_silent_link():
    sup, tr, _ = make(1, watchdog_s=0.1)
    sup.start()
    assert wait_for(lambda: sup.link_health["dev_p0"].watchdog_trips >= 2)
    sup.stop()
    assert tr["/dev/p0"].opens >= 2


def test_per_link_threads_give_the_same_outputs():
    outs = {}
    for shared in (True, False):
        sup, tr, sink = make(2, watchdog_s=0, shared_io=shared, fusion_threads=1 if shared else 2)
        sup.start()
        for t in tr.values():
            assert t.opened.wait(5)
        for seq in range(30):
            for i, t in enumerate(tr.values()):
                t.write(frame(i + 1, seq))
        assert wait_for(lambda sink=sink: len(sink.outputs) == 60)
        sup.stop()
        outs[shared] = sorted((o.node, o.sample.seq, tuple(o.q_sensor)) for o in sink.outputs)
        if not shared:
            assert all(0.0 not in t.reads_with_timeout for t in tr.values())
    assert outs[True] == outs[False]


class BatchCountingSink(ListSink):
    """Counts the calls it gets: a read pass's rows come in one ``handle_batch`` call."""

    def __init__(self) -> None:
        super().__init__()
        self.batches: list[int] = []

    def handle_batch(self, outs) -> None:
        self.batches.append(len(outs))
        super().handle_batch(outs)


@pytest.mark.parametrize("fuse_in_io", [False, True])
def test_one_pass_over_every_link_is_one_worker_item_and_one_output_call(fuse_in_io):
    """A read pass over every link is one item for the worker (handed over, or fused by the I/O
    thread itself with ``fuse_in_io``) and one call of every output."""
    transports = {f"/dev/p{i}": PipeTransport() for i in range(4)}
    specs, pipes = [], {}
    for url in transports:
        name = url.strip("/").replace("/", "_")
        specs.append(LinkSpec(name=name, url=url, format="hmcs", nodes={None: name}))
        pipes[name] = NodePipeline(name, RecordingFilter())
    sink = BatchCountingSink()
    # passes far apart, so that every link's frames written between two passes are read in one pass
    sup = Supervisor(specs, pipes, [sink], transport_factory=lambda url: transports[url], watchdog_s=0,
                     read_pass_s=0.1, rng=random.Random(0), fuse_in_io=fuse_in_io)
    fused_items = []
    fuse_item = sup._fuse_item

    def counting_fuse_item(item, live):
        fused_items.append((threading.current_thread().name, item))
        fuse_item(item, live)

    sup._fuse_item = counting_fuse_item
    queue = sup._worker_queues[0]
    put = queue.put
    queue_put_calls = []

    class CountingQueue:
        def put(self, item):
            queue_put_calls.append(item)
            put(item)

        def get(self):
            return queue.get()

    sup._worker_queues[0] = CountingQueue()
    for w in sup._work.values():
        w.queue = sup._worker_queues[0]
    sup.start()
    for t in transports.values():
        assert t.opened.wait(5)
    time.sleep(0.25)  # the I/O thread has every link now and sleeps between passes
    for i, t in enumerate(transports.values()):  # each link's three frames in one write, written together
        t.write(b"".join(frame(i + 1, seq) for seq in range(3)))
    assert wait_for(lambda: len(sink.outputs) == 12)
    sup.stop()
    # the 12 samples came in passes; each pass is one queue item holding every link's samples of it
    # (a per-link hand-over would make one item per link read), and one output call per item
    sample_items = [it for it in queue_put_calls if all(isinstance(b, (list, FrameRows)) for _, b in it)]
    if fuse_in_io:  # nothing handed over: the I/O thread fused every pass itself
        assert sample_items == []
        fused = [(thread, it) for thread, it in fused_items if all(isinstance(b, (list, FrameRows)) for _, b in it)]
        assert {thread for thread, _ in fused} == {"hmcs-io"}
        sample_items = [it for _, it in fused]
    assert sum(len(b) for it in sample_items for _, b in it) == 12
    assert max(len(it) for it in sample_items) >= 2
    assert sum(sink.batches) == 12 and len(sink.batches) == len(sample_items)
    for name in sup.node_health:
        assert [o.sample.seq for o in sink.outputs if o.node == name] == [0, 1, 2], name


def test_a_running_supervisor_runs_the_garbage_collector_less_often_and_restores_it():
    import gc
    import sys

    from hmcs_daemon import supervisor as sv

    before = gc.get_threshold()
    switch = sys.getswitchinterval()
    assert switch > sv.SWITCH_INTERVAL_S  # Python's default 5 ms: the test must see a change
    t = PipeTransport()
    spec = LinkSpec(name="a", url="/dev/a", format="hmcs", nodes={None: "a"})
    sups = [Supervisor([spec], {"a": NodePipeline("a", RecordingFilter())}, [], transport_factory=lambda url: t,
                       watchdog_s=0) for _ in range(2)]
    sups[0].start()
    assert gc.get_threshold()[0] == max(before[0], sv.GC_THRESHOLD0) and gc.get_freeze_count() > 0
    assert sys.getswitchinterval() == sv.SWITCH_INTERVAL_S
    sups[1].start()
    sups[0].stop()  # another one still runs: still tuned
    assert gc.get_threshold()[0] == max(before[0], sv.GC_THRESHOLD0)
    assert sys.getswitchinterval() == sv.SWITCH_INTERVAL_S
    sups[1].stop()
    assert gc.get_threshold() == before and gc.get_freeze_count() == 0
    assert sys.getswitchinterval() == switch
    untuned = Supervisor([spec], {"a": NodePipeline("a", RecordingFilter())}, [], transport_factory=lambda url: t,
                         watchdog_s=0, tune_gc=False)
    untuned.start()
    assert gc.get_threshold() == before and sys.getswitchinterval() == switch
    untuned.stop()
