"""The live view's series period grows with the nodes (each node's series are an SDK call per entity,
and a call costs the same whatever its rows): at most 25 nodes' series a second, so 100 nodes every
4 s. Nothing is left out: every row still reaches its node's entities, in bigger chunks, and a lost
viewer's fallback file still gets every row not written yet."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from hmcs_daemon.sinks.block import NodeBlock
from hmcs_daemon.sinks.rerun import RerunSink, free_port
from hmcs_daemon.sinks.rerun.entities import EntityWriter
from hmcs_daemon.sinks.rerun.layout import EntityLayout
from hmcs_daemon.sinks.rerun.output import StreamOutput
from hmcs_daemon.sinks.rerun.sink import KEEP_RECENT_S, LIVE_SERIES_NODES_PER_S, live_series_period_for
from tests.rerun_helpers import CaptureStream, read_passes
from tests.waiting import wait_for


@pytest.fixture(scope="module")
def fused():
    """3 s (of 15 simulated) of three nodes through the daemon's pipeline."""
    from tools.rerun_mem_probe import fused_rows

    return {name: r[:300] for name, r in fused_rows(3, seconds=15.0).items()}


def test_the_period_is_the_least_one_up_to_25_nodes_then_grows_with_them():
    assert LIVE_SERIES_NODES_PER_S == 25.0
    assert live_series_period_for(1.0, 0) == 1.0
    assert live_series_period_for(1.0, 17) == 1.0
    assert live_series_period_for(1.0, 25) == 1.0
    assert live_series_period_for(1.0, 50) == 2.0
    assert live_series_period_for(1.0, 100) == 4.0
    assert live_series_period_for(6.0, 100) == 6.0  # a longer period asked for stays


@pytest.mark.parametrize("n_nodes, period", [(17, 1.0), (100, 4.0)])
def test_the_sink_gives_its_viewer_the_period_and_says_so(n_nodes, period):
    names = [f"node{i:03d}" for i in range(n_nodes)]
    sink = RerunSink(serve=free_port(), nodes=names, blueprint=False)
    try:
        assert sink.live.series_period == period
        notes = [m for m in sink.messages if "plots are written every" in m]
        if period > 1.0:
            assert notes == [f"{n_nodes} nodes: the viewer's plots are written every 4 s (the 3D view after "
                             "every read pass)"]
        else:
            assert notes == []
        assert sink.messages[:len(sink.plan.messages)] == list(sink.plan.messages)
        assert sink.live.keep_recent == 0.0  # a served view has no fallback file
    finally:
        sink.close()


def test_a_connected_viewer_keeps_a_period_of_rows_more_for_its_fallback_file():
    """The rows a lost viewer's fallback file gets are the ones of the last seconds and every row held
    for the series: with 100 nodes that is 4 s of rows, not 2 (:data:`KEEP_RECENT_S`)."""
    with socket.socket() as listener:  # something that accepts connections: the start-up check passes
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        names = [f"node{i:03d}" for i in range(100)]
        sink = RerunSink(connect=f"rerun+http://127.0.0.1:{port}/proxy", nodes=names, blueprint=False)
        try:
            assert sink.live.series_period == 4.0
            assert sink.live.keep_recent == KEEP_RECENT_S + 4.0
        finally:
            sink.close(timeout=1.0)


def test_with_a_long_period_every_row_reaches_its_nodes_entities_and_the_recent_rows(fused):
    """A live output at the period of 100 nodes (4 s): the orientations go out after each pass, the
    series in their node's step of the period; rows taken more than 2 s ago are still among the recent
    rows (the fallback's); at close every row is in its node's entities, counted per entity."""
    names = list(fused)
    layout = EntityLayout()
    rec = CaptureStream()
    out = StreamOutput("viewer test", lambda: rec, lambda r: EntityWriter(r, layout, nodes=names, live_poses=True,
                                                                           diagnostics_every=2),
                       lossless=False, pose_period=0.0, series_period=4.0, keep_recent=KEEP_RECENT_S + 4.0,
                       live_poses=True)
    assert out.wait_ready(10)
    passes = read_passes(fused, (1, 3, 0, 4, 2))
    first, rest = passes[:10], passes[10:]
    for one in first:
        out.put_batch([NodeBlock.from_rows(part) for part in one], sum(map(len, one)))
    n_first = sum(len(part) for one in first for part in one)
    assert wait_for(lambda: out.queued == n_first and not out._queue, 10, poll=0.005)  # taken by the writer
    time.sleep(KEEP_RECENT_S + 0.3)
    # taken more than KEEP_RECENT_S ago, some not written yet (a node's series wait for its step of the
    # 4 s period), all still kept for a fallback file
    assert len(out.recent()) == sum(len(one) for one in first)  # the blocks handed
    for one in rest:
        out.put_batch([NodeBlock.from_rows(part) for part in one], sum(map(len, one)))
    out.close()
    s = out.stats()
    assert s["shed"] == 0 and s["unwritten"] == 0 and s["written"] == sum(len(r) for r in fused.values())
    for name in names:
        rows = fused[name]
        n = len(rows)
        for key in ("euler", "gyr", "acc"):
            chunks = rec.chunks[layout.node_series(name, key)]
            t = [v for ts, _ in chunks for v in ts]
            assert len(t) == (n if key == "euler" else len(range(0, n, 2))), key  # diagnostics: every 2nd row
            assert t == sorted(t)
        chunks = rec.chunks[layout.node_transform(name)]
        got = [q for _, cols in chunks for comp, vals in cols if comp == "Transform3D:quaternion" for q in vals]
        assert len(got) == n
        np.testing.assert_allclose(np.array(got, dtype=np.float32).reshape(-1, 4)[:, [3, 0, 1, 2]],
                                   np.array([r.q_sensor for r in rows], dtype=np.float32), atol=1e-6)


def test_the_3d_view_row_is_the_same_from_rows_as_from_blocks(fused):
    """The live orientations read each node's newest row from a pass's blocks (their columns) or from
    rows one by one: the same row of the one entity either way, time and every box."""
    names = list(fused)
    path = EntityLayout().node_poses()
    got = []
    for as_blocks in (True, False):
        rec = CaptureStream()
        w = EntityWriter(rec, EntityLayout(), nodes=names, live_poses=True)
        for one in read_passes(fused, (1, 3, 0, 4, 2))[:30]:
            w.add([NodeBlock.from_rows(part) for part in one] if as_blocks else [r for part in one for r in part])
            w.write_live_poses()
        got.append(rec.chunks[path])
    assert len(got[0]) == 30 and got[0] == got[1]


def test_a_pass_s_orientations_go_out_before_the_packing_of_the_nodes_it_filled(fused):
    """``add(defer_packing=True)`` (the live view's) leaves a node whose blocks fill a pack to
    :meth:`EntityWriter.pack_full`, called after the orientations are written; what is written is the
    same as packing at once: every row on its node's entities."""
    names = list(fused)
    layout = EntityLayout()
    got = []
    for defer in (True, False):
        rec = CaptureStream()
        w = EntityWriter(rec, layout, nodes=names, live_poses=True, pack_rows=8)
        for one in read_passes(fused, (1, 3, 0, 4, 2)):
            w.add([NodeBlock.from_rows(part) for part in one], defer_packing=defer)
            if defer:
                full = [n for n in names if n in w.nodes and w.nodes[n].block_rows >= 8]
                assert sorted(set(w._full)) == sorted(full)  # held as they came until pack_full
            w.write_live_poses()
            w.pack_full()
            assert all(st.block_rows < 8 for st in w.nodes.values()) and not w._full
        w.write_poses()
        w.write_series()
        got.append(rec.chunks)
        for name in names:
            t = [v for ts, _ in rec.chunks[layout.node_transform(name)] for v in ts]
            assert len(t) == len(fused[name])
    assert got[0] == got[1]


def test_the_live_view_s_pack_shares_3200_rows_among_the_nodes():
    from hmcs_daemon.sinks.rerun.entities import LIVE_HELD_ROWS, LIVE_PACK_ROWS, PACK_ROWS, live_pack_rows

    assert (LIVE_PACK_ROWS, LIVE_HELD_ROWS, PACK_ROWS) == (32, 3200, 256)
    assert live_pack_rows(0) == live_pack_rows(1) == live_pack_rows(12) == PACK_ROWS
    assert live_pack_rows(17) == 188
    assert live_pack_rows(100) == 32 and live_pack_rows(300) == 32


def test_the_live_view_packs_its_rows_soon_and_a_file_keeps_its_bigger_packs(fused):
    """The sink's live writer packs every :func:`live_pack_rows` rows of a node (the read passes' blocks
    are freed young: little for Python's cyclic collector); a file's writer every :data:`PACK_ROWS`."""
    from hmcs_daemon.sinks.rerun.entities import LIVE_PACK_ROWS, PACK_ROWS

    names = list(fused) + [f"idle{i:03d}" for i in range(97)]  # 100 nodes named, three with rows
    sink = RerunSink(serve=free_port(), nodes=names, blueprint=False)
    names = list(fused)
    try:
        assert sink.wait_ready(20)
        assert sink.live.writer.pack_rows == LIVE_PACK_ROWS
        passes = read_passes(fused, (1, 3, 0, 4, 2))
        for one in passes:
            sink.handle_blocks([NodeBlock.from_rows(part) for part in one])
        # rows of the series period are held, packed: as blocks at most a pack's and a pass's
        w = sink.live.writer
        assert wait_for(lambda: not sink.live._queue and len(w.nodes) == len(names)
                        and max(st.block_rows for st in w.nodes.values()) < LIVE_PACK_ROWS, 10, poll=0.005), \
            {n: st.block_rows for n, st in w.nodes.items()}
    finally:
        sink.close()
    assert sink.dropped == 0
    from tests.rerun_helpers import StreamStandIn

    file_writer = RerunSink(stream=StreamStandIn(), lossless=True, nodes=names + [f"idle{i:03d}" for i in range(97)])
    try:
        assert file_writer.wait_ready(10) and file_writer.file.writer.pack_rows == PACK_ROWS
    finally:
        file_writer.close()
