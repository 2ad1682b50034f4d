"""The Rerun writer takes a read pass's rows as one block per node (their arrays as they are) and writes
exactly what it writes for the same rows one by one; the file output's thread works in short turns
after the rows of a pass come, and counts blocks in rows for its capacity and its losses."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from hmcs_daemon.sinks.rerun import RerunSink
from hmcs_daemon.sinks.rerun import output as O
from hmcs_daemon.sinks.rerun.entities import EntityWriter, is_block_class, rows_in
from hmcs_daemon.sinks.rerun.layout import EntityLayout

try:  # the pipeline's own block, when this version has it
    from hmcs_daemon.sinks.block import NodeBlock as _RealBlock
except ImportError:
    _RealBlock = None


class _Block:
    """A stand-in with the interface of ``hmcs_daemon.sinks.block.NodeBlock`` that the writer reads: its
    columns (``t_dev``, ``gyr``, ``acc``, ``mag`` with NaN rows where ``has_mag`` is False, ``temp``),
    the orientations, the filter's states or mappings, each row's counters, and the rows themselves."""

    def __init__(self, rows: list, *, states: bool) -> None:
        self._rows = rows
        self.node, self.segment = rows[0].node, rows[0].segment
        samples = [r.sample for r in rows]
        self.t_dev = np.array([x.t_dev for x in samples])
        self.gyr = np.array([x.gyr for x in samples], dtype=float)
        self.acc = np.array([x.acc for x in samples], dtype=float)
        self.has_mag = np.array([x.mag is not None for x in samples])
        self.mag = np.array([x.mag if x.mag is not None else [np.nan] * 3 for x in samples], dtype=float)
        self.temp = np.array([x.temp for x in samples], dtype=float)
        self.t_arrival = [r.t_arrival for r in rows]
        self.q_sensor = np.array([r.q_sensor for r in rows], dtype=float)
        same = all(r.q_segment is r.q_sensor for r in rows)
        self.q_segment = self.q_sensor if same else np.array([r.q_segment for r in rows], dtype=float)
        self.internals_kind = type(rows[0].internals) if states else None
        self.states = np.array([r.internals.state for r in rows]) if states else None
        self.internals = None if states else [r.internals for r in rows]

    def __len__(self) -> int:
        return len(self._rows)

    def counters_at(self, i: int) -> dict:
        return self._rows[i].counters

    def internals_at(self, i: int):
        return self.internals_kind(self.states[i]) if self.states is not None else self.internals[i]

    def rows(self) -> list:
        return self._rows


def _frames_block(rows: list):
    """A pipeline ``NodeBlock`` whose samples are the decoded frames of its chunk, whole
    (``frames``, no ``index``), as the read pass makes them, with the rows' values and counters."""
    from drivers.formats.frames import FrameRows

    samples = [r.sample for r in rows]
    nan3 = [np.nan] * 3
    cols = (samples[0].node_id, bytes(s.node_id & 0xFF for s in samples), [s.seq for s in samples],
            [s.t_dev for s in samples], np.array([s.gyr for s in samples], dtype=float),
            np.array([s.acc for s in samples], dtype=float),
            np.array([s.mag if s.mag is not None else nan3 for s in samples], dtype=float),
            bytes(int(s.mag is not None) for s in samples), [s.temp for s in samples], [s.flags for s in samples])

    class Block(_RealBlock):
        __slots__ = ()

        def counters_at(self, i: int) -> dict:
            return rows[i].counters

    q_sensor = np.array([r.q_sensor for r in rows], dtype=float)
    same = all(r.q_segment is r.q_sensor for r in rows)
    b = Block(rows[0].node, rows[0].segment, None, [np.nan] * len(rows), [r.t_arrival for r in rows], q_sensor,
              q_sensor if same else np.array([r.q_segment for r in rows], dtype=float),
              states=np.array([r.internals.state for r in rows]), internals_kind=type(rows[0].internals),
              frames=FrameRows(cols, samples[0].t_host))
    assert b.frames is not None and b.index is None
    return b


class _Capture:
    """A recording stream stand-in that keeps every chunk's values (entity, times, each column as lists)."""

    def __init__(self) -> None:
        self.chunks: dict[str, list] = {}
        self.static: list = []
        self.lock = threading.Lock()

    def log(self, path, obj, static=False) -> None:
        with self.lock:
            self.static.append((path, type(obj).__name__))

    def send_columns(self, path, indexes, columns) -> None:
        t = list(indexes)[0].as_arrow_array().cast("int64").to_pylist()
        cols = [(str(c.component_descriptor()), c.as_arrow_array().to_pylist()) for c in columns]
        with self.lock:
            self.chunks.setdefault(path, []).append((t, cols))

    def send_blueprint(self, *args, **kwargs) -> None:
        pass

    def flush(self, timeout_sec: float) -> None:
        pass

    def disconnect(self) -> None:
        pass


@pytest.fixture(scope="module")
def fused():
    """8 s of three nodes (of 15 simulated) through the daemon's pipeline (AHF states, counters, the Sample objects)."""
    from tools.rerun_mem_probe import fused_rows

    return {name: r[:800] for name, r in fused_rows(3, seconds=15.0).items()}


def _passes(fused: dict, sizes=(1, 3, 5, 9, 2)) -> list[list[list]]:
    """The rows as read passes: each pass a few rows of every node (sizes vary), node after node."""
    names = list(fused)
    at = dict.fromkeys(names, 0)
    out, k = [], 0
    while any(at[n] < len(fused[n]) for n in names):
        one = []
        for j, n in enumerate(names):
            m = sizes[(k + j) % len(sizes)]
            part = fused[n][at[n]:at[n] + m]
            at[n] += len(part)
            if part:
                one.append(part)
        out.append(one)
        k += 1
    return out


def _write(fused: dict, as_blocks: str | None) -> _Capture:
    rec = _Capture()
    w = EntityWriter(rec, EntityLayout(), nodes=list(fused), diagnostics_every=2, counter_period=0.5)
    for i, one in enumerate(_passes(fused)):
        if as_blocks == "real":
            w.add([_RealBlock.from_rows(part) for part in one])
        elif as_blocks == "frames":
            w.add([_frames_block(part) for part in one])
        elif as_blocks is not None:
            w.add([_Block(part, states=as_blocks == "states") for part in one])
        else:
            w.add([r for part in one for r in part])
        if i % 97 == 96:  # writes at arbitrary points: the packs of both paths must not matter
            w.write_poses()
            w.write_series()
    w.write_poses()
    w.write_series()
    assert w.held == 0 and w.errors == 0
    return rec


@pytest.mark.parametrize("kind", ["states", "mappings"] + (["real", "frames"] if _RealBlock is not None else []))
def test_blocks_give_the_same_chunks_as_their_rows(fused, kind):
    rows = _write(fused, None)
    blocks = _write(fused, kind)
    assert rows.static == blocks.static
    assert sorted(rows.chunks) == sorted(blocks.chunks)
    for path, chunks in rows.chunks.items():
        assert blocks.chunks[path] == chunks, path
    # it wrote every entity a node has: orientations, angles, filter series, sensors, counters
    name = next(iter(fused))
    assert {e.rsplit("/", 1)[-1] for e in rows.chunks if f"/{name}" in e} >= {
        name, "euler", "gyr", "acc", "mag", "counters", "lambda", "errors"}


def test_a_block_stands_for_its_rows(fused):
    part = fused[next(iter(fused))][:7]
    b = _Block(part, states=True)
    assert is_block_class(type(b)) and rows_in(b) == 7
    assert not is_block_class(type(part[0])) and rows_in(part[0]) == 1


def test_a_file_output_counts_blocks_in_rows(fused):
    """Capacity, acceptance and losses count a block's rows, not the block; a live view that sheds a
    block counts its rows per node."""
    part = fused[next(iter(fused))]
    rec = _Capture()
    sink = RerunSink(stream=rec, lossless=False, capacity=50, file_period=30.0, live_pose_period=30.0,
                     live_series_period=30.0, blueprint=False)
    sink.wait_ready(10)
    blocks = [_Block(part[i:i + 10], states=True) for i in range(0, 100, 10)]
    sink.handle_blocks(blocks[:4])
    assert sink.live.accepted == 40 and sink.live.queued == 40
    for b in blocks[4:]:
        sink.handle_blocks([b])  # 40 + 10 reaches the capacity: the rest are shed, whole blocks
    assert sink.live.accepted == 50 and sink.shed == 50
    assert sink.not_written_by_node() == {part[0].node: 50}
    sink.close()
    assert sink.live.written == 50
    assert len(rec.chunks[f"/world/nodes/{part[0].node}"][0][0]) == 50


def test_the_writer_works_in_turns_after_rows_come(monkeypatch):
    """A turn lasts about TURN_S of work; then the writer waits until rows come (or TURN_WAIT_S) before
    it goes on, unless it holds a quarter of its capacity (then it only sleeps briefly)."""
    waits: list[float] = []

    class Out(O.StreamOutput):
        def _next_turn(self) -> None:
            t0 = time.monotonic()
            super()._next_turn()
            waits.append(time.monotonic() - t0)

    out = Out("test", lambda: None, lambda rec: None, lossless=True, capacity=1000)
    out.close(timeout=1)
    # idle: a turn not used up goes on; used up, it waits for rows (at most TURN_WAIT_S)
    out._stop.clear()
    out._turn_start = time.monotonic()
    out._pause()
    assert waits == []
    out._turn_start = time.monotonic() - 2 * O.TURN_S
    out._pause()
    assert len(waits) == 1 and waits[0] >= 0.8 * O.TURN_WAIT_S
    # rows coming end the wait at once
    out._turn_start = time.monotonic() - 2 * O.TURN_S
    timer = threading.Timer(0.002, lambda: out._rows_in.set())
    timer.start()
    out._pause()
    timer.join()
    assert len(waits) == 2 and waits[1] < 0.8 * O.TURN_WAIT_S
    # a quarter full: no wait for rows
    monkeypatch.setattr(Out, "queued", property(lambda self: 250))
    out._turn_start = time.monotonic() - 2 * O.TURN_S
    out._pause()
    assert len(waits) == 2
