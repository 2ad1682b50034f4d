"""N-pose / T-pose sensor-to-segment alignment and the heading reset."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.body.alignment import (calibrate_pose, heading_of_axis, load_alignment, mean_quaternion,
                                        save_alignment)
from hmcs_daemon.body.joints import elbow_angles
from hmcs_daemon.body.skeleton import load_body, npose_quaternion
from hmcs_daemon.errors import CalibrationError
from hmcs_daemon.fusion import quaternion as Q

ARM = load_body("arm")
SEGMENTS = {"ua": "upper_arm", "fa": "forearm"}
# true mountings (segment frame in the sensor frame): arbitrary, not near any axis
Q_SB = {"ua": Q.normalize(np.array([0.8, 0.3, -0.4, 0.2])), "fa": Q.normalize(np.array([0.3, -0.7, 0.1, 0.6]))}


def noisy_window(q_gs, rng, n=200, noise_deg=0.5, sway_deg=0.8):
    """n samples of q_GS around ``q_gs``: white orientation noise plus a slow sway."""
    t = np.arange(n) / 100.0
    sway = np.radians(sway_deg) * np.stack((np.sin(2 * np.pi * 0.3 * t), np.cos(2 * np.pi * 0.2 * t), 0 * t), -1)
    noise = rng.normal(scale=np.radians(noise_deg), size=(n, 3))
    return Q.multiply(Q.from_rotation_vector(sway + noise), q_gs)


def windows_for(pose, subject_yaw_deg, rng, yaw_offsets=None):
    """q_GS windows of the arm held in ``pose`` by a subject facing ``subject_yaw_deg``."""
    out = {}
    for node, seg in SEGMENTS.items():
        q_gb = ARM.calibration_pose(seg, pose, subject_yaw_deg)
        q_gs = Q.multiply(q_gb, Q.conjugate(Q_SB[node]))
        if yaw_offsets:  # 6-axis fusion: each node sees the world turned by its own yaw
            q_gs = Q.multiply(Q.from_axis_angle(np.array([0, 0, 1.0]), math.radians(yaw_offsets[node])), q_gs)
        out[node] = noisy_window(q_gs, rng)
    return out


def test_mean_quaternion_sign_consistency():
    q = Q.from_euler(0.2, -0.1, 1.0)
    qs = np.stack([q, -q, q, -q])
    m, spread = mean_quaternion(qs)
    assert Q.angle_between(m, q) < 1e-9 and spread < 1e-6


@pytest.mark.parametrize("pose", ["npose", "tpose"])
def test_recovers_mounting_within_one_degree(pose):
    rng = np.random.default_rng(11)
    al = calibrate_pose(windows_for(pose, 70.0, rng), SEGMENTS, ARM, pose=pose, forward="+x", subject_yaw_deg=70.0)
    for node in SEGMENTS:
        err = math.degrees(Q.angle_between(al.nodes[node].q_sb, Q_SB[node]))
        assert err < 1.0, (node, err)


def test_heading_from_a_declared_sensor_axis():
    rng = np.random.default_rng(12)
    yaw = -120.0
    wins = windows_for("npose", yaw, rng)
    # which sensor axis of "ua" points forward? Use the one closest to the segment's X; make it exact
    # by declaring the segment's forward in sensor coordinates through a mounting whose X is a sensor axis
    q_sb = Q.multiply(Q.from_axis_angle(np.array([1.0, 0, 0]), 0.7), Q.IDENTITY)  # segment X = sensor +x
    q_gb = ARM.calibration_pose("upper_arm", "npose", yaw)
    wins["ua"] = noisy_window(Q.multiply(q_gb, Q.conjugate(q_sb)), rng)
    al = calibrate_pose(wins, SEGMENTS, ARM, forward="+y", reference="ua", forward_axes={"ua": "+x"})
    assert math.degrees(Q.angle_between(al.nodes["ua"].q_sb, q_sb)) < 1.0
    assert math.degrees(Q.angle_between(al.nodes["fa"].q_sb, Q_SB["fa"])) < 1.0
    # after the heading reset the subject faces +y: both segments are in the N-pose facing +y
    for node in SEGMENTS:
        q_gb_now = al.apply(node, mean_quaternion(wins[node])[0])
        assert math.degrees(Q.angle_between(q_gb_now, npose_quaternion("+y"))) < 1.0


def test_per_node_heading_for_six_axis_fusion():
    rng = np.random.default_rng(13)
    yaw = 15.0
    # both sensors mounted with +y forward (segment X = sensor y), rolled differently about it
    mounts = {"ua": Q.from_matrix(np.column_stack(([0, 1, 0], [0, 0, 1], [1, 0, 0]))),
              "fa": Q.multiply(Q.from_axis_angle(np.array([0, 1.0, 0]), 0.5),
                               Q.from_matrix(np.column_stack(([0, 1, 0], [0, 0, 1], [1, 0, 0]))))}
    offsets = {"ua": 40.0, "fa": -100.0}  # each 6-axis filter has its own arbitrary yaw
    wins = {}
    for node, seg in SEGMENTS.items():
        q_gs = Q.multiply(ARM.calibration_pose(seg, "npose", yaw), Q.conjugate(mounts[node]))
        q_gs = Q.multiply(Q.from_axis_angle(np.array([0, 0, 1.0]), math.radians(offsets[node])), q_gs)
        wins[node] = noisy_window(q_gs, rng)
    al = calibrate_pose(wins, SEGMENTS, ARM, heading="per_node", forward_axes={"ua": "+y", "fa": "+y"})
    for node in SEGMENTS:
        assert math.degrees(Q.angle_between(al.nodes[node].q_sb, mounts[node])) < 1.0
    # a later elbow flexion of 60 deg, seen by each filter in its own yawed world, reads 60 deg
    q_ua = ARM.calibration_pose("upper_arm", "npose", yaw)
    q_fa = Q.multiply(q_ua, Q.from_axis_angle(np.array([0, 0, 1.0]), math.radians(60)))
    seen = {}
    for node, q_gb in (("ua", q_ua), ("fa", q_fa)):
        q_gs = Q.multiply(q_gb, Q.conjugate(mounts[node]))
        seen[node] = Q.multiply(Q.from_axis_angle(np.array([0, 0, 1.0]), math.radians(offsets[node])), q_gs)
    ang = elbow_angles(al.apply("ua", seen["ua"]), al.apply("fa", seen["fa"]))
    assert ang["flexion"] == pytest.approx(60, abs=1.0)


def test_refusals():
    rng = np.random.default_rng(14)
    wins = windows_for("npose", 0.0, rng)
    moving = dict(wins)
    moving["fa"] = Q.multiply(Q.from_axis_angle(np.array([1.0, 0, 0]), np.linspace(0, 0.3, 200)), wins["fa"][0])
    with pytest.raises(CalibrationError, match="'fa' moved during the npose"):
        calibrate_pose(moving, SEGMENTS, ARM, subject_yaw_deg=0.0)
    with pytest.raises(CalibrationError, match="no segment"):
        calibrate_pose(wins, {"ua": "upper_arm"}, ARM, subject_yaw_deg=0.0)
    with pytest.raises(CalibrationError, match="no segment 'thigh_r'"):
        calibrate_pose(wins, {"ua": "upper_arm", "fa": "thigh_r"}, ARM, subject_yaw_deg=0.0)
    # a declared forward axis that points vertically
    q = Q.from_axis_angle(np.array([0, 1.0, 0]), math.pi / 2)  # sensor +x -> world down
    with pytest.raises(CalibrationError, match="vertically"):
        heading_of_axis(q, "+x")


def test_file_round_trip_and_heading_reset(tmp_path):
    rng = np.random.default_rng(15)
    al = calibrate_pose(windows_for("npose", 33.0, rng), SEGMENTS, ARM, subject_yaw_deg=33.0)
    back = load_alignment(save_alignment(al, tmp_path / "session.toml"))
    assert back.pose == "npose" and back.body == "arm" and set(back.nodes) == set(SEGMENTS)
    for node in SEGMENTS:
        assert np.allclose(back.nodes[node].q_sb, al.nodes[node].q_sb)
        assert np.allclose(back.nodes[node].q_h, al.nodes[node].q_h)
        assert back.nodes[node].segment == SEGMENTS[node]
    q = Q.from_euler(0.1, 0.2, 0.3)
    turned = back.heading_reset(90.0)
    yaw_before = Q.to_euler(back.apply("ua", q))[2]
    yaw_after = Q.to_euler(turned.apply("ua", q))[2]
    assert math.degrees((yaw_after - yaw_before) % (2 * math.pi)) == pytest.approx(90.0)
    (tmp_path / "bad.toml").write_text("schema_version = 1\n[nodes.ua]\nsegment = 'x'\n")
    with pytest.raises(CalibrationError, match="bad.toml: nodes.ua"):
        load_alignment(tmp_path / "bad.toml")
