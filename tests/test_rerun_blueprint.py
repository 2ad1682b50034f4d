"""The default blueprint: every view shows entities the sink really logs; one panel per joint; skeleton
bones by name; host and subject prefixes."""

from __future__ import annotations

import numpy as np
import pytest
import rerun.blueprint as rrb

from drivers.sample import Sample
from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.sinks.base import NodeOutput
from hmcs_daemon.sinks.rerun import EntityLayout, RerunSink
from hmcs_daemon.sinks.rerun.blueprint import GRID_MAX, default_blueprint
from tests.rrd_reader import read_rrd

#: the internals the AHF exposes (a subset of kinds is enough: float, error, flag, vector, None)
INTERNALS = {"lambda": 1.2, "acc_error": 0.1, "mag_error": 0.4, "bias": np.zeros(3), "acc_rejected": False,
             "mag_ref": None, "mag_ref_norm": 48.0}


def _views(container) -> list:
    out = []
    for item in container.contents:
        if isinstance(item, rrb.View):
            out.append(item)
        else:
            out.extend(_views(item))
    return out


def _patterns(view) -> list[str]:
    contents = view.contents
    items = [contents] if isinstance(contents, str) else list(contents)
    return [c.replace("$origin", str(view.origin)) for c in items]


def _matches(pattern: str, entity: str) -> bool:
    p = pattern.lstrip("+ ").strip()
    if p.endswith("/**"):
        root = p[:-3]
        return entity == root or entity.startswith(root + "/") or root == ""
    return entity == p


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    path = tmp_path_factory.mktemp("bp") / "bp.rrd"
    sink = RerunSink(save=path, nodes=["upper_arm", "forearm"], file_period=0.01)
    for i in range(100):
        for name in ("upper_arm", "forearm"):
            q = Q.from_axis_angle(np.array([0.0, 1.0, 0.0]), 0.01 * i)
            s = Sample(node_id=1, seq=i, t_dev=0.01 * i, t_host=float("nan"), gyr=np.zeros(3),
                       acc=np.array([0, 0, 9.81]), mag=np.array([0.0, 20.0, -40.0]), temp=25.0)
            sink.handle(NodeOutput(node=name, segment=name, sample=s, q_sensor=q, q_segment=q,
                                   euler_deg=Q.to_euler_deg(q), internals=INTERNALS, counters={"samples": i}))
        joints = {"upper_arm": np.array([0, 0, 1.4]), "upper_arm.end": np.array([0, 0, 1.1]),
                  "forearm": np.array([0, 0, 1.1]), "forearm.end": np.array([0.25, 0, 1.1])}
        sink.handle_skeleton(0.01 * i, joints, {"elbow.flexion": 90.0, "elbow.pronation": -10.0,
                                                "shoulder.flexion": 5.0})
    sink.close()
    return read_rrd(path)


def test_every_view_shows_logged_entities(logged):
    bp = default_blueprint(EntityLayout(), ["upper_arm", "forearm"], joints={None: ["elbow", "shoulder"]})
    entities = logged.entities
    for view in _views(bp.root_container):
        included = [p for p in _patterns(view) if not p.startswith("-")]
        for pattern in included:
            if pattern.endswith("/sink/dropped"):
                continue  # logged once per counter period by the first node only; checked below
            assert any(_matches(pattern, e) for e in entities), (view.name, pattern)
    assert "/sink/dropped" in entities


def test_bones_pair_each_segment_with_its_end(logged):
    _, strips = logged.array("/world/skeleton/bones", "LineStrips3D:strips")
    # two bones per row (upper_arm -> upper_arm.end, forearm -> forearm.end), two points each
    assert strips.shape[1] == 2 * 2 * 3
    np.testing.assert_allclose(strips[0].reshape(2, 2, 3)[1], [[0, 0, 1.1], [0.25, 0, 1.1]], atol=1e-6)


def test_none_internal_is_skipped_until_known(logged):
    assert "/nodes/forearm/filter/mag_ref" not in logged.entities
    _, values = logged.scalars("/nodes/forearm/filter/values")
    np.testing.assert_allclose(values, 48.0)


def test_one_panel_per_joint_with_named_distinct_series(logged):
    bp = default_blueprint(EntityLayout(), ["upper_arm", "forearm"], joints={None: ["elbow", "shoulder"]})
    panels = [v for v in _views(bp.root_container) if str(v.name).endswith("(deg)") and "roll" not in str(v.name)]
    assert sorted(str(v.name) for v in panels) == ["elbow (deg)", "shoulder (deg)"]
    t, elbow = logged.scalars("/joints/elbow")
    np.testing.assert_allclose(elbow, [[90.0, -10.0]] * len(t))
    static = logged.static("/joints/elbow")
    assert static["SeriesLines:names"] == ["elbow flexion", "elbow pronation"]
    colors = static["SeriesLines:colors"]
    assert len(set(colors)) == len(colors) == 2


def test_host_and_subject_prefixes_reach_every_path_and_view():
    lay = EntityLayout(host="lab1", subjects={"upper_arm": "alice", "forearm": "alice"})
    assert lay.node_transform("forearm") == "/hosts/lab1/world/subjects/alice/nodes/forearm"
    assert lay.node_series("forearm", "euler") == "/hosts/lab1/subjects/alice/nodes/forearm/euler"
    assert lay.bones("alice") == "/hosts/lab1/world/subjects/alice/skeleton/bones"
    assert lay.joint_angle("elbow", "alice") == "/hosts/lab1/subjects/alice/joints/elbow"
    assert lay.sink_health("dropped") == "/hosts/lab1/sink/dropped"
    assert EntityLayout().node_transform("forearm") == "/world/nodes/forearm"
    bp = default_blueprint(lay, ["upper_arm", "forearm"], joints={"alice": ["elbow"]})
    for view in _views(bp.root_container):
        for p in _patterns(view):
            assert p.lstrip("+- ").startswith("/hosts/lab1/"), (view.name, p)
    with pytest.raises(ValueError):
        EntityLayout(host="a/b")


@pytest.mark.parametrize("n", [0, 1, 2, GRID_MAX + 2])
def test_blueprint_builds_for_any_number_of_nodes(n):
    bp = default_blueprint(EntityLayout(), [f"n{i}" for i in range(n)])
    views = _views(bp.root_container)
    assert any(isinstance(v, rrb.Spatial3DView) for v in views)
    if n:
        euler = [v for v in views if "roll, pitch, yaw" in str(v.name)]
        assert len(euler) == n


def test_bad_window_raises():
    with pytest.raises(ValueError):
        default_blueprint(EntityLayout(), ["a"], window=0)
