"""The columnar pass: a node's samples of a read pass fused in one filter call, rows built on demand,
equal value for value to the row-by-row pipeline."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from drivers.sample import Sample
from hmcs_daemon.fusion import base
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.sinks.base import Sink
from hmcs_daemon.sinks.block import BlockRows, NodeBlock, rows_of


def _samples(n: int, seed: int = 0, t0: float = 5.0) -> list[Sample]:
    """``n`` samples of one node with the awkward cases a link gives: a missing magnetometer, a
    sequence gap, a stale repeat, a long gap (re-initialisation), saturated readings."""
    rng = np.random.default_rng(seed)
    out = []
    t = t0
    seq = 0
    for k in range(n):
        step = 0.01
        if k == 40:
            step = 0.03  # two lost frames
            seq += 2
        if k == 90:
            step = 2.5  # longer than gap_reset_s: the filter starts over
        if k == 60:
            step = 0.0  # stale: device time did not advance
        t += step
        seq = (seq + 1) & 0xFFFF
        gyr = rng.normal(0, 0.3, 3)
        acc = rng.normal(0, 0.5, 3) + [0, 0, 9.81]
        if k == 70:
            gyr = np.array([50.0, 0.0, 0.0])  # beyond the range
        mag = None if k % 4 == 0 else rng.normal(0, 2, 3) + [0, 20, -40]
        out.append(Sample(1, seq, t, 1000.0 + t + 0.004 * (k % 3), gyr, acc, mag, 25.0, 0, {}))
    return out


def _same_rows(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.node == y.node and x.segment == y.segment
        assert x.sample.seq == y.sample.seq and x.sample.t_dev == y.sample.t_dev
        assert x.sample.extra == y.sample.extra
        np.testing.assert_array_equal(x.sample.gyr, y.sample.gyr)
        assert np.array_equal(x.q_sensor, y.q_sensor) and np.array_equal(x.q_segment, y.q_segment)
        assert x.q_sensor.dtype == y.q_sensor.dtype == np.float64
        assert x.counters == y.counters and list(x.counters) == list(y.counters)
        assert x.t_arrival == y.t_arrival
        dx, dy = dict(x.internals), dict(y.internals)
        assert dx.keys() == dy.keys()
        for k in dx:
            vx, vy = dx[k], dy[k]
            if isinstance(vx, np.ndarray) or isinstance(vy, np.ndarray):
                np.testing.assert_array_equal(vx, vy)
            elif isinstance(vx, float) and math.isnan(vx):
                assert math.isnan(vy)
            else:
                assert vx == vy, k
        np.testing.assert_array_equal(x.euler_deg, y.euler_deg)


@pytest.mark.parametrize("backend", ["c", "python"])
def test_update_rows_equals_update_per_sample(backend):
    if backend == "c":
        from hmcs_daemon.fusion import accel

        if accel.module() is None:
            pytest.skip("the compiled AHF is not built")
    rng = np.random.default_rng(3)
    n = 400
    gyr = list(rng.normal(0, 0.5, (n, 3)))
    acc = list(rng.normal(0, 1, (n, 3)) + [0, 0, 9.81])
    mag = [None if i % 3 == 0 else v for i, v in enumerate(rng.normal(0, 5, (n, 3)) + [0, 20, -40])]
    dts = [None if i % 50 == 0 else (-0.01 if i == 77 else 0.01) for i in range(n)]
    gyr[10] = np.array([40.0, 0, 0])
    mag[11] = np.array([np.nan, 1.0, 2.0])  # given but unusable: not the same as None
    f1 = base.create("ahf", sample_rate=100.0, backend=backend)
    f2 = base.create("ahf", sample_rate=100.0, backend=backend)
    q1 = np.array([f1.update(gyr[i], acc[i], mag[i], dts[i]) for i in range(n)])
    s1 = f1.internals_snapshot().state
    q2 = np.empty((n, 4))
    states = np.empty((n, s1.size))
    f2.update_rows(gyr, acc, mag, dts, q2, states)
    assert np.array_equal(q1, q2)
    assert np.array_equal(states[-1], s1) and np.array_equal(f2.internals_snapshot().state, s1)
    with pytest.raises(ValueError):
        f2.update_rows(gyr[:3], acc[:3], mag[:2], dts[:3], np.empty((3, 4)), None)


@pytest.mark.parametrize("split", [1, 3, 7, 200])
def test_block_rows_equal_row_by_row(split):
    samples = _samples(200)
    link = {"drops": 0, "reconnects": 1, "watchdog_trips": 0}
    ref = NodePipeline("n1", base.create("ahf", sample_rate=100.0), segment="forearm")
    new = NodePipeline("n1", base.create("ahf", sample_rate=100.0), segment="forearm")
    rows_ref: list = []
    ref._process_rows([replace(s, extra={}) for s in samples], rows_ref, link)
    blocks = []
    for a in range(0, len(samples), split):
        b = new.process_block(samples[a:a + split], link)
        if b is not None:
            blocks.append(b)
    assert all(isinstance(b, NodeBlock) for b in blocks)
    assert ref.counters == new.counters and ref.counters["stale"] == 1 and ref.counters["reinits"] == 1
    assert ref.counters["lost"] == 2
    # the last row's counters without building the rows, then every row
    assert blocks[-1].counters_at(-1) == rows_ref[-1].counters
    rows = rows_of(blocks)
    _same_rows(rows_ref, rows)
    assert rows[0].counters["reinit"] == 0 and sum(r.counters["reinit"] for r in rows) == 1
    assert list(BlockRows(blocks)) == rows and len(BlockRows(blocks)) == len(rows)
    # rows=True (an output reads rows): the rows made one by one, wrapped; its columns from the rows
    third = NodePipeline("n1", base.create("ahf", sample_rate=100.0), segment="forearm")
    wrapped = [third.process_block([replace(s, extra={}) for s in samples[a:a + split]], link, rows=True)
               for a in range(0, len(samples), split)]
    wrapped = [b for b in wrapped if b is not None]
    _same_rows(rows_ref, rows_of(wrapped))
    for a, b in zip(blocks, wrapped):
        np.testing.assert_array_equal(a.q_sensor, b.q_sensor)
        np.testing.assert_array_equal(a.gyr, b.gyr)
        np.testing.assert_array_equal(a.mag, b.mag)
        assert a.t_mapped == b.t_mapped and a.t_arrival == b.t_arrival and a.q_segment is a.q_sensor
        assert a.counters_at(-1) == b.counters_at(-1) and len(a) == len(b)


def test_block_with_aligner_and_bias_tracker():
    from hmcs_daemon.calibration.gyro_bias import RestBiasTracker

    q_mount = np.array([math.cos(0.3), 0.0, math.sin(0.3), 0.0])

    def aligner(q):
        from hmcs_daemon.fusion import quaternion

        return quaternion.multiply(q, q_mount)

    samples = _samples(150, seed=5)
    pipes = [NodePipeline("n1", base.create("ahf", sample_rate=100.0), aligner=aligner,
                          bias_tracker=RestBiasTracker(100.0)) for _ in range(2)]
    rows_ref: list = []
    pipes[0]._process_rows([replace(s, extra={}) for s in samples], rows_ref)
    blocks = [pipes[1].process_block(samples[a:a + 4]) for a in range(0, 150, 4)]
    rows = rows_of([b for b in blocks if b is not None])
    _same_rows(rows_ref, rows)
    assert "bias_valid" in rows[-1].counters
    assert not np.array_equal(rows[-1].q_sensor, rows[-1].q_segment)


def test_filter_without_rows_goes_row_by_row():
    samples = _samples(60)
    ref = NodePipeline("n1", base.create("ekf", sample_rate=100.0))
    new = NodePipeline("n1", base.create("ekf", sample_rate=100.0))
    rows_ref: list = []
    ref._process_rows([replace(s, extra={}) for s in samples], rows_ref)
    block = new.process_block(samples)
    _same_rows(rows_ref, block.rows())
    assert block.rows() is block.rows()  # built once


class _Rows(Sink):
    def __init__(self):
        self.rows = []

    def handle(self, out):
        self.rows.append(out)


class _Blocks(_Rows):
    def handle_blocks(self, blocks):
        self.blocks = getattr(self, "blocks", []) + list(blocks)
        super().handle_blocks(blocks)


def test_outputs_get_the_rows_of_blocks_through_their_runner():
    from hmcs_daemon.sinks.base import SinkOutput

    samples = _samples(50)
    pipe = NodePipeline("n1", base.create("ahf", sample_rate=100.0))
    blocks = [pipe.process_block(samples[a:a + 5]) for a in range(0, 50, 5)]
    blocks = [b for b in blocks if b is not None]
    plain, taking = _Rows(), _Blocks()
    outs = [SinkOutput(plain, replay=True), SinkOutput(taking, replay=True)]
    for b in blocks:
        for o in outs:
            o.handle_blocks([b])
    for o in outs:
        o.close()
    assert plain.rows == rows_of(blocks) and taking.rows == rows_of(blocks)
    assert taking.blocks == blocks
    assert [o.status().rows for o in outs] == [len(rows_of(blocks))] * 2


def _frames_stream(n: int, seed: int = 1) -> bytes:
    """``n`` HMCS frames of node 3 (a sequence gap, a duplicate, a clock step back, magnetometer
    readings fresh, stale and overflowing), with some bytes damaged."""
    import random

    from drivers.formats.node_frame import encode_imu_frame

    rng = random.Random(seed)
    out = []
    t_us = 1_000_000
    for k in range(n):
        seq = k + (2 if k > 30 else 0)
        if k == 50:
            seq -= 1  # a repeat
        t_us += 10_000 if k != 120 else 3_000_000  # a gap longer than gap_reset_s
        if k == 150:
            t_us -= 510_000  # the node restarted its clock: the decoder holds t_dev, the pipeline sees it stale
        flags = rng.choice([0, 1, 1, 1, 3])
        mag = tuple(rng.choice([-4096] + [rng.randint(-300, 300)] * 20) for _ in range(3))
        out.append(encode_imu_frame(3, seq, t_us, (rng.randint(-900, 900), rng.randint(-900, 900), 16000 +
                                                   rng.randint(-900, 900)), rng.randint(-2000, 2000),
                                    tuple(rng.randint(-300, 300) for _ in range(3)), mag, flags, 0))
    data = bytearray(b"".join(out))
    for _ in range(5):
        data[rng.randrange(len(data))] ^= 0x5A
    return bytes(data)


def test_decoder_columns_give_the_samples_of_feed():
    from drivers.formats import node_frame
    from drivers.formats.frames import FrameRows

    if not node_frame.compiled():
        pytest.skip("the compiled node-frame decoder is not built")
    data = _frames_stream(400)
    for opts in ({}, {"mag_remap": "x,-y,z", "remap": "y,x,-z"}, {"node_mag_remaps": {3: "z,y,x"}}):
        a, b = node_frame.NodeFrameDecoder(**opts), node_frame.NodeFrameDecoder(**opts)
        got_a, got_b = [], []
        for k in range(0, len(data), 77):
            t = 10.0 + k * 1e-5
            got_a += a.feed(data[k:k + 77], t)
            cols = b.feed_rows(data[k:k + 77], t)
            if cols is not None:
                fr = FrameRows(cols, t)
                assert fr.node == 3 and len(fr) == len(fr.samples())
                got_b += fr.samples()
        assert a.stats.as_dict() == b.stats.as_dict()
        assert a.stats.crc_errors > 0 and a.stats.duplicates == 1
        assert len(got_a) == len(got_b) > 300
        for x, y in zip(got_a, got_b):
            assert (x.node_id, x.seq, x.t_dev, x.t_host, x.temp, x.flags, x.extra) == \
                   (y.node_id, y.seq, y.t_dev, y.t_host, y.temp, y.flags, y.extra)
            assert np.array_equal(x.gyr, y.gyr) and np.array_equal(x.acc, y.acc)
            assert (x.mag is None) == (y.mag is None) and (x.mag is None or np.array_equal(x.mag, y.mag))


@pytest.mark.parametrize("chunk", [35, 100, 1000])
def test_frames_through_the_pipeline_equal_samples_row_by_row(chunk):
    """Decoded frames as columns, fused without a Sample per frame, give the rows of the samples."""
    from drivers.formats import node_frame
    from drivers.formats.frames import FrameRows

    if not node_frame.compiled():
        pytest.skip("the compiled node-frame decoder is not built")
    data = _frames_stream(300, seed=4)
    dec_a, dec_b = node_frame.NodeFrameDecoder(), node_frame.NodeFrameDecoder()
    ref = NodePipeline("n3", base.create("ahf", sample_rate=100.0), segment="hand")
    new = NodePipeline("n3", base.create("ahf", sample_rate=100.0), segment="hand")
    link = {"drops": 0, "crc_errors": 1}
    rows_ref: list = []
    blocks = []
    for k in range(0, len(data), chunk):
        t = 50.0 + k * 3e-4
        ref._process_rows(dec_a.feed(data[k:k + chunk], t), rows_ref, link)
        cols = dec_b.feed_rows(data[k:k + chunk], t)
        if cols is not None:
            b = new.process_block(FrameRows(cols, t), link)
            if b is not None:
                assert b.frames is not None  # the columnar path, not the samples
                blocks.append(b)
    assert ref.counters == new.counters and new.counters["reinits"] == 1 and new.counters["lost"] >= 2
    assert new.counters["stale"] == 1
    assert blocks[-1].counters_at(-1) == rows_ref[-1].counters
    _same_rows(rows_ref, rows_of(blocks))


def test_block_columns_are_the_rows_values():
    from drivers.formats import node_frame
    from drivers.formats.frames import FrameRows

    if not node_frame.compiled():
        pytest.skip("the compiled node-frame decoder is not built")
    data = _frames_stream(200, seed=7)
    dec = node_frame.NodeFrameDecoder()
    pipe = NodePipeline("n3", base.create("ahf", sample_rate=100.0))
    blocks = []
    for k in range(0, len(data), 180):
        cols = dec.feed_rows(data[k:k + 180], 1.0 + k)
        if cols is not None:
            b = pipe.process_block(FrameRows(cols, 1.0 + k))
            if b is not None:
                blocks.append(b)
    assert any(b.index is not None for b in blocks)  # the gap's reinit or a stale frame leaves some out
    for b in blocks:
        cols = {k: getattr(b, k) for k in ("t_dev", "gyr", "acc", "mag", "has_mag", "temp")}
        rows = b.rows()
        for k, v in cols.items():  # the same from the rows' samples (after the rows exist)
            np.testing.assert_array_equal(v, getattr(b, k))
        for i, r in enumerate(rows):
            assert cols["t_dev"][i] == r.sample.t_dev and cols["temp"][i] == r.sample.temp
            np.testing.assert_array_equal(cols["gyr"][i], r.sample.gyr)
            assert cols["has_mag"][i] == (r.sample.mag is not None)
            if r.sample.mag is None:
                assert np.isnan(cols["mag"][i]).all()
            else:
                np.testing.assert_array_equal(cols["mag"][i], r.sample.mag)


class _BlockSink(Sink):
    """Takes the pass's blocks (so the links decode into columns) and keeps their rows."""

    def __init__(self):
        self.blocks = []

    def handle(self, out):  # pragma: no cover - never called: blocks come whole
        raise AssertionError("rows one by one")

    def handle_blocks(self, blocks):
        self.blocks += blocks


@pytest.mark.parametrize("fuse_in_io", [True, False])
def test_supervisor_columns_when_no_output_reads_rows(fuse_in_io):
    """With every output taking blocks the links decode into columns; the rows are those of a run whose
    output reads rows (the decoder's samples), value for value."""
    import random
    import time

    from drivers.formats import node_frame
    from hmcs_daemon.supervisor import LinkSpec, Supervisor
    from tests.test_supervisor import ListSink
    from tests.test_supervisor_shared_io import PipeTransport
    from tests.waiting import wait_for

    if not node_frame.compiled():
        pytest.skip("the compiled node-frame decoder is not built")
    data = _frames_stream(300, seed=9)
    results = {}
    for kind in ("rows", "blocks"):
        transports = {"/dev/p0": PipeTransport()}
        specs = [LinkSpec(name="n3", url="/dev/p0", format="hmcs", nodes={3: "n3"})]
        pipes = {"n3": NodePipeline("n3", base.create("ahf", sample_rate=100.0))}
        sink = ListSink() if kind == "rows" else _BlockSink()
        sup = Supervisor(specs, pipes, [sink], transport_factory=lambda url, transports=transports: transports[url],
                         watchdog_s=0, read_pass_s=0.002, rng=random.Random(0), fuse_in_io=fuse_in_io)
        assert sup.rows_wanted == (kind == "rows")
        sup.start()
        assert transports["/dev/p0"].opened.wait(5)
        for k in range(0, len(data), 350):
            transports["/dev/p0"].write(data[k:k + 350])
            time.sleep(0.003)
        assert wait_for(lambda sup=sup, pipes=pipes:
                        sup.node_health["n3"].outputs == pipes["n3"].counters["outputs"] > 250)
        time.sleep(0.1)
        sup.stop()
        rows = sink.outputs if kind == "rows" else rows_of(sink.blocks)
        if kind == "blocks":
            assert sink.blocks and all(b.frames is not None for b in sink.blocks)
        results[kind] = (rows, dict(pipes["n3"].counters))
    (ra, ca), (rb, cb) = results["rows"], results["blocks"]
    assert ca == cb
    for x, y in zip(ra, rb):  # arrival times differ between the runs: compare what the data decides
        assert x.sample.seq == y.sample.seq and x.sample.t_dev == y.sample.t_dev
        assert np.array_equal(x.q_sensor, y.q_sensor) and np.array_equal(x.sample.gyr, y.sample.gyr)
        # the link's entries (crc_errors, resyncs) are read when the pass is fused: timing, not data
        link = {"drops", "reconnects", "watchdog_trips", "crc_errors", "resyncs"}
        assert [(k, v) for k, v in x.counters.items() if k not in link] == \
               [(k, v) for k, v in y.counters.items() if k not in link]
        assert list(x.counters) == list(y.counters)
    assert len(ra) == len(rb)
