"""Simulator ground truth: exact rates, ENU gravity and field, scenario sanity."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator import SCENARIOS, EarthField, SensorConfig, simulate
from hmcs_daemon.simulator import signals as sg
from hmcs_daemon.simulator.motion import NodeMotion, RotationChain, signal_position
from hmcs_daemon.simulator.sensors import simulate_node

QUIET = SensorConfig(gyro_noise_dps=0.0, gyro_bias_dps=(0.0, 0.0, 0.0), gyro_bias_walk_dps=0.0, accel_noise=0.0,
                     mag_noise_ut=0.0)


def _rk4(chain: RotationChain, t0: float, t1: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Integrate dq/dt = q * (0, omega) / 2 with the chain's own exact rate; returns (q_end, q_true_end)."""
    n = int(round((t1 - t0) / h))
    ts = t0 + h * np.arange(2 * n + 1) / 2.0
    q_all, w_all = chain(ts)
    q = q_all[0]

    def f(qq, w):
        return 0.5 * quat.multiply(qq, np.concatenate(([0.0], w)))

    for k in range(n):
        w0, wm, w1 = w_all[2 * k], w_all[2 * k + 1], w_all[2 * k + 2]
        k1 = f(q, w0)
        k2 = f(q + 0.5 * h * k1, wm)
        k3 = f(q + 0.5 * h * k2, wm)
        k4 = f(q + h * k3, w1)
        q = quat.normalize(q + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
    return q, q_all[-1]


@pytest.mark.parametrize("scenario,node", [("arm_swing", "forearm"), ("arm_swing", "upper_arm"),
                                           ("sudden", "node"), ("slow_rotation", "node")])
def test_integrating_the_noiseless_rate_reproduces_the_truth(scenario, node):
    from hmcs_daemon.simulator.scenarios import _build_arm_swing, _build_slow_rotation, _build_sudden

    build = {"arm_swing": _build_arm_swing, "sudden": _build_sudden, "slow_rotation": _build_slow_rotation}[scenario]
    setup = build(40.0, np.random.default_rng([0, 0]))
    chain = next(n for n in setup.nodes if n.name == node).motion.orientation
    q_end, q_true = _rk4(chain, 9.0, 29.0, 0.002)  # rest, then 19 s of motion
    assert np.degrees(quat.angle_between(q_end, q_true)) < 1e-5


def test_sampled_gyro_is_the_true_rate_its_dlpf_delay_earlier_plus_bias_and_noise_only():
    from hmcs_daemon.simulator.scenarios import _build_arm_swing

    setup = _build_arm_swing(20.0, np.random.default_rng([3, 0]))
    motion = next(n for n in setup.nodes if n.name == "forearm").motion
    t = np.arange(2000) / 100.0
    lsb = math.radians(1.0 / 16.4)  # 2000 dps range
    for cfg, delay in ((3, 4.8e-3), (0, 0.98e-3), (6, 18.6e-3)):
        tr = simulate_node(motion, t, replace(QUIET, dlpf_cfg=cfg), EarthField(), np.random.default_rng(0))
        # with no noise and no bias the reading is the true rate `delay` earlier, up to quantisation
        _, w_then = motion.orientation(np.maximum(t - delay, 0.0))
        assert np.max(np.abs(tr.gyr - w_then)) <= 0.5 * lsb + 1e-12
        # and not the rate at the timestamp: the arm's rate changes by far more than a count in 5 ms
        assert np.max(np.abs(tr.gyr - tr.omega)) > 20 * lsb


def test_the_gyroscope_sensitivity_tolerance_scales_and_mixes_the_rate_within_the_datasheet():
    from hmcs_daemon.simulator.sensors import GYRO_SENSITIVITY_TOLERANCE

    t = np.arange(1000) / 100.0
    rate = math.radians(300.0)
    spin = NodeMotion(RotationChain([(np.array([0.0, 0.0, 1.0]), sg.Linear(rate))]))
    exact = simulate_node(spin, t, QUIET, EarthField(), np.random.default_rng(5))
    scales, mixes = [], []
    for seed in range(40):
        tr = simulate_node(spin, t, replace(QUIET, **GYRO_SENSITIVITY_TOLERANCE), EarthField(),
                           np.random.default_rng(seed))
        # every other reading is the same draw as without the tolerance
        assert np.array_equal(tr.acc_counts, exact.acc_counts) and np.array_equal(tr.mag_counts, exact.mag_counts)
        w = tr.gyr[-1]
        scales.append(w[2] / rate - 1.0)
        mixes.extend(w[:2] / rate)
    scales, mixes = np.array(scales), np.array(mixes)
    assert np.all(np.abs(scales) <= 0.03 + 1e-3) and np.all(np.abs(mixes) <= 0.02 + 1e-3)
    assert 0.005 < scales.std() < 0.015 and 0.003 < mixes.std() < 0.01  # three sigma at the tolerance
    assert np.max(np.abs(exact.gyr[-1] - [0.0, 0.0, rate])) < math.radians(0.1)


def test_an_unknown_dlpf_setting_is_refused():
    with pytest.raises(ValueError, match="dlpf_cfg"):
        SensorConfig(dlpf_cfg=7)


def test_level_sensor_facing_north_reads_gravity_up_and_the_enu_field():
    earth = EarthField(strength=48.0, dip=64.0)
    t = np.arange(400) / 100.0
    tr = simulate_node(NodeMotion(RotationChain([quat.IDENTITY])), t, QUIET, earth, np.random.default_rng(0))
    assert np.allclose(tr.acc, [0.0, 0.0, 9.80665], atol=0.003)
    mag = tr.mag[~np.isnan(tr.mag[:, 0])]
    d = math.radians(64.0)
    assert np.allclose(mag, [0.0, 48.0 * math.cos(d), -48.0 * math.sin(d)], atol=0.1)
    # turned 90 deg counter-clockwise (body x now points North): the field lies along body +x
    q90 = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.pi / 2)
    tr = simulate_node(NodeMotion(RotationChain([q90])), t, QUIET, earth, np.random.default_rng(0))
    mag = tr.mag[~np.isnan(tr.mag[:, 0])]
    assert np.allclose(mag, [48.0 * math.cos(d), 0.0, -48.0 * math.sin(d)], atol=0.1)


def test_specific_force_includes_linear_acceleration_in_the_body_frame():
    t = np.arange(300) / 100.0
    # 1 m amplitude along East at 0.5 Hz: a = -A w^2 sin(w t)
    w = 2 * math.pi * 0.5
    pos = signal_position(sg.Sine(1.0, 0.5), None, None)
    q90 = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.pi / 2)  # body y points West
    tr = simulate_node(NodeMotion(RotationChain([q90]), pos), t, QUIET, EarthField(), np.random.default_rng(0))
    a_east = -w * w * np.sin(w * t)
    assert np.allclose(tr.lin_acc[:, 0], a_east, atol=1e-4)
    # the reading shows the acceleration the DLPF's 4.9 ms earlier (DLPF_CFG 3)
    a_read = -w * w * np.sin(w * np.maximum(t - 4.9e-3, 0.0))
    assert np.allclose(tr.acc[:, 1], -a_read, atol=0.003)  # East is body -y
    assert np.allclose(tr.acc[:, 2], 9.80665, atol=0.003)


def test_arm_swing_exposes_segments_and_elbow_angle_consistently():
    r = simulate("arm_swing", duration=30, seed=1)
    up, fo = r.nodes["upper_arm"], r.nodes["forearm"]
    assert up.segment_q is not None and fo.segment_q is not None
    rel = quat.multiply(quat.conjugate(up.segment_q), fo.segment_q)
    # the relative rotation's angle is the elbow flexion combined with pronation, at least the flexion
    ang = quat.angle_between(rel, np.broadcast_to(quat.IDENTITY, rel.shape))
    assert np.all(ang >= r.extra["elbow_angle"] - 1e-9)
    w = np.degrees(np.linalg.norm(fo.omega, axis=1))
    assert 200.0 < w.max() < 400.0  # realistic arm speeds
    assert np.all(w[: int(9.9 * r.rate)] < 1e-9)  # still during the convergence window


def test_arm_demo_rests_in_the_exact_npose_facing_north_then_swings_like_arm_swing():
    demo = simulate("arm_demo", duration=40, seed=0)
    swing = simulate("arm_swing", duration=40, seed=0)
    rest = demo.t < 10.0
    for name in ("upper_arm", "forearm"):
        seg = demo.nodes[name].segment_q
        # identity = arm hanging straight down, wearer facing North: the N-pose
        assert np.degrees(quat.angle_between(seg[rest], quat.IDENTITY)).max() < 1e-6
        assert np.all(np.linalg.norm(demo.nodes[name].omega[rest], axis=1) < 1e-9)
        w = np.degrees(np.linalg.norm(demo.nodes[name].omega, axis=1))
        assert 150.0 < w.max() < 400.0
        # the sensors are mounted as in arm_swing, and the swing has the same shape
        mount = quat.multiply(quat.conjugate(seg), demo.nodes[name].q)
        assert np.allclose(np.abs(np.sum(mount * mount[0], axis=1)), 1.0)
        w_swing = np.degrees(np.linalg.norm(swing.nodes[name].omega, axis=1))
        assert abs(np.percentile(w, 90) - np.percentile(w_swing, 90)) < 0.15 * np.percentile(w_swing, 90)
    assert np.all(demo.extra["elbow_angle"][rest] == 0.0)
    assert np.degrees(demo.extra["elbow_angle"]).max() > 60.0
    assert not SCENARIOS["arm_demo"].benchmark and SCENARIOS["arm_swing"].benchmark


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_every_scenario_is_still_during_its_convergence_window(name):
    """Still for the convergence window (or the shorter ``still_time`` a scenario states)."""
    r = simulate(name, duration=max(20.0, SCENARIOS[name].duration_s if name == "six_pose" else 20.0), seed=0)
    n = int(SCENARIOS[name].still_time * r.rate) - 1
    assert SCENARIOS[name].still_time >= 2.0
    for tr in r.nodes.values():
        assert np.all(np.linalg.norm(tr.omega[:n], axis=1) < 1e-9)
        assert np.all(np.linalg.norm(tr.lin_acc[:n], axis=1) < 1e-6)
        assert tr.q.shape == (len(tr), 4) and np.allclose(np.linalg.norm(tr.q, axis=1), 1.0)


def test_static_magnetic_disturbs_the_field_by_several_times_earth_and_overflows():
    r = simulate("static_magnetic", seed=0)
    tr = r.nodes["node"]
    norm = np.linalg.norm(tr.mag, axis=1)
    assert np.nanmax(norm) > 2.0 * r.earth.strength
    assert np.any((tr.flags & 0x02) != 0)  # at least one -4096 overflow
    calm = r.t < 14.0
    assert np.nanmax(np.abs(norm[calm] - r.earth.strength)) < 2.0


def test_bad_arguments_raise_value_error():
    with pytest.raises(ValueError):
        simulate("nope")
    with pytest.raises(ValueError):
        simulate("static", duration=1.0)
    with pytest.raises(ValueError):
        SensorConfig(gyro_range_dps=300)
    with pytest.raises(ValueError):
        EarthField(strength=-1.0)
