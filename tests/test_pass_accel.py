"""The compiled per-frame loop of a read pass (hmcs_daemon/_pass_accel.c) against its Python twin
(NodePipeline._process_frames with ``frames_compiled = None``): the same rows, counters and state."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from drivers.formats import node_frame
from drivers.formats.frames import FrameRows
from hmcs_daemon import pipeline as pipeline_mod
from hmcs_daemon.fusion import base
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.sinks.block import NodeBlock, rows_of

pytestmark = pytest.mark.skipif(pipeline_mod._frames_compiled is None or not node_frame.compiled(),
                                reason="the compiled pass loop or node-frame decoder is not built")


def _stream(n: int, seed: int):
    """``n`` frames of node 3 at 100 Hz with their arrival times: sequence gaps and a wrap of the
    16-bit counter, a repeat, a gap longer than gap_reset_s, a clock step back, a silence of the link
    (arrivals only), arrival delays that move the clock mapping, and some damaged bytes."""
    from drivers.formats.node_frame import encode_imu_frame

    rng = random.Random(seed)
    frames, arrivals = [], []
    t_us = 1_000_000
    seq = 65_400  # wraps after ~136 frames
    t_arr = 500.0
    for k in range(n):
        seq = (seq + (1 if k % 97 else 3)) & 0xFFFF
        s = seq
        if k == 250:
            s = (seq - 1) & 0xFFFF  # a repeat of the previous number
        t_us += 10_000 if k != 400 else 2_500_000  # a gap longer than gap_reset_s
        if k == 600:
            t_us -= 700_000  # the node restarted its clock
        t_arr += 0.010 * (1 + 2e-4)  # the host clock runs a little faster
        if k == 800:
            t_arr += 4.0  # the link fell silent, the device time went on as usual
        arrivals.append(t_arr + rng.choice([0.0, 0.0, 0.001, 0.003, 0.02]))
        flags = rng.choice([0, 1, 1, 3])
        mag = tuple(rng.randint(-300, 300) for _ in range(3))
        frames.append(encode_imu_frame(3, s, t_us & 0xFFFFFFFF,
                                       (rng.randint(-900, 900), rng.randint(-900, 900), 16000 + rng.randint(-900, 900)),
                                       rng.randint(-2000, 2000), tuple(rng.randint(-300, 300) for _ in range(3)), mag,
                                       flags, 0))
    return frames, arrivals


class _Counting:
    """The compiled module's two entry points, counting the frames they take into ``taken``."""

    def __init__(self, mod, taken: list) -> None:
        self.mod, self.taken = mod, taken

    def frames(self, *args):
        j = self.mod.frames(*args)
        self.taken.append(j - args[5])
        return j

    def chunk(self, *args):
        got = self.mod.chunk(*args)
        self.taken.append(len(got) if not isinstance(got, tuple) else got[0])
        return got


def _align(q):
    """A fixed sensor-to-segment rotation (90 degrees about z), for the aligner's path."""
    from hmcs_daemon.fusion import quaternion

    return quaternion.multiply(q, np.array([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]))


def _run(frames, arrivals, chunks, compiled: bool, aligner=None):
    dec = node_frame.NodeFrameDecoder()
    pipe = NodePipeline("n3", base.create("ahf", sample_rate=100.0), segment="hand", aligner=aligner)
    if not compiled:
        pipe.frames_compiled = None
    taken = []
    if compiled:
        pipe.frames_compiled = _Counting(pipe.frames_compiled, taken)
    link = {"drops": 0, "crc_errors": 0}
    blocks = []
    k = 0
    for m in chunks:
        data = b"".join(frames[k:k + m])
        t = arrivals[min(k + m, len(frames)) - 1]
        k += m
        cols = dec.feed_rows(data, t)
        if cols is not None:
            b = pipe.process_block(FrameRows(cols, t), link)
            if b is not None:
                assert b.frames is not None
                blocks.append(b)
        if k >= len(frames):
            break
    return pipe, blocks, sum(taken)


@pytest.mark.parametrize("seed, aligned", [(0, False), (1, False), (2, True)])
def test_compiled_pass_loop_equals_python_loop(seed, aligned):
    frames, arrivals = _stream(1600, seed)
    rng = random.Random(100 + seed)
    chunks = [rng.choice([1, 1, 2, 3, 5, 12]) for _ in range(len(frames))]
    aligner = _align if aligned else None
    a, blocks_a, _ = _run(frames, arrivals, chunks, compiled=False, aligner=aligner)
    b, blocks_b, taken = _run(frames, arrivals, chunks, compiled=True, aligner=aligner)
    # the compiled loop took every frame but the five only the Python loop handles (the first, the
    # repeat, the long gap, the clock step, the silence); the clock's window closes included
    assert taken == len(frames) - 5
    assert a.counters == b.counters and list(a.counters) == list(b.counters)
    assert a.counters["reinits"] >= 2 and a.counters["stale"] >= 1 and a.counters["lost"] >= 10
    for name in ("_prev_t_dev", "_prev_t_host", "_prev_seq", "_pending_reinit"):
        assert getattr(a, name) == getattr(b, name), name
    ca, cb = a.clock, b.clock
    assert (ca._a, ca._b, ca._t_ref, ca._win_start, ca._win_min, ca.samples, list(ca._minima)) == \
           (cb._a, cb._b, cb._t_ref, cb._win_start, cb._win_min, cb.samples, list(cb._minima))
    assert len(ca._minima) >= 3  # the mapping fitted a drift over closed windows
    assert len(blocks_a) == len(blocks_b)
    for x, y in zip(blocks_a, blocks_b):
        assert len(x) == len(y) and x.index == y.index and x.reinit == y.reinit
        assert x.t_mapped == y.t_mapped and x.t_arrival == y.t_arrival
        assert [type(v) for v in x.t_mapped] == [type(v) for v in y.t_mapped]
        assert x.counters == y.counters
        assert [x.counters_at(i) for i in range(len(x))] == [y.counters_at(i) for i in range(len(y))]
        assert np.array_equal(x.states, y.states) and np.array_equal(x.q_sensor, y.q_sensor)
        for name in NodeBlock.__slots__:  # the block the compiled chunk makes is the one __init__ makes
            vx, vy = getattr(x, name), getattr(y, name)
            assert type(vx) is type(vy), name
            if isinstance(vx, np.ndarray):
                assert vx.shape == vy.shape and vx.dtype == vy.dtype and np.array_equal(vx, vy), name
            elif name != "frames":
                assert vx == vy, name
        assert (x.q_segment is x.q_sensor) == (y.q_segment is y.q_sensor) == (not aligned)
    ra, rb = rows_of(blocks_a), rows_of(blocks_b)
    assert len(ra) == len(rb) > 1000
    for x, y in zip(ra, rb):
        assert x.counters == y.counters and x.sample.extra == y.sample.extra
        assert x.sample.t_dev == y.sample.t_dev and x.sample.seq == y.sample.seq
        assert np.array_equal(x.q_sensor, y.q_sensor)


def test_compiled_pass_loop_leaves_unusual_state_to_python():
    """A clock that is not a plain ClockMapper, or non-finite arrival times, go through the Python loop."""
    frames, arrivals = _stream(300, 5)
    pipe = NodePipeline("n3", base.create("ahf", sample_rate=100.0))
    calls = []
    pipe.frames_compiled = _Counting(pipe.frames_compiled, calls)
    dec = node_frame.NodeFrameDecoder()
    for k in range(0, 300, 3):
        cols = dec.feed_rows(b"".join(frames[k:k + 3]), math.nan)
        if cols is not None:
            pipe.process_block(FrameRows(cols, math.nan))
    assert calls and sum(calls) == 0  # NaN arrivals: nothing taken, the Python loop did every frame
    assert pipe.counters["outputs"] > 250


def test_compiled_pass_loop_reads_attributes_as_getattr_does():
    """The loop reads the pipeline's attributes from its __dict__ only where getattr would give the
    same: a subclass whose gap_reset_s is a property (here 0 s: every frame a gap, which only the Python
    loop handles) is read through the property even with a stale entry of that name in its __dict__."""

    class GapProperty(NodePipeline):
        @property
        def gap_reset_s(self) -> float:
            return 0.0

        @gap_reset_s.setter
        def gap_reset_s(self, value: float) -> None:
            pass

    frames, arrivals = _stream(120, 4)
    for cls, taken_expected in ((NodePipeline, True), (GapProperty, False)):
        pipe = cls("n3", base.create("ahf", sample_rate=100.0))
        pipe.__dict__["gap_reset_s"] = 1.0  # what a dict-first read would take
        taken: list = []
        pipe.frames_compiled = _Counting(pipe.frames_compiled, taken)
        dec = node_frame.NodeFrameDecoder()
        for k in range(0, 120, 3):
            cols = dec.feed_rows(b"".join(frames[k:k + 3]), arrivals[k + 2])
            if cols is not None:
                pipe.process_block(FrameRows(cols, arrivals[k + 2]))
        assert (sum(taken) > 60) is taken_expected, cls.__name__


def test_decoder_makes_the_frame_rows_it_is_given_the_class_of():
    """feed_rows(data, t_host, FrameRows) gives the FrameRows that wrapping the columns gives."""
    frames, arrivals = _stream(40, 3)
    a, b = node_frame.NodeFrameDecoder(), node_frame.NodeFrameDecoder()
    for k in range(0, 40, 7):
        data = b"".join(frames[k:k + 7])
        cols = a.feed_rows(data, arrivals[k])
        fr = b.feed_rows(data, arrivals[k], FrameRows)
        assert type(fr) is FrameRows
        ref = FrameRows(cols, arrivals[k])
        for name in FrameRows.__slots__:
            x, y = getattr(ref, name), getattr(fr, name)
            assert type(x) is type(y) and (np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y), name
        assert len(fr) == fr.n == len(cols[2])
    assert a.stats.as_dict() == b.stats.as_dict()


def test_frame_blocks_give_the_rerun_chunks_of_their_rows():
    """Blocks of whole chunks' frames (what the compiled pass makes) give the Rerun writer the chunks of
    their rows."""
    from hmcs_daemon.sinks.rerun.entities import EntityWriter
    from hmcs_daemon.sinks.rerun.layout import EntityLayout
    from tests.rerun_helpers import CaptureStream

    frames, arrivals = _stream(900, 4)
    rng = random.Random(7)
    chunks = [rng.choice([1, 2, 3, 5]) for _ in range(len(frames))]

    def write(as_rows: bool) -> CaptureStream:
        _, blocks, _ = _run(frames, arrivals, chunks, compiled=True)
        whole = [b for b in blocks if b.index is None and b.frames is not None and b._samples is None]
        assert len(whole) > 0.9 * len(blocks)
        rec = CaptureStream()
        w = EntityWriter(rec, EntityLayout(), nodes=["n3"], diagnostics_every=2, counter_period=0.5)
        for i in range(0, len(blocks), 3):
            part = blocks[i:i + 3]
            w.add([r for b in part for r in b.rows()] if as_rows else part)
            if i % 60 == 57:
                w.write_poses()
                w.write_series()
        w.write_poses()
        w.write_series()
        assert w.held == 0 and w.errors == 0
        return rec

    rows, blocks = write(True), write(False)
    assert rows.static == blocks.static
    assert sorted(rows.chunks) == sorted(blocks.chunks)
    for path, chunks_ in rows.chunks.items():  # by repr: NaN values (a reinit's rows) compare equal
        assert repr(blocks.chunks[path]) == repr(chunks_), path
    assert any(path.endswith("/mag") for path in rows.chunks)
