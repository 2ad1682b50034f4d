"""Behaviour specific to the baselines (GDA, HF, EKF) and the shared input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import common
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion.ekf import QuaternionEKF
from hmcs_daemon.fusion.gda import GradientDescentFilter
from hmcs_daemon.fusion.hf import HybridFilter

G = np.array([0.0, 0.0, 9.80665])
B = np.array([0.0, 24.0, -41.0])
POSE = quat.from_euler(-0.5, 0.3, -1.2)
BASELINES = [GradientDescentFilter, HybridFilter, QuaternionEKF]


def _meas(q):
    return quat.rotate_inverse(q, G), quat.rotate_inverse(q, B)


# ------------------------------------------------------------------------------------ common.py
def test_check_vector():
    assert np.array_equal(common.check_vector([1, 2, 3]), [1.0, 2.0, 3.0])
    assert common.check_vector(None) is None
    assert common.check_vector([0, 0, 0]) is None
    assert np.array_equal(common.check_vector([0, 0, 0], allow_zero=True), np.zeros(3))
    for bad in ([np.nan, 0, 1], [np.inf, 0, 1], [1, 2], [[1, 2, 3]], "abc", object()):
        assert common.check_vector(bad) is None
    assert common.check_vector([0, 0, 9.8], limit=10.0) is None  # 98 % of full scale
    assert common.check_vector([0, 0, 9.7], limit=10.0) is not None
    assert common.check_vector([0, -9.8, 0], limit=10.0) is None


def test_resolve_dt_policy():
    assert common.resolve_dt(None, 100.0, 0.5) == (0.01, False)
    assert common.resolve_dt(0.02, 100.0, 0.5) == (0.02, False)
    for bad in (0.0, -1.0, float("nan"), float("-inf"), "x"):
        assert common.resolve_dt(bad, 100.0, 0.5) == (0.01, True)
    assert common.resolve_dt(3.0, 100.0, 0.5) == (0.5, True)
    assert common.resolve_dt(float("inf"), 100.0, 0.5) == (0.5, True)


def test_validators_name_the_parameter():
    assert common.positive("gain", 2) == 2.0
    for fn, bad in ((common.positive, 0.0), (common.positive, True), (common.non_negative, -1e-9),
                    (common.non_negative, float("nan")), (common.positive, "1x")):
        with pytest.raises(ValueError, match="gain"):
            fn("gain", bad)
    with pytest.raises(ValueError, match="k"):
        common.in_range("k", 1.5, 0.0, 1.0)
    with pytest.raises(ValueError, match="ref"):
        common.vector3("ref", [0, 0, 0], nonzero=True)
    with pytest.raises(ValueError, match="q0"):
        common.unit_quaternion("q0", [0, 0, 0, 0])
    q = quat.normalize(np.array([0.3, -0.2, 0.9, 0.1]))
    assert np.array_equal(common.unit_quaternion("q", q), q)  # already unit: bit-exact
    with pytest.raises(ValueError, match="speed"):
        common.reject_unknown("hf", {"speed": 1})
    common.reject_unknown("hf", {})


# ----------------------------------------------------------------------------- dt policy in use
@pytest.mark.parametrize("cls", BASELINES)
def test_dt_policy_in_filters(cls):
    acc, mag = _meas(POSE)
    gyr = np.array([0.2, -0.1, 0.4])

    def one(dt, **kw):
        f = cls(sample_rate=100.0, q0=POSE, **kw)
        q = f.update(gyr, acc, mag, dt)
        return q, f.internals["dt_replaced"]

    nominal, flag = one(None)
    assert not flag
    assert np.array_equal(nominal, one(0.01)[0])
    for bad in (0.0, -0.3, float("nan")):
        q, flag = one(bad)
        assert flag and np.array_equal(q, nominal)
    q, flag = one(10.0, max_dt=0.2)
    assert flag and np.array_equal(q, one(0.2, max_dt=0.2)[0])


@pytest.mark.parametrize("cls", BASELINES)
def test_first_sample_initialises_from_acc_mag(cls):
    acc, mag = _meas(POSE)
    f = cls(sample_rate=100.0)
    assert not f.internals["initialized"]
    q = f.update(np.zeros(3), acc, mag)
    assert np.degrees(quat.angle_between(q, POSE)) < 1e-6
    assert f.internals["initialized"]


# ------------------------------------------------------------------------------------------ GDA
def test_gda_without_zeta_keeps_its_bias():
    bias0 = np.radians([0.1, 0.2, 0.3])
    f = GradientDescentFilter(q0=POSE, bias0=bias0)
    acc, mag = _meas(POSE)
    for _ in range(100):
        f.update(bias0 + 0.05, acc, mag)
    assert np.array_equal(f.internals["bias"], bias0)


def test_gda_one_step_follows_the_normalised_gradient():
    """A zero-rate step moves the quaternion by beta * dt along the unit gradient before
    renormalisation; the gradient's radial part moves no rotation, so the angle moved is at most
    2 * beta * dt, and close to it."""
    err = quat.multiply(quat.from_axis_angle([1.0, 0.0, 0.0], 0.3), POSE)
    acc, mag = _meas(POSE)
    f = GradientDescentFilter(q0=err, beta=0.5)
    q = f.update(np.zeros(3), acc, mag, 0.01)
    moved = quat.angle_between(q, err)
    assert 0.8 * 2.0 * 0.5 * 0.01 < moved <= 2.0 * 0.5 * 0.01 + 1e-12
    assert quat.angle_between(q, POSE) < quat.angle_between(err, POSE)


# ------------------------------------------------------------------------------------------- HF
@pytest.mark.parametrize("iterations", [3, 6])
def test_hf_joint_gauss_newton_solves_the_attitude(iterations):
    """With k = 1 the output is the acc/mag solution itself: the joint Gauss-Newton reaches the true
    pose (noise-free data) from a 10 degree error in a few iterations."""
    start = quat.multiply(quat.from_axis_angle([0.3, -0.7, 0.6], math.radians(10.0)), POSE)
    acc, mag = _meas(POSE)
    f = HybridFilter(q0=start, k=1.0, zeta=0.0, iterations=iterations, decouple_heading=False)
    q = f.update(np.zeros(3), acc, mag, 0.01)
    assert quat.angle_between(q, POSE) < (1e-6 if iterations == 6 else 1e-3)


@pytest.mark.parametrize("angle_deg", [10.0, 120.0, 179.0])
def test_hf_decoupled_solution_converges(angle_deg):
    """The default solve (heading about the estimate's Up, inclination towards the accelerometer)
    lands on the true pose. (A tilted estimate misreads heading by about tan(dip) x tilt, so the first
    step from a generic error can turn the wrong way: the bound allows for it.)"""
    start = quat.multiply(quat.from_axis_angle([0.3, -0.7, 0.6], math.radians(angle_deg)), POSE)
    acc, mag = _meas(POSE)
    f = HybridFilter(q0=start, k=1.0, zeta=0.0)
    q = f.update(np.zeros(3), acc, mag, 0.01)
    assert f.internals["acc_error"] > 0.0 and f.internals["mag_error"] > 0.0
    assert f.internals["acc_error"] <= math.radians(angle_deg) + 1e-9
    errors = [quat.angle_between(q, POSE)]
    for _ in range(300):
        q = f.update(np.zeros(3), acc, mag, 0.01)
        errors.append(quat.angle_between(q, POSE))
    assert errors[-1] < 1e-9
    assert max(errors) < math.radians(angle_deg) * 2.5


def test_hf_decoupled_magnetometer_moves_heading_only():
    """A field pulled off North by a magnet turns the estimate about Up only."""
    acc, _ = _meas(POSE)
    bent = quat.rotate_inverse(POSE, quat.rotate(quat.from_axis_angle([1.0, 0.0, 1.0], 0.5), B))
    f = HybridFilter(q0=POSE, k=1.0, zeta=0.0)
    q = f.update(np.zeros(3), acc, bent, 0.01)
    up = quat.rotate_inverse(q, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(up, acc / np.linalg.norm(acc), atol=1e-12)
    assert quat.angle_between(q, POSE) > 0.01  # and it did turn


def test_hf_six_axis_corrects_inclination_only():
    start = quat.multiply(quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(8.0)), POSE)
    acc, _ = _meas(POSE)
    f = HybridFilter(q0=start, k=1.0, zeta=0.0, iterations=5, decouple_heading=False)
    q = f.update(np.zeros(3), acc, None, 0.01)
    up = quat.rotate_inverse(q, [0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(min(1.0, up @ (acc / np.linalg.norm(acc))))) < 1e-4
    # the correction is the smallest rotation: the rotation between start and q has no component about Up
    d = quat.to_rotation_vector(quat.multiply(q, quat.conjugate(start)))
    assert abs(d[2]) < 1e-9


def test_hf_field_parallel_to_gravity_corrects_inclination():
    """At a magnetic pole the field carries no heading: the normal matrix is singular and the step
    falls back to the accelerometer alone."""
    acc = quat.rotate_inverse(POSE, G)
    mag = quat.rotate_inverse(POSE, [0.0, 0.0, -50.0])
    start = quat.multiply(quat.from_axis_angle([0.0, 1.0, 0.0], math.radians(5.0)), POSE)
    f = HybridFilter(q0=start, k=1.0, iterations=4, decouple_heading=False)
    q = f.update(np.zeros(3), acc, mag, 0.01)
    assert np.all(np.isfinite(q))
    up = quat.rotate_inverse(q, [0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(min(1.0, up @ (acc / np.linalg.norm(acc))))) < 1e-3


def test_hf_with_k_zero_is_gyro_integration():
    acc, mag = _meas(POSE)
    w = np.array([0.4, 0.1, -0.3])
    f = HybridFilter(q0=POSE, k=0.0)
    for _ in range(100):
        f.update(w, acc, mag, 0.01)
    assert np.array_equal(f.internals["bias"], np.zeros(3))
    truth = POSE
    for _ in range(100):
        truth = quat.multiply(truth, quat.from_rotation_vector(w * 0.01))
    assert quat.angle_between(f.quaternion, truth) < 1e-5


# ------------------------------------------------------------------------------------------ EKF
def test_ekf_learns_the_geomagnetic_reference():
    acc, mag = _meas(POSE)
    f = QuaternionEKF()
    f.update(np.zeros(3), acc, mag)
    np.testing.assert_allclose(f.internals["mag_ref"], B, atol=1e-9)


def test_ekf_given_reference_is_used():
    acc, mag = _meas(POSE)
    f = QuaternionEKF(mag_ref=[0.0, 24.0, -41.0], q0=POSE)
    for _ in range(200):
        f.update(np.zeros(3), acc, mag)
    assert np.degrees(quat.angle_between(f.quaternion, POSE)) < 1e-6
    np.testing.assert_array_equal(f.internals["mag_ref"], B)


def test_ekf_covariance_stays_symmetric_positive_definite():
    rng = np.random.default_rng(3)
    f = QuaternionEKF(q0=POSE)
    acc, mag = _meas(POSE)
    for i in range(500):
        a = acc + rng.normal(0, 0.3, 3) if i % 7 else np.full(3, np.nan)
        m = mag + rng.normal(0, 1.0, 3) if i % 5 else None
        f.update(rng.normal(0, 0.01, 3), a, m, 0.01)
    P = f.state["P"]
    np.testing.assert_array_equal(P, P.T)
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.all(f.internals["angle_std"] < 0.1)  # shrank from angle_std0


def test_ekf_without_bias_state_keeps_bias():
    f = QuaternionEKF(q0=POSE, estimate_bias=False, bias0=[0.01, 0.0, 0.0])
    acc, mag = _meas(POSE)
    for _ in range(300):
        f.update([0.03, 0.0, 0.0], acc, mag)
    assert np.array_equal(f.internals["bias"], [0.01, 0.0, 0.0])


def test_ekf_reinitialises_after_lasting_disagreement():
    acc, mag = _meas(POSE)
    flipped = quat.multiply(quat.from_axis_angle([1.0, 2.0, 2.0], math.pi), POSE)
    f = QuaternionEKF(q0=flipped, angle_std0=1e-3, recovery_time=2.0)
    seen = False
    for i in range(300):
        f.update(np.zeros(3), acc, mag, 0.01)
        seen = seen or f.internals["reinit"]
        if seen:
            break
    assert seen and 1.9 < (i + 1) * 0.01 < 2.2
    assert np.degrees(quat.angle_between(f.quaternion, POSE)) < 1e-6


# -------------------------------------------------------------------------------- speed benchmark
def test_bench_speed_runs_and_reports(tmp_path, capsys):
    """The benchmark tool runs from the checkout and prints Table 2 (tiny sizes: no timing claims)."""
    import importlib.util
    import json

    from pathlib import Path

    tool = Path(__file__).resolve().parents[1] / "tools" / "bench_speed.py"
    spec = importlib.util.spec_from_file_location("bench_speed", tool)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "speed.json"
    assert mod.main(["--samples", "100", "--batch", "200", "--repeat", "1", "--fuse-rows", "300",
                     "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| EKF | python |" in text and "| GDA | python |" in text and "| HF | python |" in text
    data = json.loads(out.read_text())
    for name in ("hf", "ekf", "gda", "ahf", "ahf_paper"):
        assert data["per_sample_us"][name] > 0.0
    assert "AHF (paper's filter) / EKF (python) = " in text and "AHF (defaults, extensions on) / EKF" in text
    assert data["fuse"]["rows"] == 300 and data["fuse"]["cpu_s"] > 0.0 and "hmcs fuse, 3e+02 rows" in text


# ------------------------------------------------------------------------------- real data (BROAD)
def _broad_total_rmse_deg(est, ref, movement):
    ok = movement & ~np.isnan(ref[:, 0])
    e = quat.multiply(est[ok], quat.conjugate(ref[ok]))
    return math.degrees(math.sqrt(np.mean((2.0 * np.arccos(np.clip(np.abs(e[:, 0]), 0.0, 1.0))) ** 2)))


def test_gda_c_variant_reproduces_broad_published_madgwick(shared_dir):
    """BROAD (Laidig et al. 2021, CC BY 4.0) trial 01: the dataset's README lists Madgwick (beta 0.12,
    MadgwickAHRS.c) at 2.31 deg total RMSE; the "c" variant reproduces it and the paper variant
    (the ``ahrs`` package's equations) differs."""
    d = np.load(shared_dir / "datasets" / "broad" / "01_undisturbed_slow_rotation_A.npz")
    fs = float(d["sampling_rate"])
    movement = d["movement"].astype(bool)
    out = {}
    for variant in ("c", "paper"):
        f = GradientDescentFilter(sample_rate=fs, beta=0.12, variant=variant)
        est = f.update_batch(d["imu_gyr"], d["imu_acc"], d["imu_mag"], 1.0 / fs)
        out[variant] = _broad_total_rmse_deg(est, d["opt_quat"], movement)
    assert out["c"] == pytest.approx(2.31, abs=0.01)
    assert abs(out["paper"] - out["c"]) > 0.3
