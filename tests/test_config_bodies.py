"""Several bodies (subjects) in one config: ``[[bodies]]``, each with its own nodes, alignment and joint
angles; the ``[body]`` table stays one body; every mistake names the key path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.sample import Sample
from hmcs_daemon import config
from hmcs_daemon.body.alignment import Alignment, NodeAlignment, save_alignment
from hmcs_daemon.errors import ConfigError
from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.sinks.base import NodeOutput, Sink
from hmcs_daemon.subjects import all_bones, body_trackers


def node(name: str, segment: str = "") -> str:
    seg = f'segment = "{segment}"\n' if segment else ""
    return f'[[nodes]]\nname = "{name}"\ntransport = "sim://{name}"\n{seg}'


TWO_SUBJECTS = (node("a_upper", "upper_arm") + node("a_fore", "forearm") + node("b_upper", "upper_arm")
                + node("b_fore", "forearm") + node("prop")
                + '[[bodies]]\nname = "alice"\nmodel = "arm"\nnodes = ["a_upper", "a_fore"]\nforward = "+y"\n'
                  'align_window_s = [1, 2]\n'
                + '[[bodies]]\nname = "bob"\nmodel = "arm"\nnodes = ["b_upper", "b_fore"]\nforward = "-x"\n'
                  'pose = "tpose"\n')


def load(tmp_path: Path, text: str) -> config.Config:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return config.load(p)


def test_body_table_is_one_unnamed_body(tmp_path):
    cfg = load(tmp_path, node("upper", "upper_arm") + node("prop") + '[body]\nmodel = "arm"\n')
    assert len(cfg.bodies) == 1 and cfg.body is cfg.bodies[0]
    assert cfg.body.name == "" and cfg.body.nodes == ("upper",)  # the nodes naming a segment
    assert cfg.body_of("upper") is cfg.body and cfg.body_of("prop") is None
    assert cfg.subject_of("upper") == ""
    assert load(tmp_path, node("x")).bodies == () and load(tmp_path, node("x")).body is None


def test_two_subjects(tmp_path):
    cfg = load(tmp_path, TWO_SUBJECTS)
    alice, bob = cfg.bodies
    assert (alice.name, alice.nodes, alice.forward, alice.align_window_s) == ("alice", ("a_upper", "a_fore"), "+y",
                                                                             (1.0, 2.0))
    assert (bob.name, bob.nodes, bob.forward, bob.pose) == ("bob", ("b_upper", "b_fore"), "-x", "tpose")
    assert cfg.body_of("b_fore") is bob and cfg.subject_of("a_upper") == "alice" and cfg.subject_of("prop") == ""
    with pytest.raises(ValueError, match="2 bodies"):
        cfg.body  # code written for one body must say which
    # each node's start-up alignment uses its own body's pose settings
    from hmcs_daemon.pipeline import pipeline_from_config

    pa = pipeline_from_config(cfg.node("a_fore"), cfg)
    assert pa.startup_aligner is not None and pa.startup_aligner.forward == "+y"
    assert pipeline_from_config(cfg.node("b_fore"), cfg).startup_aligner is None  # bob has no window
    assert pipeline_from_config(cfg.node("prop"), cfg).startup_aligner is None


@pytest.mark.parametrize("edit, key, words", [
    (lambda t: t.replace('nodes = ["b_upper", "b_fore"]', 'nodes = ["b_upper", "a_fore"]'),
     r"bodies\[1\]\.nodes\[1\]", "one body only (bodies[0] lists 'a_fore'"),
    (lambda t: t.replace('nodes = ["b_upper", "b_fore"]', 'nodes = ["b_upper", "b_fore", "b_upper"]'),
     r"bodies\[1\]\.nodes\[2\]", "this body lists 'b_upper'"),
    (lambda t: t.replace('nodes = ["b_upper", "b_fore"]', 'nodes = ["b_upper", "nobody"]'),
     r"bodies\[1\]\.nodes\[1\]", "the name of a [[nodes]] table"),
    (lambda t: t.replace('name = "bob"', 'name = "alice"'), r"bodies\[1\]\.name", "unique name (bodies[0]"),
    (lambda t: t.replace('name = "bob"\n', ''), r"bodies\[1\]\.name", "required key is missing"),
    (lambda t: t.replace('name = "bob"', 'name = "bob smith"'), r"bodies\[1\]\.name", "letters, digits"),
    (lambda t: t.replace('nodes = ["b_upper", "b_fore"]\n', ''), r"bodies\[1\]\.nodes", "required key is missing"),
    (lambda t: t.replace('nodes = ["b_upper", "b_fore"]', 'nodes = []'), r"bodies\[1\]\.nodes", "non-empty"),
    (lambda t: t.replace('nodes = ["b_upper", "b_fore"]', 'nodes = ["b_upper"]'), r"nodes\[3\]\.segment",
     "listed in the nodes of one of the [[bodies]]"),
    (lambda t: t.replace('nodes = ["b_upper", "b_fore"]', 'nodes = ["b_upper", "b_fore", "prop"]'),
     r"nodes\[4\]\.segment", "bodies[1].nodes[2] lists it"),
    (lambda t: t.replace('name = "b_fore"\ntransport = "sim://b_fore"\nsegment = "forearm"',
                         'name = "b_fore"\ntransport = "sim://b_fore"\nsegment = "upper_arm"'),
     r"nodes\[3\]\.segment", "one node per segment of bodies[1] (nodes[2]"),
    (lambda t: t.replace('name = "b_fore"\ntransport = "sim://b_fore"\nsegment = "forearm"',
                         'name = "b_fore"\ntransport = "sim://b_fore"\nsegment = "pelvis"'),
     r"nodes\[3\]\.segment", "a segment of body 'arm'"),
    (lambda t: t.replace('pose = "tpose"', 'pose = "apose"'), r"bodies\[1\]\.pose", "npose"),
    (lambda t: t.replace('pose = "tpose"', 'pose = "tpose"\nalignment = "missing.toml"'),
     r"bodies\[1\]\.alignment", "an existing alignment file"),
    (lambda t: t.replace('pose = "tpose"', 'pose = "tpose"\nsubjects = 2'), r"bodies\[1\]\.subjects", "unknown key"),
    (lambda t: t + '[body]\nmodel = "arm"\n', r"body:", "not both"),
    (lambda t: "bodies = 3\n" + t.split("[[bodies]]")[0], r"bodies:", "array of \\[\\[bodies\\]\\] tables"),
])
def test_bodies_errors_name_the_key(tmp_path, edit, key, words):
    with pytest.raises(ConfigError) as info:
        load(tmp_path, edit(TWO_SUBJECTS))
    msg = str(info.value)
    assert "c.toml" in msg
    import re

    assert re.search(key, msg), msg
    assert re.search(words if words.startswith("array") else re.escape(words), msg), msg


def test_each_body_takes_its_own_alignment_file(tmp_path):
    """Each body's file is read for that body's nodes only."""
    ident = np.array([1.0, 0, 0, 0])
    turn = Q.from_axis_angle(np.array([0, 0, 1.0]), np.pi / 2)
    save_alignment(Alignment({"a_upper": NodeAlignment("upper_arm", ident, turn),
                              "b_upper": NodeAlignment("upper_arm", ident, ident)}), tmp_path / "alice.toml")
    save_alignment(Alignment({"b_upper": NodeAlignment("upper_arm", turn, ident)}), tmp_path / "bob.toml")
    text = (TWO_SUBJECTS.replace('forward = "+y"\n', 'forward = "+y"\nalignment = "alice.toml"\n')
            .replace('pose = "tpose"\n', 'pose = "tpose"\nalignment = "bob.toml"\n'))
    from hmcs_daemon.cli.run import build_pipelines
    from hmcs_daemon.pipeline import load_alignment_for

    cfg = load(tmp_path, text)
    al = load_alignment_for(cfg)
    assert sorted(al) == ["a_upper", "b_upper"]
    assert np.allclose(al["b_upper"].q_h, turn)  # from bob's file, not alice's
    pipes = build_pipelines(cfg)
    assert pipes["a_upper"].aligner is not None and pipes["b_upper"].aligner is not None
    assert pipes["a_fore"].aligner is None and pipes["prop"].aligner is None
    assert np.allclose(pipes["a_upper"].aligner(ident), turn)


class Skel(Sink):
    def __init__(self):
        self.calls = []

    def handle(self, out):
        pass

    def handle_skeleton(self, t_dev, joints, angles, subject=""):
        self.calls.append((subject, t_dev, sorted(joints), angles))


def test_one_tracker_per_subject_with_its_own_joint_angles(tmp_path):
    cfg = load(tmp_path, TWO_SUBJECTS)
    sink = Skel()
    trackers = body_trackers(cfg, [sink], period_s=0.0, time_base="device")
    assert [t.subject for t in trackers] == ["alice", "bob"]
    assert ("forearm", "forearm.end") in all_bones(trackers) and len(all_bones(trackers)) == 3  # once each
    # alice's elbow bent 90 degrees, bob's straight
    flex = {"alice": np.radians(90.0), "bob": 0.0}
    seg_of = {n.name: n.segment for n in cfg.nodes}
    for i in range(5):
        t = 0.01 * i
        for name in ("a_upper", "a_fore", "b_upper", "b_fore", "prop"):
            body = cfg.body_of(name)
            seg = seg_of[name]
            if body is None:
                q = np.array([1.0, 0, 0, 0])
            else:
                from hmcs_daemon.body.skeleton import load_body

                q = load_body("arm").calibration_pose(seg, "npose", body.forward)
                if seg == "forearm":
                    q = Q.multiply(Q.from_axis_angle(np.array([1.0, 0, 0]) if body.forward == "+y"
                                                     else np.array([0, 1.0, 0]), -flex[body.name]), q)
            s = Sample(node_id=1, seq=i, t_dev=t, t_host=t, gyr=np.zeros(3), acc=np.zeros(3), mag=None)
            out = NodeOutput(node=name, segment=seg, sample=s, q_sensor=q, q_segment=q, euler_deg=np.zeros(3),
                             counters={"aligned": 1})
            for tr in trackers:
                tr.handle(out)
    subjects = {c[0] for c in sink.calls}
    assert subjects == {"alice", "bob"}
    last = {c[0]: c for c in sink.calls if "elbow.flexion" in c[3]}
    assert abs(abs(last["alice"][3]["elbow.flexion"]) - 90.0) < 1.0, last["alice"][3]
    assert abs(last["bob"][3]["elbow.flexion"]) < 1.0, last["bob"][3]
    assert all("prop" not in " ".join(c[2]) for c in sink.calls)


def test_rerun_sink_logs_each_subject_under_its_prefix(tmp_path):
    from hmcs_daemon.sinks.rerun import RerunSink
    from tests.rrd_reader import read_rrd

    path = tmp_path / "two.rrd"
    sink = RerunSink(save=path, nodes=["a_upper"], bones=[("upper_arm", "forearm")])
    assert sink.wait_ready(60)
    for i in range(20):
        for subject, x in (("alice", 0.0), ("bob", 1.0)):
            joints = {"upper_arm": np.array([x, 0, 1.4]), "forearm": np.array([x, 0, 1.1])}
            sink.handle_skeleton(0.01 * i, joints, {"elbow.flexion": 10.0 * (x + 1)}, subject=subject)
    sink.close()
    rrd = read_rrd(path)
    for subject, x in (("alice", 0.0), ("bob", 1.0)):
        t, v = rrd.scalars(f"/subjects/{subject}/joints/elbow")  # one entity per joint
        assert len(t) == 20 and np.allclose(v, 10.0 * (x + 1))
        assert f"/world/subjects/{subject}/skeleton/joints" in rrd.entities
    assert "/world/skeleton/joints" not in rrd.entities


def test_shipped_two_subject_config():
    from tests.conftest import REPO

    cfg = config.load(REPO / "config" / "two_subjects.toml")
    assert [b.name for b in cfg.bodies] == ["alice", "bob"]
    assert cfg.subject_of("bob_forearm") == "bob" and cfg.bodies[0].nodes == ("alice_upper_arm", "alice_forearm")
