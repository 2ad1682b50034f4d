"""The Rerun writer takes a read pass's rows as one block per node (their arrays as they are) and writes
exactly what it writes for the same rows one by one; the file output's thread works in short turns
after the rows of a pass come, and counts blocks in rows for its capacity and its losses."""

from __future__ import annotations

import threading
import time

import pytest

from hmcs_daemon.sinks.rerun import RerunSink
from hmcs_daemon.sinks.rerun import output as O
from hmcs_daemon.sinks.rerun.entities import EntityWriter, is_block_class, rows_in
from hmcs_daemon.sinks.rerun.layout import EntityLayout

from hmcs_daemon.sinks.block import NodeBlock
from tests.rerun_helpers import CaptureStream, read_passes
from tools.bench_rerun_writer import RowsBlock, frames_block


@pytest.fixture(scope="module")
def fused():
    """8 s of three nodes (of 15 simulated) through the daemon's pipeline (AHF states, counters, the Sample objects)."""
    from tools.rerun_mem_probe import fused_rows

    return {name: r[:800] for name, r in fused_rows(3, seconds=15.0).items()}


def _passes(fused: dict) -> list[list[list]]:
    """The rows as read passes: a few rows of every node (sizes vary), node after node."""
    return read_passes(fused, (1, 3, 5, 9, 2))


def _write(fused: dict, as_blocks: str | None) -> CaptureStream:
    rec = CaptureStream()
    w = EntityWriter(rec, EntityLayout(), nodes=list(fused), diagnostics_every=2, counter_period=0.5)
    for i, one in enumerate(_passes(fused)):
        if as_blocks == "real":
            w.add([NodeBlock.from_rows(part) for part in one])
        elif as_blocks == "frames":
            blocks = [frames_block(part) for part in one]
            assert all(b.frames is not None and b.index is None for b in blocks)  # whole chunks, as read
            w.add(blocks)
        elif as_blocks is not None:
            w.add([RowsBlock(part, states=as_blocks == "states") for part in one])
        else:
            w.add([r for part in one for r in part])
        if i % 97 == 96:  # writes at arbitrary points: the packs of both paths must not matter
            w.write_poses()
            w.write_series()
    w.write_poses()
    w.write_series()
    assert w.held == 0 and w.errors == 0
    return rec


@pytest.mark.parametrize("kind", ["states", "mappings", "real", "frames"])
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
    b = RowsBlock(part, states=True)
    assert is_block_class(type(b)) and rows_in(b) == 7
    assert not is_block_class(type(part[0])) and rows_in(part[0]) == 1


def test_a_file_output_counts_blocks_in_rows(fused):
    """Capacity, acceptance and losses count a block's rows, not the block; a live view that sheds a
    block counts its rows per node."""
    part = fused[next(iter(fused))]
    rec = CaptureStream()
    sink = RerunSink(stream=rec, lossless=False, capacity=50, file_period=30.0, live_pose_period=30.0,
                     live_series_period=30.0, blueprint=False)
    sink.wait_ready(10)
    blocks = [RowsBlock(part[i:i + 10], states=True) for i in range(0, 100, 10)]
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
    out._turn_start = time.monotonic() + 3600.0  # a turn that is certainly not used up, however slow the machine
    out._pause()
    assert waits == []
    out._turn_start = time.monotonic() - 2 * O.TURN_S
    out._pause()
    assert len(waits) == 1 and waits[0] >= 0.8 * O.TURN_WAIT_S
    # rows coming end the wait at once (a wait of a minute unless they come: a slow machine cannot pass it
    # by timing out)
    monkeypatch.setattr(O, "TURN_WAIT_S", 60.0)
    out._turn_start = time.monotonic() - 2 * O.TURN_S
    timer = threading.Timer(0.002, lambda: out._rows_in.set())
    timer.start()
    out._pause()
    timer.join()
    assert len(waits) == 2 and waits[1] < 30.0
    # a quarter full: no wait for rows
    monkeypatch.setattr(Out, "queued", property(lambda self: 250))
    out._turn_start = time.monotonic() - 2 * O.TURN_S
    out._pause()
    assert len(waits) == 2


def test_a_file_output_keeps_the_blocks_when_the_caller_reuses_its_list(fused):
    """The output queues the blocks, not the caller's list: a read pass that clears its list for the
    next pass must not empty what is waiting to be written."""
    part = fused[next(iter(fused))][:100]
    rec = CaptureStream()
    sink = RerunSink(stream=rec, lossless=True, file_period=30.0, blueprint=False)
    sink.wait_ready(10)
    handed: list = []
    for i in range(0, 100, 10):
        handed.append(RowsBlock(part[i:i + 10], states=True))
        sink.handle_blocks(handed)
        handed.clear()
    sink.close()
    assert sink.file.stats()["written"] == 100 and sink.not_written_by_node() == {}
    times = rec.chunks[f"/world/nodes/{part[0].node}"]
    assert sum(len(t) for t, _ in times) == 100
