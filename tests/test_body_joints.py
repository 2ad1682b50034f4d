"""Joint angles: decompositions of known relative rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.body.joints import body_angles, elbow_angles, euler_yxy, euler_zxy, shoulder_angles
from hmcs_daemon.body.skeleton import load_body, npose_quaternion
from hmcs_daemon.fusion import quaternion as Q

X, Y, Z = np.eye(3)


def rot(axis, deg):
    return Q.from_axis_angle(axis, math.radians(deg))


def chain(*parts):
    q = Q.IDENTITY
    for p in parts:
        q = Q.multiply(q, p)
    return q


def test_euler_round_trips():
    rng = np.random.default_rng(1)
    for _ in range(50):
        a, b, c = rng.uniform(-170, 170), rng.uniform(-85, 85), rng.uniform(-170, 170)
        ang = np.degrees(euler_zxy(Q.to_matrix(chain(rot(Z, a), rot(X, b), rot(Y, c)))))
        assert np.allclose(ang, [a, b, c])
        b2 = -rng.uniform(5, 175)
        ang = np.degrees(euler_yxy(Q.to_matrix(chain(rot(Y, a), rot(X, b2), rot(Y, c)))))
        assert np.allclose(ang, [a, b2, c])


@pytest.mark.parametrize("side", ["right", "left"])
def test_elbow_angles(side):
    n = npose_quaternion(30.0)  # any heading
    q_ua = chain(n, rot(Z, 40), rot(X, 10))  # some shoulder pose
    sgn = 1 if side == "right" else -1  # the left arm is the mirror image
    q_fa = chain(q_ua, rot(Z, 75), rot(X, -sgn * 8), rot(Y, sgn * 30))
    ang = elbow_angles(q_ua, q_fa, side)
    assert ang["flexion"] == pytest.approx(75) and ang["carrying"] == pytest.approx(8)
    assert ang["pronation"] == pytest.approx(30)
    assert 75 <= ang["flexion_axis"] <= 77  # unsigned long-axis angle: close to the flexion


def test_shoulder_angles():
    n = npose_quaternion("+x")
    ab = shoulder_angles(n, chain(n, rot(X, -60)), "right")  # abduction 60: distal end moves right
    assert ab["abduction"] == pytest.approx(60) and ab["flexion"] == pytest.approx(0, abs=1e-9)
    assert ab["elevation"] == pytest.approx(60) and ab["plane"] == pytest.approx(0, abs=1e-9)
    fl = shoulder_angles(n, chain(n, rot(Z, 50), rot(Y, 20)), "right")
    assert fl["flexion"] == pytest.approx(50) and fl["rotation"] == pytest.approx(20)
    assert fl["elevation"] == pytest.approx(50) and fl["plane"] == pytest.approx(90)
    rest = shoulder_angles(n, n, "right")
    assert rest["elevation"] == pytest.approx(0, abs=1e-6) and math.isnan(rest["plane"])
    left = shoulder_angles(n, chain(n, rot(X, 60)), "left")  # left abduction: distal end moves left
    assert left["abduction"] == pytest.approx(60)


def test_body_angles_for_the_arm():
    arm = load_body("arm")
    n = npose_quaternion("-y")
    q_ua = chain(n, rot(Z, 30))
    q_fa = chain(q_ua, rot(Z, 90), rot(Y, -15))
    ang = body_angles(arm, {"upper_arm": q_ua, "forearm": q_fa}, forward="-y")
    assert ang["shoulder.flexion"] == pytest.approx(30)
    assert ang["elbow.flexion"] == pytest.approx(90) and ang["elbow.pronation"] == pytest.approx(-15)
    assert not any(k.startswith("wrist") for k in ang)  # no hand node, no wrist angles


def test_knee_flexion_sign():
    body = load_body("full_body")
    n = npose_quaternion("+x")
    thigh = chain(n, rot(Z, 20))  # hip flexed 20
    shank = chain(thigh, rot(Z, -60))  # knee bent 60 (the distal end moves back)
    ang = body_angles(body, {"pelvis": n, "thigh_r": thigh, "shank_r": shank})
    assert ang["hip_r.flexion"] == pytest.approx(20) and ang["knee_r.flexion"] == pytest.approx(60)
