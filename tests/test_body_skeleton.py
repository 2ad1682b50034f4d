"""Body model: loading, validation with key paths, forward kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import REPO
from hmcs_daemon.body.skeleton import TEMPLATE_DIR, load_body, load_skeleton, npose_quaternion, skeleton_from_dict
from hmcs_daemon.errors import ConfigError
from hmcs_daemon.fusion import quaternion as Q

Z = np.array([0.0, 0.0, 1.0])


def test_templates_load_and_config_copies_match():
    arm = load_body("arm")
    assert arm.names == ["upper_arm", "forearm", "hand"]
    body = load_body("full_body")
    assert len(body.segments) == 17
    for name in ("arm", "full_body"):
        assert (REPO / "config" / "bodies" / f"{name}.toml").read_text() == (TEMPLATE_DIR / f"{name}.toml").read_text()
        load_skeleton(REPO / "config" / "bodies" / f"{name}.toml")


def test_npose_frame():
    R = Q.to_matrix(npose_quaternion("+x"))
    assert np.allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # X forward, Y up, Z right (= -y when facing +x)
    R = Q.to_matrix(npose_quaternion("+y"))
    assert np.allclose(R[:, 0], [0, 1, 0]) and np.allclose(R[:, 1], Z) and np.allclose(R[:, 2], [1, 0, 0])


def test_fk_of_a_known_pose():
    arm = load_body("arm")
    n = npose_quaternion("+x")
    # rest: the arm hangs straight down from the shoulder
    pts = arm.joint_positions({"upper_arm": n, "forearm": n})
    assert np.allclose(pts["upper_arm"], [0, 0, 1.4])
    assert np.allclose(pts["forearm"], [0, 0, 1.4 - 0.32])
    assert np.allclose(pts["hand.end"], [0, 0, 1.4 - 0.32 - 0.26 - 0.19])
    # shoulder flexed 90 deg (arm forward, +x), elbow flexed 90 deg more (forearm up)
    flex = lambda deg: Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(deg))  # about segment Z (right)
    q_ua = Q.multiply(n, flex(90))
    q_fa = Q.multiply(q_ua, flex(90))
    pts = arm.joint_positions({"upper_arm": q_ua, "forearm": q_fa})
    assert np.allclose(pts["forearm"], [0.32, 0, 1.4], atol=1e-12)
    assert np.allclose(pts["forearm.end"], [0.32, 0, 1.4 + 0.26], atol=1e-12)
    # the hand has no node: it follows the forearm
    assert np.allclose(pts["hand.end"], [0.32, 0, 1.4 + 0.26 + 0.19], atol=1e-12)
    strips = arm.line_strips({"upper_arm": q_ua, "forearm": q_fa})
    assert len(strips) == 3 and np.allclose(strips[1], [[0.32, 0, 1.4], [0.32, 0, 1.66]])


def test_fk_full_body_offsets_and_heading():
    body = load_body("full_body")
    pts = body.joint_positions({}, forward="+y")  # everything in N-pose facing north: right is +x
    assert np.allclose(pts["thigh_r"], [0.09, 0, 0.98]) and np.allclose(pts["thigh_l"], [-0.09, 0, 0.98])
    assert pts["upper_arm_r"][0] > 0.15 and pts["upper_arm_l"][0] < -0.15
    assert pts["foot_r.end"][1] > 0.15  # toes point forward (north)
    strips = body.line_strips({}, forward="+y")
    thigh = strips[body.names.index("thigh_r")]
    assert thigh.shape == (3, 3) and np.allclose(thigh[0], [0, 0, 0.98])  # from the pelvis origin to the hip


@pytest.mark.parametrize("mutate, key", [
    (lambda d: d["segments"][1].update(parent="nope"), "segments[1] (forearm).parent"),
    (lambda d: d["segments"][0].update(length=-1), "segments[0] (upper_arm).length"),
    (lambda d: d["segments"][1].update(direction=[0, 0]), "segments[1] (forearm).direction"),
    (lambda d: d["segments"][1].update(joint="knee"), "segments[1] (forearm).joint"),
    (lambda d: d["segments"][1].update(colour="red"), "segments[1].colour"),
    (lambda d: d["segments"][1].update(name="upper_arm"), "segments[1] (upper_arm).name"),
    (lambda d: d.update(root_position=[0, 1]), "root_position"),
    (lambda d: d.update(segments=[]), "segments"),
])
def test_validation_names_file_and_key(mutate, key):
    import tomllib

    d = tomllib.loads((TEMPLATE_DIR / "arm.toml").read_text())
    mutate(d)
    with pytest.raises(ConfigError) as info:
        skeleton_from_dict(d, "bodies/arm.toml")
    assert str(info.value).startswith(f"bodies/arm.toml: {key}:")


def test_load_errors(tmp_path):
    p = tmp_path / "b.toml"
    p.write_text("name = [")
    with pytest.raises(ConfigError, match="b.toml: invalid TOML"):
        load_skeleton(p)
    with pytest.raises(ConfigError, match="unknown body template 'legs'"):
        load_body("legs")
