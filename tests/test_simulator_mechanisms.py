"""The mechanism scenarios: each one really contains the effect it is named after, with exact truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.chips import mpu6050
from hmcs_daemon.cli.main import main
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator import SCENARIOS, simulate
from hmcs_daemon.simulator.mechanisms import MAGNET_MOMENT, MECHANISM_SCENARIOS, dipole_field_ut

NAMES = [s.name for s in MECHANISM_SCENARIOS]


def _rate_dps(tr) -> np.ndarray:
    return np.degrees(np.linalg.norm(tr.omega, axis=1))


def test_every_mechanism_is_a_registered_benchmark_scenario_that_varies_with_the_seed():
    assert len(NAMES) == len(set(NAMES)) >= 10
    for name in NAMES:
        assert SCENARIOS[name].benchmark and SCENARIOS[name].convergence_s == 10.0
    a = simulate("magnetic_motion", duration=20.0, seed=1).nodes["node"]
    b = simulate("magnetic_motion", duration=20.0, seed=1).nodes["node"]
    c = simulate("magnetic_motion", duration=20.0, seed=2).nodes["node"]
    assert np.array_equal(a.gyr_counts, b.gyr_counts) and np.array_equal(a.q, b.q)
    assert not np.allclose(a.q, c.q, atol=1e-3)  # the motion itself, not only the noise
    assert SCENARIOS["attached_magnet_3cm"].group == SCENARIOS["attached_magnet_5cm"].group == "attached_magnet"
    assert SCENARIOS["gyro_bias_rest"].group == "gyro_bias" and SCENARIOS["running_pocket"].group == "running"


@pytest.mark.parametrize("name", NAMES)
def test_truth_rate_integrates_to_truth_orientation(name):
    """The exact body rate is consistent with the exact orientation (a midpoint step of 1 ms)."""
    r = simulate(name, duration=25.0, seed=3, rate=1000.0)
    tr = r.nodes["node"]
    dt = 1.0 / r.rate
    mid = 0.5 * (tr.omega[:-1] + tr.omega[1:])
    q_pred = quat.multiply(tr.q[:-1], quat.from_rotation_vector(mid * dt))
    err = np.degrees(quat.angle_between(q_pred, tr.q[1:]))
    # the midpoint rule's own error over 1 ms, even through 12.5 Hz foot-strike jolts: far below 0.01 deg
    assert np.max(err) < 0.002, name
    # every scenario starts at rest
    assert np.max(_rate_dps(tr)[: int(1.5 * r.rate)]) < 1e-6


def test_gyro_clipping_flicks_exceed_the_500_dps_range_and_clip():
    r = simulate("gyro_clipping", seed=0)
    tr = r.nodes["node"]
    assert tr.config.gyro_range_dps == 500 and (tr.fs >> 2) & 0x3 == mpu6050.gyro_fs_sel(500)
    w = _rate_dps(tr)
    assert 700.0 <= w.max() <= 900.0 * 1.05
    counts = np.abs(tr.gyr_counts.astype(int))
    clipped = np.any(counts >= 32767, axis=1)
    assert clipped.sum() >= 20
    # where it clips, the measured rate on that axis falls short of the truth by up to hundreds of deg/s
    true_axis = np.degrees(np.abs(tr.omega))
    meas_axis = np.degrees(np.abs(tr.gyr))
    short = (true_axis - meas_axis)[clipped].max()
    assert short > 150.0
    assert np.all(meas_axis <= 500.5)
    # flicks come back within range: the rate stays under full scale most of the time
    assert clipped.mean() < 0.1


def test_fast_spin_holds_300_to_400_dps_for_long_spins_each_way():
    r = simulate("fast_spin", seed=4)
    tr = r.nodes["node"]
    w = _rate_dps(tr)
    fast = (w > 290.0) & (w < 420.0)
    assert fast.sum() / r.rate > 30.0  # two spins of about 16 s at full rate
    # the plateau is constant to within the wobble
    plateau = w[fast]
    assert 300.0 * 0.97 <= np.median(plateau) <= 400.0 * 1.03
    # one each way: the earth-frame rate's vertical component changes sign
    w_earth = quat.rotate(tr.q, tr.omega)
    vert = w_earth[fast, 2]
    assert (vert > 0).any() and (vert < 0).any()
    assert np.max(np.degrees(np.abs(tr.gyr))) < 2000.0  # within the default range: no clipping here


@pytest.mark.parametrize("name", ["running", "running_pocket"])
def test_running_has_steps_impacts_and_mostly_non_gravity_acceleration(name):
    r = simulate(name, seed=5)
    tr = r.nodes["node"]
    assert r.duration >= 120.0
    run = r.t >= 13.0
    a_norm = np.linalg.norm(tr.acc, axis=1)
    g = mpu6050.STANDARD_GRAVITY
    off = np.abs(a_norm[run] - g) > 0.1 * g
    assert off.mean() > 0.5  # an accelerometer-norm test flags most running samples
    assert a_norm[run].max() > 2.0 * g  # foot-strike impacts
    # the step rate is the dominant frequency of the vertical specific force
    x = a_norm[run] - a_norm[run].mean()
    f = np.fft.rfftfreq(x.shape[0], 1.0 / r.rate)
    peak = f[np.argmax(np.abs(np.fft.rfft(x)))]
    if name == "running":
        assert 2.5 <= peak <= 3.1
    else:  # in the pocket the thigh's swing dominates (a harmonic of the stride); it turns fast
        assert _rate_dps(tr).max() > 250.0
    # the runner goes round the course: the heading turns through more than a full lap's worth
    yaw = np.unwrap(quat.to_euler(tr.q)[:, 2])
    assert abs(yaw[-1] - yaw[0]) > math.radians(300)


def test_magnetic_motion_disturbs_the_field_while_the_node_moves():
    r = simulate("magnetic_motion", seed=6)
    tr = r.nodes["node"]
    norm = np.linalg.norm(tr.mag, axis=1)
    have = ~np.isnan(norm)
    disturbed = have & (np.abs(norm - r.earth.strength) > 0.2 * r.earth.strength)
    moving = _rate_dps(tr) > 20.0
    assert (disturbed & moving).sum() / r.rate > 15.0
    assert (have & ~disturbed & (r.t > 10.0)).sum() / r.rate > 10.0  # and clean stretches between


@pytest.mark.parametrize("name", ["gyro_bias_rest", "gyro_bias_moving"])
def test_large_uncalibrated_gyro_bias(name):
    r = simulate(name, duration=30.0, seed=7)
    tr = r.nodes["node"]
    bias_dps = np.degrees(tr.gyro_bias[0])
    big = np.abs(bias_dps)
    assert 4.5 <= big.max() <= 5.5 and np.sort(big)[1] <= 1.0
    measured = np.degrees(np.mean(tr.gyr - tr.omega, axis=0))
    assert np.allclose(measured, bias_dps, atol=0.1)
    w = _rate_dps(tr)
    if name == "gyro_bias_rest":
        assert w.max() == 0.0
    else:
        assert w[r.t > 4.0].mean() > 10.0  # moving from just after power-on


def test_dipole_field_magnitudes():
    m = MAGNET_MOMENT * np.array([0.0, 0.0, 1.0])
    axial = dipole_field_ut(m, [0.0, 0.0, 0.01])
    side = dipole_field_ut(m, [0.01, 0.0, 0.0])
    assert np.allclose(axial, [0.0, 0.0, 650.0], rtol=1e-3)  # 2 mu0 m / (4 pi r^3)
    assert np.allclose(side, [0.0, 0.0, -325.0], rtol=1e-3)
    assert np.linalg.norm(dipole_field_ut(m, [0.0, 0.05, 0.0])) == pytest.approx(325.0 / 125.0, rel=1e-3)
    with pytest.raises(ValueError):
        dipole_field_ut(m, [0.0, 0.0, 0.0])


@pytest.mark.parametrize("name,r_m", [("attached_magnet_2cm", 0.02), ("attached_magnet_5cm", 0.05)])
def test_attached_magnet_offset_is_fixed_in_the_body_and_turns_in_the_earth_frame(name, r_m):
    r = simulate(name, seed=8)
    tr = r.nodes["node"]
    have = ~np.isnan(tr.mag[:, 0])
    # what the magnetometer sees beyond the Earth field, in the body frame (noise 0.2 uT rms)
    resid = tr.mag - quat.rotate_inverse(tr.q, np.broadcast_to(r.earth.vector, tr.q.shape[:1] + (3,)))
    before = have & (r.t < 19.9)
    after = have & (r.t > 22.0)
    assert np.sqrt(np.mean(resid[before] ** 2)) < 0.5
    offset = np.median(resid[after], axis=0)
    size = np.linalg.norm(offset)
    lo = 1e-7 * MAGNET_MOMENT / r_m**3 * 1e6
    assert 0.9 * lo <= size <= 2.1 * lo
    assert np.allclose(offset, r.extra["magnet_offset_ut"][-1], atol=0.3)
    assert np.std(resid[after], axis=0).max() < 0.5  # constant in the body frame
    # ... so in the earth frame it turns with the node: its direction sweeps widely
    earth_dirs = quat.rotate(tr.q[after], np.broadcast_to(offset, (after.sum(), 3))) / size
    assert np.degrees(np.arccos(np.clip(earth_dirs @ earth_dirs.mean(axis=0) / np.linalg.norm(
        earth_dirs.mean(axis=0)), -1, 1))).max() > 45.0


def test_indoor_field_direction_varies_2_deg_rms_along_a_slow_path():
    r = simulate("indoor_field", seed=9)
    tr = r.nodes["node"]
    assert _rate_dps(tr).max() < 32.0  # slow motion
    have = ~np.isnan(tr.mag[:, 0])
    b_earth = quat.rotate(tr.q[have], tr.mag[have])  # the measured field in the earth frame
    b0 = r.earth.vector
    ang = np.degrees(np.arccos(np.clip(b_earth @ b0 / (np.linalg.norm(b_earth, axis=1) * np.linalg.norm(b0)),
                                       -1, 1)))
    rms = np.sqrt(np.mean(ang ** 2))
    assert 1.6 <= rms <= 2.5  # 2 deg by construction, plus the magnetometer noise
    # the variation comes from moving through space: the node travels metres
    assert ang.max() > 3.0


def test_simulate_cli_writes_a_mechanism_scenario(tmp_path, capsys):
    assert main(["simulate", "gyro_clipping", "-o", str(tmp_path), "--duration", "15", "--seed", "1"]) == 0
    assert "gyro_clipping_node.bin" in capsys.readouterr().out
    assert (tmp_path / "gyro_clipping_node_truth.csv").exists()
