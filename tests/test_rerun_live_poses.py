"""The live view's orientations: after every read pass one ``Boxes3D`` row holding every node's newest
orientation (``world/node_poses``), one SDK call for all nodes and subjects; every row still reaches
each node's own ``Transform3D`` entity; through a real gRPC connection to a collector as well."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest

from hmcs_daemon.sinks.block import NodeBlock
from hmcs_daemon.sinks.rerun import RerunSink, free_port, port_open
from hmcs_daemon.sinks.rerun.entities import EntityWriter
from hmcs_daemon.sinks.rerun.layout import EntityLayout
from tests.rerun_helpers import CaptureStream, read_passes
from tests.waiting import wait_for

QUAT = "Boxes3D:quaternions"


@pytest.fixture(scope="module")
def fused():
    """4 s (of 15 simulated) of three nodes through the daemon's pipeline."""
    from tools.rerun_mem_probe import fused_rows

    return {name: r[:400] for name, r in fused_rows(3, seconds=15.0).items()}


def _passes(fused: dict) -> list[list[list]]:
    """Read passes of a few rows of some nodes (0: none of that node in the pass)."""
    return read_passes(fused, (1, 3, 0, 4, 2))


def _xyzw(q_wxyz) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=np.float32)
    return q[[1, 2, 3, 0]]


@pytest.mark.parametrize("subjects", [False, True])
def test_one_row_of_every_nodes_newest_orientation_per_pass_and_every_row_per_node(fused, subjects):
    names = list(fused)
    layout = EntityLayout(subjects={names[0]: "ann", names[1]: "bob"} if subjects else {})
    rec = CaptureStream()
    w = EntityWriter(rec, layout, nodes=names, live_poses=True)
    path = layout.node_poses()
    assert path == "/world/node_poses"
    newest: dict[str, np.ndarray] = {}
    met: list[str] = []
    passes = _passes(fused)
    total = 0
    for i, one in enumerate(passes):
        w.add([NodeBlock.from_rows(part) for part in one])
        arrivals = w.write_live_poses()
        for part in one:
            newest[part[0].node] = _xyzw(part[-1].q_sensor)
            if part[0].node not in met:
                met.append(part[0].node)
            total += len(part)
        # the call carried each node's newest row of the pass, and its arrival
        assert sorted(arrivals.tolist()) == sorted(part[-1].t_arrival for part in one)
        chunks = rec.chunks[path]
        assert len(chunks) == i + 1  # one call per pass, whatever the nodes and subjects
        t, cols = chunks[-1]
        assert len(t) == 1
        (comp, values), = cols
        assert comp == QUAT
        boxes = np.array(values[0], dtype=np.float32)
        assert boxes.shape == (len(met), 4)
        for k, name in enumerate(met):  # a node without rows in this pass keeps its last orientation
            np.testing.assert_allclose(boxes[k], newest[name], atol=1e-6)
    times = [c[0][0] for c in rec.chunks[path]]
    assert times == sorted(times)
    assert w.poses.rows + w.poses.behind == total
    assert w.poses.behind == total - sum(len(one) for one in passes)
    # the boxes are the one entity's (static, with every node), not each node's own
    assert (path, "Boxes3D") in rec.static
    assert not any(p.startswith(("/world/nodes/", "/world/subjects/")) and kind == "Boxes3D" for p, kind in rec.static)
    # every row of every node on its own entity, none skipped
    w.write_poses()
    for name in names:
        rows = fused[name]
        chunks = rec.chunks[layout.node_transform(name)]
        got = [q for _, cols in chunks for comp, vals in cols if comp == "Transform3D:quaternion" for q in vals]
        assert len(got) == len(rows)
        np.testing.assert_allclose(np.array(got, dtype=np.float32).reshape(-1, 4), np.array([_xyzw(r.q_sensor) for r in rows]),
                                   atol=1e-6)


def test_the_live_output_writes_after_each_pass_without_waiting_for_a_period(fused):
    """A live output (the sink's viewer path, here with a stand-in stream) writes the orientations as
    rows come, not at a pose period: each pass handed one at a time reaches the stream before the next."""
    from hmcs_daemon.sinks.rerun.output import StreamOutput

    names = list(fused)
    rec = CaptureStream()
    out = StreamOutput("viewer test", lambda: rec, lambda r: EntityWriter(r, EntityLayout(), nodes=names,
                                                                           live_poses=True),
                       lossless=False, pose_period=0.0, series_period=30.0, live_poses=True)
    assert out.wait_ready(10)
    passes = _passes(fused)[:20]
    for i, one in enumerate(passes):
        out.put_batch([NodeBlock.from_rows(part) for part in one], sum(map(len, one)))
        assert wait_for(lambda i=i: len(rec.chunks.get("/world/node_poses", [])) == i + 1, 10, poll=0.001)
    out.close()
    assert len(out.latencies()) == sum(len(one) for one in passes)
    assert out.stats()["shed"] == 0 and out.stats()["unwritten"] == 0
    # the series period (30 s) had not come: closing wrote every node's own rows
    for name in names:
        n = sum(len(part) for one in passes for part in one if part[0].node == name)
        chunks = rec.chunks[EntityLayout().node_transform(name)]
        assert sum(len(t) for t, _ in chunks) == n


@pytest.mark.slow
def test_rows_reach_a_real_grpc_peer(fused, tmp_path):
    """``--connect`` to a collector (``rerun --save``): the file it wrote holds the live entity's rows,
    one per call the writer made, and every row of every node on the node's own entity."""
    rerun_cli = shutil.which("rerun")
    if rerun_cli is None:
        pytest.skip("the rerun command (rerun-sdk) is not on PATH")
    from tests.rrd_reader import read_rrd

    port = free_port()
    got = tmp_path / "collected.rrd"
    env = dict(os.environ, HOME=str(tmp_path), XDG_CONFIG_HOME=str(tmp_path / "cfg"), XDG_DATA_HOME=str(tmp_path / "d"))
    env.pop("DISPLAY", None)
    collector = subprocess.Popen([rerun_cli, "--bind", "127.0.0.1", "--port", str(port), "--save", str(got)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True, env=env)
    names = list(fused)
    try:
        assert wait_for(lambda: port_open(port) or collector.poll() is not None, 30, poll=0.1)
        assert collector.poll() is None, collector.stderr.read().decode()
        sink = RerunSink(connect=f"rerun+http://127.0.0.1:{port}/proxy", nodes=names, blueprint=False)
        assert sink.wait_ready(20)
        handed = dict.fromkeys(names, 0)
        for one in _passes(fused):
            sink.handle_blocks([NodeBlock.from_rows(part) for part in one])
            for part in one:
                handed[part[0].node] += len(part)
            time.sleep(0.002)
        sink.close()
        assert not sink.failed and sink.dropped == 0, sink.summary()
        poses = sink.live.writer.poses
        assert poses.calls > 0 and poses.rows + poses.behind == sum(handed.values())
        time.sleep(1.0)  # the collector writes what it received
    finally:
        os.killpg(collector.pid, signal.SIGKILL)
        collector.wait(10)
    rrd = read_rrd(got)
    t, q = rrd.array("/world/node_poses", QUAT)
    assert len(t) == poses.calls
    assert q.reshape(len(t), -1, 4).shape[1] == len(names)
    for name in names:
        t, _ = rrd.quaternions(EntityLayout().node_transform(name))
        assert len(t) == handed[name]
