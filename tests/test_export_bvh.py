"""BVH export: read back by the independent ``bvh`` parser, rotations composed in channel order equal our
skeleton's segments and the simulated elbow."""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.body.joints import elbow_angles
from hmcs_daemon.body.skeleton import load_body, npose_quaternion
from hmcs_daemon.cli.main import main
from hmcs_daemon.export.bvh import BvhWriter, channel_values, hierarchy
from hmcs_daemon.export.frames import bvh_from_enu, opensim_from_enu
from hmcs_daemon.fusion import quaternion as Q
from tests.export_helpers import read_sto, simulate_arm, truth_at

bvh = pytest.importorskip("bvh", reason="the bvh package (an independent BVH reader) is not installed")

AXES = {"X": np.array([1.0, 0, 0]), "Y": np.array([0, 1.0, 0]), "Z": np.array([0, 0, 1.0])}


def compose(channels: list[str], values) -> np.ndarray:
    """Rotation (4,) of a joint's rotation channels, intrinsic in the order listed (BVH's rule)."""
    q = np.array([1.0, 0, 0, 0])
    for name, v in zip(channels, values):
        if name.endswith("rotation"):
            q = Q.multiply(q, Q.from_axis_angle(AXES[name[0]], np.radians(v)))
    return q


def global_rotations(mocap, frame: int) -> dict[str, np.ndarray]:
    """Every joint's global BVH rotation at ``frame``, composed down the chain."""
    out: dict[str, np.ndarray] = {}
    for j in mocap.get_joints_names():
        ch = mocap.joint_channels(j)
        local = compose(ch, mocap.frame_joint_channels(frame, j, ch))
        parent = mocap.joint_parent(j)
        out[j] = local if parent is None else Q.multiply(out[parent.name], local)
    return out


def segments_from_bvh(mocap, forward: str) -> dict[str, np.ndarray]:
    """Segment-to-ENU orientations (N, 4) per joint: ``q_GB = q_VG^-1 G q_VG q_N`` (docs of hmcs_daemon.export.bvh)."""
    q_vg = bvh_from_enu(forward)
    C = Q.multiply(q_vg, npose_quaternion(forward))
    frames = [global_rotations(mocap, i) for i in range(mocap.nframes)]
    return {j: np.array([Q.multiply(Q.multiply(Q.conjugate(q_vg), f[j]), C) for f in frames])
            for j in mocap.get_joints_names()}


def test_hand_worked_elbow_flexion_is_a_rotation_about_the_bvh_lateral_axis(tmp_path):
    # facing North, the forearm flexed 90 deg (distal end forward): Rz(90) in the segment frame (Z = right);
    # BVH X is the subject's left, so the forearm's channels read Xrotation = -90
    arm = load_body("arm")
    q_n = npose_quaternion("+y")
    flexed = Q.multiply(q_n, Q.from_axis_angle(np.array([0, 0, 1.0]), np.pi / 2))
    vals = channel_values(arm, {"upper_arm": q_n[None], "forearm": flexed[None]}, "+y")[0]
    # root position (the shoulder at 1.4 m up), root ZYX, forearm ZYX, hand ZYX
    assert np.allclose(vals[:3], [0, 1.4, 0])
    assert np.allclose(vals[3:6], 0, atol=1e-9)
    assert np.allclose(vals[6:9], [0, 0, -90])
    assert np.allclose(vals[9:], 0, atol=1e-9)  # the hand has no node: it follows the forearm
    text = hierarchy(arm, "+y")
    # offsets: the N-pose bones hanging down (-Y), in metres
    mocap = bvh.Bvh(text + "MOTION\nFrames: 1\nFrame Time: 0.01\n" + " ".join(map(str, vals)) + "\n")
    assert mocap.get_joints_names() == ["upper_arm", "forearm", "hand"]
    assert np.allclose(mocap.joint_offset("forearm"), [0, -0.32, 0]) and np.allclose(mocap.joint_offset("hand"), [0, -0.26, 0])
    g = global_rotations(mocap, 0)
    assert np.allclose(Q.rotate(g["forearm"], [0, -1.0, 0]), [0, 0, 1.0])  # the forearm points forward (+Z)


def test_lost_pace_frames_are_held_so_frame_k_stays_at_k_over_rate(tmp_path):
    arm = load_body("arm")
    q = np.repeat(npose_quaternion("+x")[None], 4, axis=0)
    q[2] = Q.multiply(q[2], Q.from_axis_angle(np.array([0, 0, 1.0]), 0.5))
    w = BvhWriter(tmp_path / "a.bvh", arm, 100.0, "+x")
    w.write(np.array([1.00, 1.01, 1.04, 1.05]), {"upper_arm": q})
    w.close()
    mocap = bvh.Bvh((tmp_path / "a.bvh").read_text())
    assert mocap.nframes == 6 and mocap.frame_time == pytest.approx(0.01)
    rows = [mocap.frame_joint_channels(i, "upper_arm", ["Xrotation"])[0] for i in range(6)]
    assert rows[2] == rows[3] == rows[1] and rows[4] != rows[1]


@pytest.mark.slow
def test_bvh_export_matches_our_skeleton_and_the_simulated_elbow(tmp_path):
    sim = tmp_path / "sim"
    result, cfg = simulate_arm(sim, duration=20.0)
    out = tmp_path / "out"
    # both from one pass
    assert main(["export", str(sim), "--config", str(cfg), "--to", "bvh", "--to", "opensense", "-o", str(out), "-q"]) == 0
    mocap = bvh.Bvh((out / "arm.bvh").read_text())
    assert mocap.get_joints_names() == ["upper_arm", "forearm", "hand"]
    assert mocap.frame_time == pytest.approx(0.01)
    # our skeleton's segments for the same source, from the .sto export (cells q_OG q_GB)
    t, cols = read_sto(out / "arm_orientations.sto")
    assert mocap.nframes == len(t) and np.allclose(np.diff(t), 0.01)
    q_go = Q.conjugate(opensim_from_enu("+y"))
    ours = {"upper_arm": Q.multiply(q_go, cols["humerus_r_imu"]), "forearm": Q.multiply(q_go, cols["radius_r_imu"])}
    got = segments_from_bvh(mocap, "+y")
    for seg in ours:
        d = np.degrees(Q.angle_between(got[seg], ours[seg]))
        assert d.max() < 1e-3, (seg, d.max())
    assert np.degrees(Q.angle_between(got["hand"], got["forearm"])).max() < 1e-3
    # the BVH's joints, placed by its offsets and rotations, are where the Rerun view draws our skeleton
    arm = load_body("arm")
    q_vg = bvh_from_enu("+y")
    for i in range(0, mocap.nframes, 97):
        g = global_rotations(mocap, i)
        pos = {"upper_arm": np.array(mocap.frame_joint_channels(i, "upper_arm", ["Xposition", "Yposition", "Zposition"]))}
        for j in ("forearm", "hand"):
            parent = mocap.joint_parent(j).name
            pos[j] = pos[parent] + Q.rotate(g[parent], np.array(mocap.joint_offset(j)))
        drawn = arm.joint_positions({k: v[i] for k, v in ours.items()}, "+y")
        for j in pos:
            assert np.allclose(pos[j], Q.rotate(q_vg, drawn[j]), atol=2e-5), (i, j)
    # against the simulator's truth: the elbow's rotation since the N-pose, whole and as flexion
    moving = t >= 10.0
    assert moving.sum() > 800
    rel = Q.multiply(Q.conjugate(got["upper_arm"]), got["forearm"])
    rel_truth = Q.multiply(Q.conjugate(truth_at(result, t, "upper_arm")), truth_at(result, t, "forearm"))
    err = np.degrees(Q.angle_between(rel, rel_truth))
    flex = elbow_angles(got["upper_arm"], got["forearm"], "right")["flexion"]
    truth = truth_at(result, t, "elbow_deg")
    rms_rot = float(np.sqrt(np.mean(err[moving] ** 2)))
    rms_flex = float(np.sqrt(np.mean((flex[moving] - truth[moving]) ** 2)))
    print(f"BVH elbow rotation since the N-pose vs truth: RMS {rms_rot:.2f} deg; flexion RMS {rms_flex:.2f} deg")
    assert np.ptp(truth[moving]) > 60
    assert rms_rot < 2.0 and rms_flex < 2.0


def test_full_body_hierarchy_reads_back_to_our_skeleton(tmp_path):
    """The 17-segment template (offsets from the pelvis for the thighs, branches at the chest): random
    segment orientations written and read back give our segments and our joint positions."""
    full = load_body("full_body")
    rng = np.random.default_rng(11)
    n = 5
    driven = [s.name for s in full.segments if s.name not in ("hand_l", "foot_r")]  # two follow their parent
    qs = {k: Q.normalize(rng.normal(size=(n, 4))) for k in driven}
    w = BvhWriter(tmp_path / "f.bvh", full, 60.0, "-x")
    w.write(np.arange(n) / 60.0, qs)
    w.close()
    mocap = bvh.Bvh((tmp_path / "f.bvh").read_text())
    assert sorted(mocap.get_joints_names()) == sorted(full.names) and mocap.nframes == n
    got = segments_from_bvh(mocap, "-x")
    q_vg = bvh_from_enu("-x")
    for i in range(n):
        resolved = full.resolve({k: v[i] for k, v in qs.items()}, "-x")
        for seg in full.names:
            assert np.degrees(Q.angle_between(got[seg][i], resolved[seg])) < 1e-3, seg
        g = global_rotations(mocap, i)
        pos = {}
        for j in mocap.get_joints_names():  # parents come first in a BVH
            parent = mocap.joint_parent(j)
            pos[j] = (np.array(mocap.frame_joint_channels(i, j, ["Xposition", "Yposition", "Zposition"]))
                      if parent is None else pos[parent.name] + Q.rotate(g[parent.name], np.array(mocap.joint_offset(j))))
        drawn = full.joint_positions({k: v[i] for k, v in qs.items()}, "-x")
        for j in pos:
            assert np.allclose(pos[j], Q.rotate(q_vg, drawn[j]), atol=2e-5), j
