"""The Rerun writer's steps and packing: a file output writes each node in its own step of the period
and gives the other threads their turn after every chunk, rows are packed as they come, the counters'
rows follow their rule, and a fast replay is not held back by a long period."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from drivers.sample import Sample
from hmcs_daemon.sinks.base import NodeOutput
from hmcs_daemon.sinks.rerun import RerunSink
from hmcs_daemon.sinks.rerun import entities as E
from hmcs_daemon.sinks.rerun import output as O
from hmcs_daemon.sinks.rerun.entities import EntityWriter
from hmcs_daemon.sinks.rerun.layout import EntityLayout
from tests.rerun_helpers import StreamStandIn

NODES = [f"n{i}" for i in range(6)]


class _Recorder(StreamStandIn):
    """A recording stream stand-in: every send with its entity and the number of rows."""

    def __init__(self) -> None:
        super().__init__()
        self.sends: list[tuple[str, int]] = []
        self.times: dict[str, list[float]] = {}

    def send_columns(self, path, indexes, columns) -> None:
        t = list(indexes)[0].as_arrow_array().cast("int64").to_numpy()
        with self.lock:
            self.sends.append((path, len(t)))
            self.times.setdefault(path, []).extend((t / 1e9).tolist())


def _row(name: str, i: int, rng: np.random.Generator) -> NodeOutput:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    s = Sample(node_id=NODES.index(name) if name in NODES else 0, seq=i, t_dev=0.01 * i, t_host=0.0,
               gyr=rng.normal(size=3), acc=rng.normal(size=3), mag=rng.normal(size=3) if i % 3 else None, temp=25.0)
    return NodeOutput(name, name, s, q, q, None, {"lambda": 0.5, "acc_error": 0.1 * (i % 7)},
                      {"frames": i + 1}, time.monotonic())


def _node_of(path: str) -> str | None:
    return next((n for n in NODES if f"/{n}" in path and (path.endswith(f"/{n}") or f"/{n}/" in path)), None)


def test_a_file_output_writes_each_node_in_its_own_step_and_every_row(monkeypatch):
    pauses = []
    monkeypatch.setattr(O.StreamOutput, "_pause", lambda self: pauses.append(1))
    rec = _Recorder()
    sink = RerunSink(stream=rec, lossless=True, file_period=0.5, blueprint=False, counter_period=0.1)
    assert sink.file.slots == 10
    rng = np.random.default_rng(3)
    n = 120
    for i in range(n):
        sink.handle_batch([_row(name, i, rng) for name in NODES])
        if i % 10 == 9:
            time.sleep(0.15)  # the rows come over several periods
    sink.close()
    assert sink.stats()["dropped"] == 0 and sink.stats()["errors"] == 0
    # every row of every node, in order, once
    for name in NODES:
        np.testing.assert_allclose(rec.times[f"/world/nodes/{name}"], 0.01 * np.arange(n), atol=1e-9)
        np.testing.assert_allclose(rec.times[f"/nodes/{name}/euler"], 0.01 * np.arange(n), atol=1e-9)
        np.testing.assert_allclose(rec.times[f"/nodes/{name}/gyr"], 0.01 * np.arange(0, n, 2), atol=1e-9)
    # a node's chunks go out together (its orientations with its series), one node after the other:
    # the sends come in runs of one node each, several writes per node
    runs = []
    for path, _ in rec.sends:
        node = _node_of(path)
        if node is not None and (not runs or runs[-1] != node):
            runs.append(node)
    assert len(runs) >= 2 * len(NODES)
    for name in NODES:
        firsts = [i for i, (p, _) in enumerate(rec.sends) if p == f"/world/nodes/{name}"]
        assert len(firsts) >= 2  # written in more than one step
    # after every chunk the writer may give the other threads their turn
    assert sink.file.writer.cols.chunks == len(rec.sends) and len(pauses) >= len(rec.sends)


def _reference_counter_rows(t: np.ndarray, state: dict, period: float) -> tuple[list[int], list[float]]:
    """The rule, row by row: a row at least ``period`` after the last one picked is picked; the rate is
    the rows since the one picked before over their span."""
    picked, rates = [], []
    for i, ti in enumerate(t.tolist()):
        state["rows"] += 1
        if math.isnan(state["t"]):
            state["t"], state["rows"] = ti, 0
        if ti - state["last"] < period:
            continue
        state["last"] = ti
        picked.append(i)
        span = ti - state["t"]
        rates.append(round(state["rows"] / span, 3) if span > 0 else math.nan)
        state["t"], state["rows"] = ti, 0
    return picked, rates


def test_counter_rows_pick_the_rows_the_rule_names():
    rng = np.random.default_rng(11)
    for trial in range(300):
        period = float(rng.choice([0.0, 0.05, 0.5, 0.37]))
        w = EntityWriter(_Recorder(), EntityLayout(), counter_period=period)
        st = E._Node(index=0, position=np.zeros(3), path="/x")
        ref = {"rows": 0, "t": math.nan, "last": -math.inf}
        t0 = float(rng.uniform(0, 100))
        for call in range(int(rng.integers(1, 6))):
            m = int(rng.integers(0, 60))
            t = t0 + np.cumsum(rng.choice([0.01, 0.0, 0.013, 0.3], size=m))
            if m > 3 and rng.random() < 0.2:
                t[m // 2] -= 1.0  # a step back: the row-by-row path
            t0 = float(t[-1]) if m else t0
            got = w._counter_rows(st, t)
            want = _reference_counter_rows(t, ref, period)
            assert got[0] == want[0], (trial, call)
            np.testing.assert_array_equal(got[1], want[1])
        assert st.last_counter_t == ref["last"]


def test_rows_are_packed_as_they_come_and_counted_until_written():
    rng = np.random.default_rng(5)
    w = EntityWriter(_Recorder(), EntityLayout(), nodes=["n0"], diagnostics_every=2)
    rows = [_row("n0", i, rng) for i in range(1000)]
    rows[500].sample.t_dev = float("nan")  # no place on the timeline: given up on, counted
    w.add(rows)
    st = w.nodes["n0"]
    assert len(st.pending) < E.PACK_ROWS  # the rest are arrays, not the rows themselves
    assert sum(p.n for p in st.series) + len(st.pending) == 999 and w.held == 999
    w.write_poses()
    w.write_series()
    assert w.held == 0 and w.written == 999 and w.not_written_by == {"n0": 1}


def test_a_replay_faster_than_a_long_period_writes_early_instead_of_waiting():
    rec = _Recorder()
    sink = RerunSink(stream=rec, lossless=True, replay=True, capacity=2000, file_period=60.0, blueprint=False)
    rng = np.random.default_rng(9)
    rows = [_row(name, i, rng) for i in range(1500) for name in NODES[:4]]
    done = threading.Event()

    def produce():
        for a in range(0, len(rows), 100):
            sink.handle_batch(rows[a:a + 100])
        done.set()

    th = threading.Thread(target=produce, daemon=True)
    th.start()
    th.join(60)
    assert done.is_set(), "the replay waited for the 60 s period"
    sink.close()
    assert sink.dropped == 0 and not sink.failed
    for name in NODES[:4]:
        assert len(rec.times[f"/world/nodes/{name}"]) == 1500


def test_a_file_output_that_fails_counts_the_rows_its_writer_held():
    """A lossless output that cannot keep up fails; the rows it had taken but not written yet count as
    not written, with those it never took."""
    rec = _Recorder()
    # the node's turn is the last step of the 30 s period: what the writer takes, it holds until then
    sink = RerunSink(stream=rec, lossless=True, capacity=500, file_period=30.0, blueprint=False,
                     nodes=[f"x{i}" for i in range(19)] + ["n0"])
    rng = np.random.default_rng(2)
    rows = [_row("n0", i, rng) for i in range(2000)]
    for a in range(0, 400, 100):
        sink.handle_batch(rows[a:a + 100])
    deadline = time.monotonic() + 20
    while sink.file.writer is None or sink.file.writer.held < 400:  # taken by the writer, not written
        assert time.monotonic() < deadline
        time.sleep(0.05)
    for a in range(400, 2000, 100):
        sink.handle_batch(rows[a:a + 100])
    sink.close()
    assert sink.failed and "could not keep up" in sink.failure
    assert sink.not_written_by_node() == {"n0": 2000 - len(rec.times.get("/world/nodes/n0", []))}
    assert sink.dropped == 2000 - len(rec.times.get("/world/nodes/n0", []))
