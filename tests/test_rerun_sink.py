"""RerunSink: what it logs, read back from an .rrd; queueing, shedding, failing, closing; the output plan."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.sample import Sample
from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.sinks.base import NodeOutput
from hmcs_daemon.fusion.quaternion import wxyz_to_xyzw, xyzw_to_wxyz
from hmcs_daemon.sinks.rerun import RerunSink, free_port, grpc_url, plan_outputs, seconds_to_duration
from tests.rerun_helpers import StreamStandIn
from tests.rrd_reader import has_footer, read_rrd

NODES = ("upper_arm", "forearm")
JOINTS = ("shoulder", "elbow", "wrist")


# ---------------------------------------------------------------------------- quaternion order
def test_wxyz_to_xyzw_known_rotation():
    # 90 degrees about +z: [w, x, y, z] = [cos 45, 0, 0, sin 45]; Rerun wants [x, y, z, w]
    q = Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    c = np.cos(np.pi / 4)
    np.testing.assert_allclose(q, [c, 0, 0, c], atol=1e-12)
    np.testing.assert_allclose(Q.rotate(q, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(wxyz_to_xyzw(q), [0, 0, c, c], atol=1e-12)
    # an asymmetric one: every component lands where Rerun expects it
    q = np.array([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(wxyz_to_xyzw(q), [0.2, 0.3, 0.4, 0.1])
    np.testing.assert_array_equal(xyzw_to_wxyz(wxyz_to_xyzw(q)), q)
    batch = np.arange(24.0).reshape(2, 3, 4)
    np.testing.assert_array_equal(xyzw_to_wxyz(wxyz_to_xyzw(batch)), batch)
    with pytest.raises(ValueError):
        wxyz_to_xyzw(np.zeros(3))


def test_seconds_to_duration_is_exact_to_the_nanosecond():
    t = np.array([0.0, 0.01, 1234.56789, 86400.000000001])
    ns = seconds_to_duration(t).astype(np.int64)
    np.testing.assert_array_equal(ns, [0, 10_000_000, 1_234_567_890_000, 86_400_000_000_001])


# ---------------------------------------------------------------------------- synthetic data
def _random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _output(name: str, i: int, t: float, q: np.ndarray, rng: np.random.Generator) -> NodeOutput:
    sample = Sample(
        node_id=NODES.index(name), seq=i, t_dev=t, t_host=time.monotonic(),
        gyr=rng.normal(size=3), acc=rng.normal(size=3) + [0, 0, 9.81],
        mag=rng.normal(size=3) * 20 if i % 4 != 3 else None, temp=30.0 + i * 1e-3,
    )
    return NodeOutput(
        node=name, segment=name, sample=sample, q_sensor=q, q_segment=q,
        euler_deg=Q.to_euler_deg(q),
        internals={"lambda": 0.5 + 0.001 * i, "acc_error": 0.01 * i, "mag_error": 0.02 * i,
                   "bias": np.array([1e-3, -2e-3, 3e-3]), "acc_rejected": bool(i % 2), "note": "text"},
        counters={"frames": i + 1, "crc_errors": i // 100},
        t_arrival=time.monotonic(),
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Two nodes for 3 s at 100 Hz plus a skeleton, saved through the sink over many batches."""
    path = tmp_path_factory.mktemp("rerun") / "two_nodes.rrd"
    rng = np.random.default_rng(7)
    n = 300
    t0 = {"upper_arm": 12.5, "forearm": 40.25}  # each node has its own device clock
    truth: dict[str, dict] = {}
    outs = []
    for name in NODES:
        q = _random_quaternions(rng, n)
        t = t0[name] + 0.01 * np.arange(n)
        rows = [_output(name, i, float(t[i]), q[i], rng) for i in range(n)]
        truth[name] = {"t": t, "q": q, "rows": rows}
        outs.append(rows)
    skel_t = 12.5 + 0.01 * np.arange(n)
    skel = [{j: rng.normal(size=3) for j in JOINTS} for _ in range(n)]
    angles = [{"elbow_flexion": float(a), "elbow_pronation": float(-a)} for a in rng.uniform(0, 150, n)]
    sink = RerunSink(save=path, nodes=NODES, bones=[("shoulder", "elbow"), ("elbow", "wrist")],
                     file_period=0.005, counter_period=0.5, diagnostics_every=1)
    assert sink.wait_ready(60)
    for i in range(n):
        for rows in outs:
            sink.handle(rows[i])
        sink.handle_skeleton(float(skel_t[i]), skel[i], angles[i])
        if i % 40 == 0:
            time.sleep(0.01)  # let the logger take several batches
    sink.close()
    return {"path": path, "truth": truth, "sink": sink, "skel_t": skel_t, "skel": skel, "angles": angles, "n": n}


def test_every_orientation_and_time_stamp_comes_back(recording):
    rrd = read_rrd(recording["path"])
    got = rrd.orientations()
    assert sorted(got) == sorted(NODES)
    for name, want in recording["truth"].items():
        t, q = got[name]
        np.testing.assert_allclose(t, want["t"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(q, want["q"].astype(np.float32), rtol=0, atol=1e-6)
    stats = recording["sink"].stats()
    assert stats["dropped"] == 0 and stats["errors"] == 0
    assert stats["logged"] == 2 * recording["n"]
    (file_stats,) = stats["outputs"].values()
    assert file_stats["chunks"] > 2 * 12  # written in several passes
    assert recording["sink"].summary()[0].startswith(f"saved {recording['path']} (600 rows")


def test_time_series_are_logged(recording):
    rrd = read_rrd(recording["path"])
    for name, want in recording["truth"].items():
        rows = want["rows"]
        t, eul = rrd.scalars(f"/nodes/{name}/euler")
        np.testing.assert_allclose(t, want["t"], atol=1e-9)
        # unwrapped: the same angles up to whole turns, and never a jump of more than half a turn
        turns = (eul - np.array([o.euler_deg for o in rows])) / 360.0
        np.testing.assert_allclose(turns, np.round(turns), atol=1e-7)  # float32 precision
        assert np.all(np.abs(np.diff(eul, axis=0)) <= 180.0)
        assert rrd.static(f"/nodes/{name}/euler")["SeriesLines:names"] == [f"{name} {a}" for a in ("roll", "pitch", "yaw")]
        _, lam = rrd.scalars(f"/nodes/{name}/filter/lambda")
        np.testing.assert_allclose(lam, [o.internals["lambda"] for o in rows], rtol=1e-6)
        _, err = rrd.scalars(f"/nodes/{name}/filter/errors")
        np.testing.assert_allclose(err, [[o.internals["acc_error"], o.internals["mag_error"]] for o in rows], rtol=1e-6)
        assert rrd.static(f"/nodes/{name}/filter/errors")["SeriesLines:names"] == [f"{name} acc_error", f"{name} mag_error"]
        _, flags = rrd.scalars(f"/nodes/{name}/filter/flags")
        np.testing.assert_array_equal(flags, [float(o.internals["acc_rejected"]) for o in rows])
        t_bias, bias = rrd.scalars(f"/nodes/{name}/filter/bias")
        # a series that holds still keeps only the points its line needs: the first, and the last of
        # each write (a constant here), not one per row
        np.testing.assert_allclose(bias, np.broadcast_to([1e-3, -2e-3, 3e-3], bias.shape), rtol=1e-6)
        assert 1 < len(t_bias) < len(rows) // 4 and t_bias[0] == want["t"][0] and t_bias[-1] == want["t"][-1]
        assert not any("note" in e for e in rrd.entities)  # not numeric
        _, gyr = rrd.scalars(f"/nodes/{name}/gyr")
        np.testing.assert_allclose(gyr, [o.sample.gyr for o in rows], rtol=1e-6)
        t_mag, mag = rrd.scalars(f"/nodes/{name}/mag")
        with_mag = [o for o in rows if o.sample.mag is not None]
        np.testing.assert_allclose(t_mag, [o.sample.t_dev for o in with_mag], atol=1e-9)
        np.testing.assert_allclose(mag, [o.sample.mag for o in with_mag], rtol=1e-6)
        t_c, counters = rrd.scalars(f"/nodes/{name}/counters")  # every counter on one entity
        assert rrd.static(f"/nodes/{name}/counters")["SeriesLines:names"] == [f"{name} frames", f"{name} crc_errors"]
        frames = counters[:, 0]
        assert 3 <= len(frames) <= 10  # about every 0.5 s of device time over 3 s
        assert np.all(np.diff(frames) > 0)
        _, temp = rrd.scalars(f"/nodes/{name}/temp")
        assert len(temp) == len(frames) and np.all(np.abs(temp - 30.0) < 1.0)
        _, rate = rrd.scalars(f"/nodes/{name}/rate_hz")
        np.testing.assert_allclose(rate[1:], 100.0, rtol=0.05)


def test_skeleton_and_joint_angles_are_logged(recording):
    rrd = read_rrd(recording["path"])
    n = recording["n"]
    t, strips = rrd.array("/world/skeleton/bones", "LineStrips3D:strips")
    np.testing.assert_allclose(t, recording["skel_t"], atol=1e-9)
    strips = strips.reshape(n, 2, 2, 3)  # two bones of two points each
    for k in (0, n // 2, n - 1):
        j = recording["skel"][k]
        np.testing.assert_allclose(strips[k, 0], [j["shoulder"], j["elbow"]], atol=1e-6)
        np.testing.assert_allclose(strips[k, 1], [j["elbow"], j["wrist"]], atol=1e-6)
    _, points = rrd.array("/world/skeleton/joints", "Points3D:positions")
    assert points.shape == (n, 9)
    _, flex = rrd.scalars("/joints/elbow_flexion")
    np.testing.assert_allclose(flex, [a["elbow_flexion"] for a in recording["angles"]], rtol=1e-6)


def test_static_world_and_no_footer(recording):
    rrd = read_rrd(recording["path"])
    assert "ViewCoordinates:xyz" in rrd.static("/world")
    box = rrd.static("/world/nodes/forearm")
    assert "Boxes3D:half_sizes" in box
    t, pos = read_rrd(recording["path"]).array("/world/nodes/forearm", "Transform3D:translation")
    assert pos.shape == (recording["n"], 3) and np.all(pos == pos[0])
    assert not has_footer(recording["path"])  # by default no manifest of every chunk (flat memory)


@pytest.mark.filterwarnings("ignore:RRD file has no footer/manifest")
def test_blueprint_goes_with_the_file(recording):
    from rerun.chunk import RrdReader

    assert RrdReader(str(recording["path"])).blueprints(), "no blueprint stored in the .rrd"


# ---------------------------------------------------------------------------- never blocking
class _BlockingStream(StreamStandIn):
    """Stands in for a RecordingStream whose viewer has stopped reading: send_columns blocks until released."""

    def __init__(self) -> None:
        super().__init__()
        self.entered = threading.Event()
        self.release = threading.Event()
        self.rows = 0
        self.closed = 0

    def send_columns(self, entity, indexes, columns) -> None:
        self.entered.set()
        self.release.wait()
        if entity.startswith("/world/nodes/"):
            self.rows += len(list(indexes)[0].as_arrow_array())

    def disconnect(self) -> None:
        self.closed += 1


def _rows(n: int, seed: int = 1, name: str = "forearm") -> list[NodeOutput]:
    rng = np.random.default_rng(seed)
    q = _random_quaternions(rng, n)
    return [_output(name, i, 0.01 * i, q[i], rng) for i in range(n)]


def test_live_view_sheds_when_full_counts_and_handle_never_blocks():
    stream = _BlockingStream()
    sink = RerunSink(stream=stream, capacity=5, live_pose_period=0.001, blueprint=False)
    outs = _rows(200)
    sink.handle(outs[0])
    assert stream.entered.wait(10), "the output never wrote the first row"

    def produce():
        for o in outs[1:]:
            sink.handle(o)
        for i in range(10):
            sink.handle_skeleton(0.0, {"a": np.zeros(3)}, {})

    producer = threading.Thread(target=produce)
    producer.start()
    producer.join(10)
    assert not producer.is_alive(), "handle() blocked while the stream was stuck"
    # the output holds 5 rows: row 0 (inside send_columns, its series not written yet) and 4 queued;
    # everything else was shed
    assert sink.dropped == 199 + 10 - 4
    assert sink.not_written_by_node() == {"forearm": 199 - 4, "skeleton": 10}
    assert sink.stats()["queued"] == 5
    assert not sink.failed  # shedding is what a live view does: not a failure
    stream.release.set()
    sink.close()
    assert stream.rows == 5
    assert stream.closed == 1
    assert "205 shed" in sink.summary()[0]


def test_lossless_output_that_cannot_keep_up_fails_instead_of_blocking():
    stream = _BlockingStream()
    sink = RerunSink(stream=stream, lossless=True, capacity=5, file_period=0.001, blueprint=False)
    outs = _rows(100)
    sink.handle(outs[0])
    assert stream.entered.wait(10)
    t0 = time.monotonic()
    for o in outs[1:]:
        sink.handle(o)
    assert time.monotonic() - t0 < 5.0, "handle() waited in a live run"
    assert sink.failed
    assert sink.dropped == 100 - 1  # every row after the first counts as not written
    stream.release.set()
    sink.close()
    assert "incomplete" in sink.summary()[0] and "could not keep up" in sink.summary()[0]


def test_replay_waits_for_room_instead_of_dropping():
    stream = _BlockingStream()
    stream.release.set()
    sink = RerunSink(stream=stream, lossless=True, replay=True, capacity=3, file_period=0.001, blueprint=False)
    for o in _rows(300, seed=5):
        sink.handle(o)
    sink.close()
    assert sink.dropped == 0 and stream.rows == 300 and not sink.failed
    assert sink.stats()["outputs"]["test stream"]["waited_s"] > 0


def test_rows_without_a_finite_device_time_are_dropped_and_counted(tmp_path):
    path = tmp_path / "nan.rrd"
    rng = np.random.default_rng(6)
    sink = RerunSink(save=path, blueprint=False)
    q = _random_quaternions(rng, 10)
    for i in range(10):
        sink.handle(_output("forearm", i, float("nan") if i in (3, 7) else 0.01 * i, q[i], rng))
    sink.close()
    assert sink.dropped == 2 and sink.stats()["errors"] == 0
    assert sink.not_written_by_node() == {"forearm": 2}
    t, got = read_rrd(path).orientations()["forearm"]
    keep = [i for i in range(10) if i not in (3, 7)]
    np.testing.assert_allclose(t, 0.01 * np.array(keep), atol=1e-9)
    np.testing.assert_allclose(got, q[keep].astype(np.float32), atol=1e-6)


def test_close_is_idempotent_and_writes_the_footer(tmp_path):
    path = tmp_path / "c.rrd"
    rng = np.random.default_rng(2)
    sink = RerunSink(save=path, blueprint=False, file_manifest=True)
    q = _random_quaternions(rng, 10)
    for i in range(10):
        sink.handle(_output("upper_arm", i, 0.01 * i, q[i], rng))
    sink.close()
    sink.close()
    assert has_footer(path) and not sink.failed
    size = path.stat().st_size
    sink.handle(_output("upper_arm", 11, 0.11, q[0], rng))  # after close: dropped, no error
    sink.close()
    assert sink.dropped == 1
    assert path.stat().st_size == size
    t, got = read_rrd(path).orientations()["upper_arm"]
    np.testing.assert_allclose(got, q.astype(np.float32), atol=1e-6)


def test_connect_to_a_closed_port_fails_at_start_naming_the_url():
    from hmcs_daemon.sinks.rerun import ViewerUnreachable

    url = grpc_url("127.0.0.1", free_port())  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(ViewerUnreachable) as err:
        RerunSink(connect=url, blueprint=False)
    assert time.monotonic() - t0 < 3.0
    assert url in str(err.value) and "rerun --port" in str(err.value)


@pytest.mark.parametrize("where", ["/proc/x.rrd", "/nonexistent-root-dir/a/b.rrd"])
def test_save_to_an_unwritable_path_fails_at_start_in_one_line(where, tmp_path):
    if where.startswith("/nonexistent") and __import__("os").geteuid() == 0:
        where = "/proc/self/nonexistent/b.rrd"  # root may create any folder: use one nobody can
    with pytest.raises(OSError) as err:
        RerunSink(save=where, blueprint=False)
    assert where in err.value.strerror and "\n" not in err.value.strerror


def test_save_to_a_full_disk_fails_at_start(tmp_path):
    """/dev/full accepts the open and fails every write (ENOSPC), as a full disk does."""
    from pathlib import Path

    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    link = tmp_path / "full.rrd"
    link.symlink_to("/dev/full")
    with pytest.raises(OSError) as err:
        RerunSink(save=link, blueprint=False)
    assert str(link) in err.value.strerror and "the disk is full" in err.value.strerror


def test_a_file_cut_short_is_not_reported_as_saved(tmp_path, monkeypatch):
    """A file that lost its end (disk full mid-run, a killed process) fails the check that runs at close."""
    from hmcs_daemon.sinks.rerun import rrd as rrd_check

    path = tmp_path / "cut.rrd"
    sink = RerunSink(save=path, blueprint=False, file_period=0.01)
    for o in _rows(50):
        sink.handle(o)
    real = rrd_check.verify_rrd

    def cut_then_verify(p, **kwargs):
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])  # what a disk that filled up mid-run leaves
        return real(p, **kwargs)

    monkeypatch.setattr("hmcs_daemon.sinks.rerun.sink.verify_rrd", cut_then_verify)
    sink.close()
    assert sink.failed
    (line,) = sink.summary()
    assert "incomplete" in line and "cut short" in line and not line.startswith("saved")
    assert real(path) is not None


def test_verify_accepts_a_complete_file(recording):
    from hmcs_daemon.sinks.rerun.rrd import verify_rrd

    assert verify_rrd(recording["path"]) is None


def test_serving_and_saving_together(tmp_path):
    path = tmp_path / "s.rrd"
    rng = np.random.default_rng(4)
    port = free_port()
    sink = RerunSink(serve=port, save=path, blueprint=False)
    assert any(f"rerun --connect {grpc_url('127.0.0.1', port)}" in m for m in sink.plan.messages)
    q = _random_quaternions(rng, 20)
    for i in range(20):
        sink.handle(_output("forearm", i, 0.01 * i, q[i], rng))
    sink.close()
    _, got = read_rrd(path).orientations()["forearm"]
    np.testing.assert_allclose(got, q.astype(np.float32), atol=1e-6)


# ---------------------------------------------------------------------------- output plan
def test_headless_with_nothing_asked_saves_and_says_how_to_open(tmp_path):
    plan = plan_outputs(env={}, fallback_dir=tmp_path)
    assert not plan.spawn and plan.connect is None and plan.serve_port is None
    assert plan.save is not None and plan.save.parent == tmp_path and plan.save.suffix == ".rrd"
    assert f"rerun {plan.save}" in plan.message


def test_spawn_without_display_falls_back_to_a_file(tmp_path, monkeypatch):
    monkeypatch.setattr("sys.platform", "linux")
    plan = plan_outputs(spawn=True, env={}, fallback_dir=tmp_path)
    assert not plan.spawn and plan.save is not None
    assert "no display" in plan.message


def test_display_spawns_and_explicit_outputs_are_kept(tmp_path, monkeypatch):
    monkeypatch.setattr("sys.platform", "linux")
    assert plan_outputs(env={"DISPLAY": ":0"}).spawn
    assert plan_outputs(env={"WAYLAND_DISPLAY": "wayland-0"}).spawn
    plan = plan_outputs(connect="rerun+http://10.0.0.2:9876/proxy", save=tmp_path / "x.rrd", env={})
    assert not plan.spawn and plan.connect and plan.save == tmp_path / "x.rrd"
    assert plan_outputs(serve=True, env={}).serve_port == 9876
    assert plan_outputs(serve=0, env={}).serve_port > 0


@pytest.mark.parametrize("kwargs", [{"connect": "http://x:1"}, {"save": "out.txt"}, {"serve": 70000}])
def test_bad_output_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        plan_outputs(env={}, **kwargs)


@pytest.mark.parametrize("kwargs", [{"capacity": 0}, {"file_period": 0}, {"flush_timeout": -1},
                                    {"diagnostics_every": 0}, {"live_pose_period": -1}])
def test_bad_sink_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        RerunSink(stream=_BlockingStream(), **kwargs)


def test_spawn_reuses_a_viewer_already_listening():
    import socket

    from hmcs_daemon.sinks.rerun import port_open, spawn_viewer

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]
        assert port_open(port)
        assert spawn_viewer(port) is None  # nothing started
    assert not port_open(port)


# ---------------------------------------------------------------------------- a readable view
def _turning(name: str, q0: np.ndarray, yaw_deg: np.ndarray) -> list[NodeOutput]:
    """Outputs of a node whose segment turns about Up by ``yaw_deg`` from ``q0``."""
    rng = np.random.default_rng(9)
    outs = []
    for i, yaw in enumerate(yaw_deg):
        q = Q.multiply(Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(yaw)), q0)
        o = _output("forearm", i, 0.01 * i, q, rng)
        o.node = name
        outs.append(o)
    return outs


def test_a_segment_reads_zero_in_the_npose_and_turns_about_the_body_axes(tmp_path):
    from hmcs_daemon.body.skeleton import npose_quaternion

    q_npose = npose_quaternion("+y")  # the body faces North: the demo's wearer
    assert np.abs(Q.to_euler_deg(q_npose)).max() > 45  # what ENU Euler angles of the N-pose read
    yaw = np.concatenate([np.zeros(50), np.linspace(0.0, 150.0, 100)])  # still, then a turn to the left
    path = tmp_path / "view.rrd"
    sink = RerunSink(save=path, blueprint=False, neutral={"forearm": (q_npose, "+y")})
    for o in _turning("forearm", q_npose, yaw):
        sink.handle(o)
    sink.close()
    rrd = read_rrd(path)
    assert "/nodes/forearm/euler" not in rrd.entities
    assert rrd.static("/nodes/forearm/rotation")["SeriesLines:names"] == [
        "forearm about forward", "forearm about left", "forearm about up"]
    _, rot = rrd.scalars("/nodes/forearm/rotation")
    np.testing.assert_allclose(rot[:50], 0.0, atol=1e-4)  # 0 / 0 / 0 in the N-pose
    np.testing.assert_allclose(rot[:, :2], 0.0, atol=1e-3)  # a turn about Up...
    np.testing.assert_allclose(rot[:, 2], yaw, atol=1e-3)  # ...is a rotation about the body's up only


def test_euler_angles_of_a_node_without_a_segment_are_continuous_past_half_turns(tmp_path):
    yaw = np.linspace(0.0, 400.0, 300)  # a turn past 180 and 360 degrees
    path = tmp_path / "turn.rrd"
    sink = RerunSink(save=path, blueprint=False)
    for o in _turning("forearm", Q.IDENTITY, yaw):
        sink.handle(o)
    sink.close()
    _, eul = read_rrd(path).scalars("/nodes/forearm/euler")
    np.testing.assert_allclose(eul[:, 2], yaw, atol=1e-3)  # no jump from 180 to -180


# ---------------------------------------------------------------------------- lazy rows, same chunks
class _CallRecorder:
    """A recording stream stand-in that keeps every call with its arrays, to compare two writers."""

    def __init__(self) -> None:
        self.calls: list = []

    def log(self, path, obj, static=False) -> None:
        self.calls.append(("log", path, repr(obj), static))

    def send_columns(self, path, indexes, columns) -> None:
        self.calls.append(("send", path, [i.as_arrow_array().to_pylist() for i in indexes],
                           [c.as_arrow_array().to_pylist() for c in columns]))


def test_lazy_rows_give_the_same_chunks_as_rows_computed_at_once():
    """The pipeline's outputs build their Euler angles and the filter's internals only when read, and
    the writer converts a chunk's at once; every chunk it sends is the one that rows with both computed
    per sample (as the pipeline did before) give, value for value."""
    import copy

    from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
    from hmcs_daemon.pipeline import NodePipeline
    from hmcs_daemon.sinks.rerun.entities import EntityWriter
    from hmcs_daemon.sinks.rerun.layout import EntityLayout
    from hmcs_daemon.simulator.scenarios import simulate

    run = simulate("arm_swing", duration=15.0, seed=3, rate=100.0)
    lazy: list = []
    for k, (role, tr) in enumerate(run.nodes.items()):
        pipe = NodePipeline(role, AdaptiveHybridFilter())
        for i in range(600):
            s = Sample(k, i, float(tr.t_dev_us[i]) * 1e-6, 50.0 + 0.01 * i, tr.gyr[i].copy(), tr.acc[i].copy(),
                       None if np.isnan(tr.mag[i]).any() else tr.mag[i].copy())
            out = pipe.process(s)
            if out is not None:
                lazy.append(out)
    from hmcs_daemon.fusion.snapshot import internals_table

    # the path under test is the one taken: the rows' internals convert as one table
    assert internals_table([o.internals for o in lazy[:20]]) is not None
    eager = []
    for o in lazy:
        e = copy.copy(o)
        e.internals = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in o.internals.items()}
        e.euler_deg = Q.euler_deg_one(o.q_segment)
        eager.append(e)
    for o in lazy:
        o.euler_deg = None  # the copies above read them: back to "not computed"
    recs = []
    for rows in (lazy, eager):
        rec = _CallRecorder()
        w = EntityWriter(rec, EntityLayout(), nodes=list(run.nodes), diagnostics_every=2)
        for a in range(0, len(rows), 250):  # several chunks
            w.add(rows[a:a + 250])
            w.write_poses()
            w.write_series()
        recs.append(rec.calls)
    assert len(recs[0]) > 40 and recs[0] == recs[1]
