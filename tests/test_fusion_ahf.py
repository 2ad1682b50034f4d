"""Adaptive Hybrid Filter: behaviour every user relies on, over both backends (compiled and Python)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hmcs_daemon.fusion import accel, ahf, create
from hmcs_daemon.fusion import quaternion as Q
from tests.ahf_backends import BACKENDS

RATE = 100.0
DT = 1.0 / RATE
G = 9.81
#: ENU field of 50 uT at 60 deg dip (magnetic north = +y)
FIELD = 50.0 * np.array([0.0, math.cos(math.radians(60.0)), -math.sin(math.radians(60.0))])


@pytest.fixture(params=BACKENDS)
def backend(request) -> str:
    return request.param


def make(backend: str, **kw) -> ahf.AdaptiveHybridFilter:
    return ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw)


def sensors(q: np.ndarray, omega: np.ndarray, rng: np.random.Generator | None = None, lin_acc=None,
            field=FIELD, gyr_noise=0.0, acc_noise=0.0, mag_noise=0.0):
    """Ideal (optionally noisy) body-frame readings for orientations ``q`` (N, 4), rates (N, 3)."""
    n = q.shape[0]
    f = np.array([0.0, 0.0, G]) + (0.0 if lin_acc is None else lin_acc)
    acc = Q.rotate_inverse(q, np.broadcast_to(f, (n, 3)))
    mag = Q.rotate_inverse(q, np.broadcast_to(field, (n, 3)))
    gyr = np.array(omega, dtype=float, copy=True)
    if rng is not None:
        gyr = gyr + rng.normal(0, gyr_noise, gyr.shape)
        acc = acc + rng.normal(0, acc_noise, acc.shape)
        mag = mag + rng.normal(0, mag_noise, mag.shape)
    return gyr, acc, mag


def constant_rate(q0, omega, n):
    """Orientations (N, 4) under a constant body rate: ``q0 * exp(t omega / 2)``."""
    t = np.arange(n) * DT
    return Q.multiply(q0, Q.from_rotation_vector(t[:, None] * np.asarray(omega)[None, :]))


def wavy_motion(n, rng, instantaneous=False):
    """A smooth random motion: orientations (N, 4) and exact body rates (N, 3).

    The rate of sample ``i`` is the mean body rate over the step that ends at it (the rotation from
    ``q[i-1]`` to ``q[i]`` over ``DT``), the convention the filter integrates by default and what a
    rate-integrating gyroscope behind a low-pass delivers; ``instantaneous=True`` gives the rate at
    the sample's instant instead (point samples, as the simulator makes them)."""
    t = np.arange(n) * DT
    amp = rng.uniform(0.3, 1.0, 3)
    freq = rng.uniform(0.2, 0.8, 3)
    phase = rng.uniform(0, 2 * np.pi, 3)
    ang = amp * np.sin(2 * np.pi * freq * t[:, None] + phase)  # roll, pitch, yaw
    q = Q.from_euler(ang[:, 0], ang[:, 1], ang[:, 2])
    # body rate from the quaternion derivative (central differences of an analytic signal, fine step)
    h = 1e-5
    tp, tm = t + h, t - h
    qp = Q.from_euler(*(amp * np.sin(2 * np.pi * freq * tp[:, None] + phase)).T)
    qm = Q.from_euler(*(amp * np.sin(2 * np.pi * freq * tm[:, None] + phase)).T)
    qdot = (qp - qm) / (2 * h)
    omega = 2.0 * Q.multiply(Q.conjugate(q), qdot)[:, 1:]
    if not instantaneous:
        omega[1:] = Q.to_rotation_vector(Q.multiply(Q.conjugate(q[:-1]), q[1:])) / DT
    return q, omega


def run(f, gyr, acc, mag=None):
    return np.array([f.update(gyr[i], acc[i], None if mag is None else mag[i]) for i in range(len(gyr))])


def err_deg(q, q_true):
    return np.degrees(Q.angle_between(q, q_true))


# ---- the paper's maths -------------------------------------------------------------------------------

def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)  # also off the unit sphere: the prediction is homogeneous in q
        r = rng.normal(size=3)
        J = np.array(ahf.jacobian(q, r))
        num = np.empty((3, 4))
        h = 1e-6
        for j in range(4):
            dq = np.zeros(4)
            dq[j] = h
            num[:, j] = (np.array(ahf.predict(q + dq, r)) - np.array(ahf.predict(q - dq, r))) / (2 * h)
        np.testing.assert_allclose(J, num, atol=1e-7)


def test_prediction_is_body_frame_reference():
    rng = np.random.default_rng(1)
    q = Q.normalize(rng.normal(size=4))
    r = rng.normal(size=3)
    np.testing.assert_allclose(ahf.predict(q, r), Q.rotate_inverse(q, r), atol=1e-12)


def test_gauss_newton_step_points_to_the_measurement():
    """Subtracting the step from q moves q toward the orientation that explains the readings."""
    q_true = Q.from_euler(0.2, -0.4, 1.0)
    q = Q.multiply(q_true, Q.from_rotation_vector([0.05, -0.03, 0.04]))
    a = Q.rotate_inverse(q_true, [0, 0, 1.0])
    m = Q.rotate_inverse(q_true, FIELD / 50.0)
    up = FIELD[2] / 50.0
    ref_m = (0.0, math.sqrt(1 - up * up), up)
    step = np.array(ahf.gauss_newton_direction(tuple(q), [(0, 0, 1.0), ref_m], [tuple(a), tuple(m)],
                                               [1.0, 1.0], 1e-9))
    q_new = Q.normalize(q - step)
    assert err_deg(q_new, q_true) < 0.05 * err_deg(q, q_true)


# ---- behaviour ------------------------------------------------------------------------------------------

def test_holds_a_static_pose(backend):
    rng = np.random.default_rng(2)
    q0 = Q.from_euler(0.4, -0.3, 2.0)
    n = 1500
    qt = np.tile(q0, (n, 1))
    gyr, acc, mag = sensors(qt, np.zeros((n, 3)), rng, gyr_noise=0.001, acc_noise=0.03, mag_noise=0.2)
    q = run(make(backend), gyr, acc, mag)
    assert err_deg(q[0], q0) < 2.0  # initialised from the first sample
    assert err_deg(q[200:], qt[200:]).max() < 0.6


@pytest.mark.parametrize("angle_deg, axis", [(90.0, [1, 0, 0]), (180.0, [0, 0, 1]), (180.0, [0, 1, 0])])
def test_converges_from_a_large_initial_error(backend, angle_deg, axis):
    rng = np.random.default_rng(3)
    q0 = Q.from_euler(0.1, 0.2, -0.5)
    n = 900
    qt = np.tile(q0, (n, 1))
    gyr, acc, mag = sensors(qt, np.zeros((n, 3)), rng, gyr_noise=0.001, acc_noise=0.03, mag_noise=0.2)
    f = make(backend, continuous=False, recovery_time=3.0)
    f.update(gyr[0], acc[0], mag[0])
    s = f.state
    s["q"] = Q.multiply(q0, Q.from_axis_angle(axis, math.radians(angle_deg)))
    f.state = s
    assert err_deg(f.quaternion, q0) > angle_deg - 1
    q = run(f, gyr[1:], acc[1:], mag[1:])
    assert err_deg(q[-100:], qt[-100:]).max() < 1.0


def test_converges_through_the_gauss_newton_step_when_gain_allows(backend):
    """With the paper's lambda range and no re-initialisation, the step itself removes a 90 deg error."""
    q0 = Q.from_euler(0.1, 0.2, -0.5)
    n = 300
    qt = np.tile(q0, (n, 1))
    gyr, acc, mag = sensors(qt, np.zeros((n, 3)))
    f = make(backend, continuous=False, gain=1.0, lambda_min=0.5, recovery_time=100.0, bias_mode="off")
    f.update(gyr[0], acc[0], mag[0])
    s = f.state
    s["q"] = Q.multiply(q0, Q.from_axis_angle([1, 1, 0], math.radians(90.0)))
    f.state = s
    reinit = []
    for i in range(1, n):
        q = f.update(gyr[i], acc[i], mag[i])
        reinit.append(f.internals["reinit"])
    assert err_deg(q, q0) < 0.01
    assert not any(reinit)


def test_integrates_a_constant_rate_exactly(backend):
    """Weights zero: pure gyroscope integration. Continuous mode turns by exactly |w| dt a step (the
    quaternion exponential); the previous filter's normalised Euler step by 2 atan(|w| dt / 2)."""
    omega = np.array([0.3, -1.2, 0.7])
    q0 = Q.from_euler(0.3, 0.1, -1.0)
    n = 1000
    qt = constant_rate(q0, omega, n)
    gyr, acc, mag = sensors(qt, np.tile(omega, (n, 1)))
    w = np.linalg.norm(omega)
    k = np.arange(n)
    q = run(make(backend, rho_a=0.0, rho_m=0.0, bias_mode="off"), gyr, acc, mag)
    q_expected = Q.multiply(q[0], Q.from_rotation_vector((k * w * DT)[:, None] * (omega / w)[None, :]))
    assert np.abs(Q.canonical(q) - Q.canonical(q_expected)).max() < 1e-9
    assert err_deg(q, qt).max() < 1e-4  # rounding only (the Euler step: 0.014 deg here)
    q = run(make(backend, rho_a=0.0, rho_m=0.0, bias_mode="off", continuous=False), gyr, acc, mag)
    step_angle = 2.0 * math.atan(0.5 * w * DT)  # normalised first-order step rotates by this exactly
    q_expected = Q.multiply(q[0], Q.from_rotation_vector((k * step_angle)[:, None] * (omega / w)[None, :]))
    assert np.abs(Q.canonical(q) - Q.canonical(q_expected)).max() < 1e-9
    # ... which over 1000 steps of 1.4 rad/s amounts to n (w dt)^3 / 12 rad
    assert err_deg(q, qt).max() < math.degrees(1.1 * n * (w * DT) ** 3 / 12)
    assert err_deg(q, qt).max() > math.degrees(0.9 * n * (w * DT) ** 3 / 12)


def test_integrates_a_constant_rate_with_consistent_references(backend):
    omega = np.array([0.0, 0.0, 1.5])
    q0 = Q.from_euler(0.2, -0.1, 0.0)
    n = 1000
    qt = constant_rate(q0, omega, n)
    gyr, acc, mag = sensors(qt, np.tile(omega, (n, 1)))
    q = run(make(backend, bias_mode="off"), gyr, acc, mag)
    assert err_deg(q, qt).max() < 0.01


@pytest.mark.parametrize("mode", ["adaptive", "paper"])
def test_estimates_a_constant_gyro_bias_at_rest(backend, mode):
    bias = np.radians([0.6, -0.9, 0.4])
    q0 = Q.from_euler(-0.2, 0.3, 1.0)
    n = 3000 if mode == "adaptive" else 4000
    qt = np.tile(q0, (n, 1))
    rng = np.random.default_rng(4)
    gyr, acc, mag = sensors(qt, np.tile(bias, (n, 1)), rng, gyr_noise=0.001, acc_noise=0.03, mag_noise=0.2)
    kw = {} if mode == "adaptive" else dict(zeta=0.002)
    f = make(backend, continuous=False, bias_mode=mode, **kw)
    q = run(f, gyr, acc, mag)
    tol = 0.03 if mode == "adaptive" else 0.15
    assert np.degrees(np.abs(f.internals["bias"] - bias)).max() < tol
    assert err_deg(q[-200:], qt[-200:]).max() < 1.0


def test_estimates_a_constant_gyro_bias_while_moving(backend):
    bias = np.radians([0.8, -0.5, 0.7])
    rng = np.random.default_rng(5)
    n = 6000
    qt, omega = wavy_motion(n, rng)
    gyr, acc, mag = sensors(qt, omega + bias, rng, gyr_noise=0.001, acc_noise=0.03, mag_noise=0.2)
    f = make(backend, continuous=False)
    q = run(f, gyr, acc, mag)
    assert not f.internals["rest"]
    assert np.degrees(np.abs(f.internals["bias"] - bias)).max() < 0.15
    assert err_deg(q[-500:], qt[-500:]).max() < 1.0


def test_split_run_equals_one_run(backend):
    rng = np.random.default_rng(6)
    n = 1200
    qt, omega = wavy_motion(n, rng)
    gyr, acc, mag = sensors(qt, omega + 0.01, rng, gyr_noise=0.002, acc_noise=0.05, mag_noise=0.3)
    mag[::9] = np.nan
    one = make(backend)
    q_one = one.update_batch(gyr, acc, mag)
    first = make(backend)
    q_a = first.update_batch(gyr[:500], acc[:500], mag[:500])
    second = make(backend)
    second.state = first.state
    q_b = np.array([second.update(gyr[i], acc[i], None if np.isnan(mag[i]).any() else mag[i])
                    for i in range(500, n)])
    assert np.array_equal(np.vstack((q_a, q_b)), q_one)
    s1, s2 = one.state, second.state
    for k in s1:
        assert np.array_equal(np.asarray(s1[k]), np.asarray(s2[k])), k


def test_batch_equals_per_sample_updates(backend):
    rng = np.random.default_rng(7)
    n = 800
    qt, omega = wavy_motion(n, rng)
    gyr, acc, mag = sensors(qt, omega, rng, gyr_noise=0.002, acc_noise=0.05, mag_noise=0.3)
    dt = np.full(n, DT)
    dt[::50] = 0.02
    a = make(backend)
    qa = a.update_batch(gyr, acc, mag, dt)
    b = make(backend)
    qb = np.array([b.update(gyr[i], acc[i], mag[i], float(dt[i])) for i in range(n)])
    assert np.array_equal(qa, qb)


def test_slow_turn_is_not_taken_for_rest_once_the_bias_is_known(backend):
    """A 1 deg/s bias about z and, after 10 s at rest, a -2 deg/s turn about z: the raw rate (1 deg/s)
    is below rest_max_rate, but rest then tests the bias-corrected rate, so the turn is not absorbed
    into the bias and the heading follows it."""
    bias = np.radians([0.0, 0.0, 1.0])
    n = 4000
    q0 = Q.from_euler(0.1, -0.05, 0.3)
    rate = np.zeros((n, 3))
    rate[1000:, 2] = np.radians(-2.0)
    qt = np.empty((n, 4))
    qt[0] = q0
    for i in range(1, n):  # exact for a piecewise-constant body rate
        qt[i] = Q.multiply(qt[i - 1], Q.from_rotation_vector(rate[i] * DT))
    gyr, acc, mag = sensors(qt, rate + bias, np.random.default_rng(21), gyr_noise=0.001, acc_noise=0.03,
                            mag_noise=0.2)
    f = make(backend)
    rest, q = [], []
    for i in range(n):
        q.append(f.update(gyr[i], acc[i], mag[i]))
        rest.append(f.internals["rest"])
    rest = np.array(rest)
    assert rest[500:1000].all()
    assert not rest[1300:].any()
    np.testing.assert_allclose(np.degrees(f.internals["bias"]), [0.0, 0.0, 1.0], atol=0.1)
    assert err_deg(np.array(q[1000:]), qt[1000:]).max() < 1.0


def test_trapezoidal_gyroscope_for_point_samples(backend):
    """Rates sampled at the instant (not averaged over the step): integrating each over the step that
    ends at it lags by half a step (about 1.3 deg at 270 deg/s); gyr_average removes that."""
    rng = np.random.default_rng(8)
    qt, omega = wavy_motion(1500, rng, instantaneous=True)
    gyr, acc, mag = sensors(qt, omega)
    plain = err_deg(run(make(backend, gain=0.0), gyr, acc, mag), qt).max()
    avg = err_deg(run(make(backend, gain=0.0, gyr_average=True), gyr, acc, mag), qt).max()
    assert plain > 1.0
    assert avg < 0.1 * plain


def test_six_axis_keeps_inclination(backend):
    rng = np.random.default_rng(8)
    n = 1500
    qt, omega = wavy_motion(n, rng)
    gyr, acc, _ = sensors(qt, omega, rng, gyr_noise=0.002, acc_noise=0.03)
    f = make(backend)
    q = run(f, gyr, acc)
    assert f.internals["mag_missing"]
    up_est = Q.rotate_inverse(q, [0, 0, 1.0])
    up_true = Q.rotate_inverse(qt, [0, 0, 1.0])
    tilt_err = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1, 1)))
    assert tilt_err[200:].max() < 1.0


def test_field_appearing_after_a_six_axis_start_sets_the_heading(backend):
    q0 = Q.from_euler(0.1, -0.2, 2.5)
    n = 300
    qt = np.tile(q0, (n, 1))
    gyr, acc, mag = sensors(qt, np.zeros((n, 3)))
    f = make(backend)
    for i in range(100):
        f.update(gyr[i], acc[i], None)
    f.update(gyr[100], acc[100], mag[100])
    assert f.internals["reinit"]
    assert err_deg(f.quaternion, q0) < 1e-6
    assert f.internals["mag_ref_norm"] == pytest.approx(50.0)
    assert f.internals["mag_ref_dip"] == pytest.approx(60.0)


def test_learned_and_given_reference(backend):
    q0 = Q.from_euler(0.3, 0.2, -1.0)
    g, a, m = sensors(np.tile(q0, (1, 1)), np.zeros((1, 3)))
    f = make(backend)
    f.update(g[0], a[0], m[0])
    np.testing.assert_allclose(f.internals["mag_ref"], FIELD, atol=1e-9)
    fixed = make(backend, mag_reference=(45.0, 30.0))
    fixed.update(g[0], a[0], m[0])
    assert fixed.internals["mag_ref_norm"] == 45.0
    assert fixed.internals["mag_ref_dip"] == pytest.approx(30.0)
    fixed.reset()
    assert fixed.internals["mag_ref_norm"] == 45.0


# ---- disturbances ---------------------------------------------------------------------------------------

def _static_with(backend, n, disturb, **kw):
    rng = np.random.default_rng(9)
    q0 = Q.from_euler(0.2, -0.1, 0.7)
    qt = np.tile(q0, (n, 1))
    gyr, acc, mag = sensors(qt, np.zeros((n, 3)), rng, gyr_noise=0.001, acc_noise=0.03, mag_noise=0.2)
    disturb(gyr, acc, mag, q0)
    f = make(backend, **kw)
    lam, flags, q = [], [], []
    for i in range(n):
        q.append(f.update(gyr[i], acc[i], mag[i]))
        lam.append(f.internals["lambda"])
        flags.append(f.internals["flags"])
    return np.array(q), qt, np.array(lam), np.array(flags)


def _magnet(gyr, acc, mag, q0):
    # a magnet near the sensor: +60 uT along a fixed earth direction for 2 s
    mag[300:500] += Q.rotate_inverse(q0, [40.0, -30.0, 30.0])


def _jolt(gyr, acc, mag, q0):
    # a sudden push: 1.5 g of linear acceleration along earth x for 0.5 s
    acc[300:350] += Q.rotate_inverse(q0, [1.5 * G, 0.0, 0.0])


@pytest.mark.parametrize("reject", [True, False])
def test_lambda_falls_during_a_magnetic_disturbance(backend, reject):
    q, qt, lam, flags = _static_with(backend, 700, _magnet, reject=reject, continuous=False)
    assert lam[250:300].min() > 1.5
    assert lam[320:500].max() < 0.5 * lam[250:300].min()
    assert lam[650:].min() > 1.5  # back after the disturbance
    if reject:
        assert np.all(flags[305:500] & ahf.MAG_REJECTED)
        assert err_deg(q, qt).max() < 1.5
    # the magnetometer may pull the heading, never the inclination (decoupled heading)
    tilt = np.degrees(np.arccos(np.clip(np.sum(Q.rotate_inverse(q, [0, 0, 1.0])
                                              * Q.rotate_inverse(qt, [0, 0, 1.0]), axis=1), -1, 1)))
    assert tilt.max() < 0.5


def test_pure_low_pass_follows_a_push_that_is_never_undone(backend):
    """Why acc_raw_angle exists: with the low-pass alone (acc_raw_angle=0) a one-sided 1.5 g push tilts
    the estimate by several degrees, as the push never averages out; the default uses the undisturbed
    readings after it directly and stays within 1.5 deg (the jolt test below). (The gait stage, which
    reads the push as the body carried through space and holds the inclination on the gyroscope,
    takes part of it too: 2.6 deg with it; left out here to show the low-pass's own behaviour.)"""
    q, qt, _, _ = _static_with(backend, 1500, _jolt, acc_raw_angle=0.0, gait_incl_time=0.0)
    assert err_deg(q, qt).max() > 3.0


def _push_and_brake(gyr, acc, mag, q0):
    # the same push, then an equal brake: the sensor ends at rest, as a body-worn one does
    _jolt(gyr, acc, mag, q0)
    acc[350:400] -= Q.rotate_inverse(q0, [1.5 * G, 0.0, 0.0])


@pytest.mark.parametrize("reject", [True, False])
def test_lambda_falls_during_an_acceleration_jolt(backend, reject):
    """The paper's reading (raw accelerometer, acc_tau=0): lambda falls while |a| is off g."""
    q, qt, lam, flags = _static_with(backend, 600, _jolt, reject=reject, acc_tau=0.0)
    assert lam[305:350].max() < 0.5 * lam[250:300].min()
    assert lam[550:].min() > 1.5
    if reject:
        assert np.all(flags[300:350] & ahf.ACC_REJECTED)
    assert err_deg(q, qt).max() < 1.5


@pytest.mark.parametrize("disturb", [_jolt, _push_and_brake])
def test_default_rides_out_an_acceleration_jolt(backend, disturb):
    """Default (earth-frame low-pass): a 1.5 g jolt is flagged, tilts the estimate little, and lambda
    (which follows the low-pass, not the single reading) is back at its rest value afterwards."""
    q, qt, lam, flags = _static_with(backend, 1500, disturb)
    assert np.all(flags[300:350] & ahf.ACC_REJECTED)
    assert not np.any(flags[450:] & ahf.ACC_REJECTED)
    assert lam[1000:].min() > 1.5
    err = err_deg(q, qt)
    if disturb is _jolt:
        assert err.max() < 1.5
        assert err[1000:].max() < 0.5
        return
    # push and brake: the gait stage (gait_incl_time with gait_lever) reads it as the body carried
    # through space and holds the inclination on the gyroscope over the norm's 5 s low-pass: the
    # push tilts the estimate by 0.81 deg (2.68 without the stage), which the hold then lets go
    # slowly (0.66 deg at 10 s, 0.44 deg at 14 s; without it 0.43 at 10 s)
    assert err.max() < 1.0
    assert err[1400:].max() < 0.5
    # without the stage: 2.1 deg with continuous=False, about 2.7 deg by default (the low-pass blend,
    # and the push comes 3 s after power-on, while the start-up recovery phase still raises the rate
    # 1.5x), and back within 0.5 deg by 10 s
    q, qt, _, _ = _static_with(backend, 1500, disturb, gait_incl_time=0.0)
    err = err_deg(q, qt)
    assert err.max() < 3.4
    assert err[1000:].max() < 0.5


def test_earth_frame_accelerometer_low_pass_rides_out_translation(backend):
    """Back-and-forth translation (3 and 2 m/s^2 at 0.7 and 1.1 Hz) of a still orientation: the raw
    accelerometer tilts the estimate by several degrees, its earth-frame low-pass (acc_tau) hardly."""
    n = 2500
    q0 = Q.from_euler(0.2, -0.1, 0.7)
    qt = np.tile(q0, (n, 1))
    t = np.arange(n) * DT
    lin = np.zeros((n, 3))
    lin[:, 0] = 3.0 * np.sin(2 * np.pi * 0.7 * t)
    lin[:, 1] = 2.0 * np.sin(2 * np.pi * 1.1 * t + 1.0)
    tilt_rms = {}
    for tau in (0.0, 2.0):
        rng = np.random.default_rng(10)
        gyr, acc, mag = sensors(qt, np.zeros((n, 3)), rng, lin_acc=lin, gyr_noise=0.001, acc_noise=0.03,
                                mag_noise=0.2)
        f = make(backend, continuous=False, acc_tau=tau, reject=False)
        q = f.update_batch(gyr, acc, mag)
        tilt = np.degrees(np.arccos(np.clip(np.sum(Q.rotate_inverse(q, [0, 0, 1.0])
                                                  * Q.rotate_inverse(qt, [0, 0, 1.0]), axis=1), -1, 1)))
        tilt_rms[tau] = np.sqrt(np.mean(tilt[1000:] ** 2))
        assert f.state["acc_earth_lp_initialized"] == (1.0 if tau else 0.0)
    assert tilt_rms[0.0] > 3.0
    assert tilt_rms[2.0] < 0.3 * tilt_rms[0.0]


@pytest.mark.parametrize("decouple", [True, False])
def test_only_the_coupled_paper_step_lets_a_magnet_tilt(backend, decouple):
    """The paper's joint 6-row step (decouple_heading=False) couples a field disturbance into tilt;
    the decoupled heading correction cannot. Constant lambda and a strong gain make it visible."""
    q, qt, _, _ = _static_with(backend, 700, _magnet, reject=False, decouple_heading=decouple, continuous=False,
                               lambda_error_gain=0.0, gain=0.2)
    tilt = np.degrees(np.arccos(np.clip(np.sum(Q.rotate_inverse(q, [0, 0, 1.0])
                                              * Q.rotate_inverse(qt, [0, 0, 1.0]), axis=1), -1, 1)))
    heading = err_deg(q, qt)
    assert heading.max() > 5.0  # the magnet did pull
    if decouple:
        assert tilt.max() < 0.5
    else:
        assert tilt.max() > 2.0


def test_long_disturbance_is_bounded_by_recovery(backend):
    """A new field that stays is accepted after recovery_time; the estimate follows it."""
    n = 1500
    def shift(gyr, acc, mag, q0):
        mag[200:] = Q.rotate_inverse(q0, [0.0, 30.0, -60.0])  # new norm and dip for good
    q, qt, lam, flags = _static_with(backend, n, shift, recovery_time=4.0, continuous=False)
    assert np.all(flags[210:600] & ahf.MAG_REJECTED)
    assert np.any(flags[600:700] & ahf.MAG_RECOVERY)
    assert not np.any(flags[800:] & ahf.MAG_REJECTED)


# ---- bad input -----------------------------------------------------------------------------------------

def _settled(backend, **kw):
    q0 = Q.from_euler(0.2, 0.1, -0.3)
    g, a, m = sensors(np.tile(q0, (1, 1)), np.zeros((1, 3)))
    f = make(backend, **kw)
    for _ in range(1000):
        f.update(g[0], a[0], m[0])
    return f, g[0], a[0], m[0], q0


@pytest.mark.parametrize("which, value, flag", [
    ("acc", [0.0, 0.0, 0.0], ahf.ACC_INVALID),
    ("acc", [np.nan, 0.0, 9.8], ahf.ACC_INVALID),
    ("mag", [np.inf, 1.0, 1.0], ahf.MAG_INVALID),
    ("mag", [0.0, 0.0, 0.0], ahf.MAG_INVALID),
    ("mag", [0.0, 900.0, 0.0], ahf.MAG_INVALID),
    ("mag", None, ahf.MAG_MISSING),
    ("gyr", [np.nan, 0.0, 0.0], ahf.GYR_INVALID),
    ("acc", [1.0, 2.0], ahf.ACC_INVALID),
    ("acc", "abc", ahf.ACC_INVALID),
])
def test_bad_vectors_skip_the_sensor_with_a_flag(backend, which, value, flag):
    f, g, a, m, q0 = _settled(backend)
    args = {"gyr": g, "acc": a, "mag": m}
    args[which] = value
    q = f.update(args["gyr"], args["acc"], args["mag"])
    assert f.internals["flags"] & flag
    assert np.all(np.isfinite(q)) and err_deg(q, q0) < 0.1
    s = f.state
    assert all(np.all(np.isfinite(np.asarray(v))) for v in s.values())
    for _ in range(20):
        q = f.update(g, a, m)
    assert err_deg(q, q0) < 0.05 and f.internals["flags"] & ~ahf.REST == 0


def test_saturated_gyroscope_is_skipped_in_flags_mode(backend):
    f, g, a, m, q0 = _settled(backend, continuous=False)
    q = f.update([40.0, 0.0, 0.0], a, m)
    assert f.internals["flags"] & ahf.GYR_INVALID and not f.internals["flags"] & ahf.GYR_SATURATED
    assert err_deg(q, q0) < 0.1


def test_saturated_gyroscope_is_integrated_and_starts_the_recovery(backend):
    """Continuous mode: a clipped reading is the best rate known (short of the true one), so it is
    integrated, and the orientation is then wrong by an unknown amount: full recovery at once."""
    f, g, a, m, q0 = _settled(backend)
    assert f.internals["recovery"] < 0.01
    q = f.update([40.0, 0.0, 0.0], a, m)  # 40 rad/s for 0.01 s on a +-34.9 rad/s (2000 deg/s) gyroscope
    flags = f.internals["flags"]
    assert flags & ahf.GYR_SATURATED and not flags & ahf.GYR_INVALID
    assert 20.0 < err_deg(q, q0) < 25.0  # turned by about 0.4 rad = 22.9 deg
    assert f.internals["recovery"] == 1.0
    err = [err_deg(f.update(g, a, m), q0) for _ in range(300)]
    # the boosted correction removes most of it within 3 s; without the boost (recovery_gain=1) less
    f1, *_ = _settled(backend, recovery_gain=1.0)
    f1.update([40.0, 0.0, 0.0], a, m)
    err1 = [err_deg(f1.update(g, a, m), q0) for _ in range(300)]
    assert err[-1] < 0.5 * err1[-1]
    # a NaN component is still unusable, saturated or not
    f.update([np.nan, 40.0, 0.0], a, m)
    assert f.internals["flags"] & ahf.GYR_INVALID and not f.internals["flags"] & ahf.GYR_SATURATED


def test_saturated_accelerometer_is_kept_out_of_the_correction_and_flagged(backend):
    """Continuous mode keeps a finite saturated accelerometer reading (flagged): its norm is far from
    g, so the norm weight leaves the raw reading out of the correction (it enters the earth-frame
    low-pass, as a push does); flags mode drops it."""
    f, g, a, m, q0 = _settled(backend)
    q = f.update(g, [0.0, 0.0, 1e3], m)  # over the 16 g range
    flags = f.internals["flags"]
    assert flags & ahf.ACC_SATURATED and not flags & ahf.ACC_INVALID and flags & ahf.ACC_REJECTED
    assert err_deg(q, q0) < 0.1
    f.update(g, [np.nan, 0.0, 1e3], m)
    assert f.internals["flags"] & ahf.ACC_INVALID and not f.internals["flags"] & ahf.ACC_SATURATED
    f0, *_ = _settled(backend, continuous=False)
    f0.update(g, [0.0, 0.0, 1e3], m)
    assert f0.internals["flags"] & ahf.ACC_INVALID and not f0.internals["flags"] & ahf.ACC_SATURATED


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan"), float("inf"), 5.0, "x"])
def test_bad_dt_is_replaced_and_flagged(backend, dt):
    f, g, a, m, q0 = _settled(backend)
    omega = np.array([0.0, 0.0, 1.0])
    before = f.quaternion
    q = f.update(omega, a, m, dt)
    assert f.internals["dt_replaced"]
    step = err_deg(q, before)
    # invalid -> nominal 10 ms; huge -> max_dt (0.5 s): never more than max_dt of rotation
    assert 0.0 < step <= math.degrees(1.0 * 0.5) + 1e-6
    assert np.all(np.isfinite(q))


def test_nothing_before_a_usable_accelerometer(backend):
    f = make(backend)
    q = f.update([0.1, 0, 0], [0, 0, 0], [1, 2, 3])
    assert not f.internals["initialized"] and np.array_equal(q, [1.0, 0, 0, 0])
    f.update([0.1, 0, 0], [0, 0, 9.81], None)
    assert f.internals["initialized"]


def test_reset_forgets_everything(backend):
    f, g, a, m, q0 = _settled(backend)
    f.reset()
    fresh = make(backend)
    for k, v in f.state.items():
        assert np.array_equal(np.asarray(v), np.asarray(fresh.state[k])), k


@pytest.mark.parametrize("name, value", [
    ("rho_a", -1.0), ("rho_m", float("nan")), ("lambda_max", -2.0), ("lambda_min", 5.0),
    ("lambda_smoothing", 1.0), ("gain", "fast"), ("limit_step", 1), ("decouple_heading", "yes"),
    ("gn_damping", 0.0), ("bias_mode", "magic"), ("zeta", -1.0), ("bias_motion_gain", -0.1),
    ("bias_max", float("inf")), ("rest_gyr_dev", 0.0), ("rest_time", -1.0), ("gravity", 0.0),
    ("acc_norm_tol", -0.1), ("mag_dip_tol", 200.0), ("recovery_time", 0.0), ("reinit_angle", -5.0),
    ("mag_ref_tau", 0.0), ("mag_reference", (-1.0, 60.0)), ("mag_reference", "north"),
    ("max_dt", 0.0), ("acc_range", -16.0), ("acc_tau", -1.0), ("correct_predicted", "no"),
    ("acc_raw_angle", -1.0), ("gyr_average", 1), ("rest_bias_rate", 0.0),
    ("lambda_errors", "both"), ("backend", "fortran"), ("sample_rate", 0.0), ("colour", 1),
])
def test_invalid_parameters_name_themselves(name, value):
    with pytest.raises(ValueError, match=name):
        create("ahf", **{name: value})


def test_registry_creates_the_filter():
    f = create("ahf", sample_rate=200.0, gain=0.05)
    assert isinstance(f, ahf.AdaptiveHybridFilter) and f.sample_rate == 200.0
    assert f.params["gain"] == 0.05


def test_state_setter_validates():
    f = make("python")
    with pytest.raises(ValueError, match="q"):
        s = f.state
        s["q"] = [0, 0, 0, 0]
        f.state = s
    with pytest.raises(ValueError, match="bias"):
        s = f.state
        del s["bias"]
        f.state = s


def test_backend_falls_back_without_the_compiled_module(monkeypatch):
    monkeypatch.setattr(accel, "module", lambda: None)
    assert make("auto").backend == "python"
    with pytest.raises(ValueError, match="backend"):
        make("c")


@settings(max_examples=25, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=400), max_size=5), seed=st.integers(0, 2**16))
def test_any_chunking_equals_one_run(cuts, seed):
    rng = np.random.default_rng(seed)
    n = 400
    gyr = rng.normal(0, 0.5, (n, 3))
    acc = rng.normal(0, 2.0, (n, 3)) + [0, 0, G]
    mag = rng.normal(0, 5.0, (n, 3)) + FIELD
    mag[rng.random(n) < 0.2] = np.nan
    backend = "c" if accel.available() else "python"
    whole = make(backend).update_batch(gyr, acc, mag)
    f = make(backend)
    parts = []
    bounds = [0] + sorted(cuts) + [n]
    for a, b in zip(bounds[:-1], bounds[1:]):
        g = make(backend)
        g.state = f.state
        parts.append(g.update_batch(gyr[a:b], acc[a:b], mag[a:b]))
        f = g
    assert np.array_equal(np.vstack(parts), whole)


def test_copy_and_pickle_resume_the_run(backend):
    import copy
    import pickle

    f, g, a, m, q0 = _settled(backend, gain=0.05)
    for twin in (copy.deepcopy(f), pickle.loads(pickle.dumps(f))):
        assert twin.params["gain"] == 0.05 and twin.backend == f.backend
        assert np.array_equal(twin.update(g, a, m), copy.deepcopy(f).update(g, a, m))


# ---- continuous mode (the default): smooth weights, per-sensor lambda, recovery phase ---------------

def _sim_rmse(f, tr, mask, dt=None, bump=0.0):
    from hmcs_daemon import metrics
    # bump: each reading moved by -1, 0 or +1 count at random (2000 deg/s, 4 g, HMC5883L GN=1 scales)
    r = np.random.default_rng(9).integers(-1, 2, (3,) + tr.gyr.shape) * bump
    g, a, m = tr.gyr + r[0] * 1.065e-3, tr.acc + r[1] * 1.197e-3, tr.mag + r[2] * 0.0917
    return metrics.summarize(f.update_batch(g, a, m, dt=dt), tr.q, mask).total_rmse


@pytest.mark.parametrize("scenario", ["sudden", "static_magnetic"])
def test_timestamp_noise_and_one_count_change_nothing_measurable(scenario):
    """Continuity: 1e-12 s of noise on every step, or one count on every reading, moves the total
    RMSE by far less than 0.01 deg (no threshold, timer or re-initialisation turns noise into decisions)."""
    from hmcs_daemon.simulator.scenarios import simulate

    res = simulate(scenario, duration=30.0, seed=2)
    tr = res.nodes["node"]
    mask = res.after_convergence()
    base = _sim_rmse(make("python"), tr, mask, dt=np.full(len(tr.t), DT))
    noisy = DT + np.random.default_rng(0).uniform(-1e-12, 1e-12, len(tr.t))
    assert abs(_sim_rmse(make("python"), tr, mask, dt=noisy) - base) < 0.01
    assert abs(_sim_rmse(make("python"), tr, mask, dt=np.full(len(tr.t), DT), bump=1.0) - base) < 0.01


def test_learns_a_five_degree_per_second_bias_at_rest(backend):
    """An uncalibrated MPU6050 (4.5 deg/s on x, within its +-20 deg/s ZRO tolerance) at rest: rest is
    detected from the gyroscope's variation, not its absolute rate, and the bias is learned."""
    bias = np.radians([4.5, -3.0, 2.0])
    q0 = Q.from_euler(0.1, -0.2, 0.7)
    n = 3000
    qt = np.tile(q0, (n, 1))
    rng = np.random.default_rng(6)
    gyr, acc, mag = sensors(qt, np.tile(bias, (n, 1)), rng, gyr_noise=0.001, acc_noise=0.03, mag_noise=0.2)
    f = make(backend)
    q = run(f, gyr, acc, mag)
    assert f.internals["rest"]
    assert np.degrees(np.abs(f.internals["bias"] - bias)).max() < 0.05
    assert err_deg(q[-500:], qt[-500:]).max() < 0.5
    # the flags mode with its old bounds could not: the estimate sticks at bias_max
    g = make(backend, continuous=False, bias_max=0.05, rest_max_rate=0.035)
    run(g, gyr, acc, mag)
    assert np.degrees(np.abs(g.internals["bias"] - bias)).max() > 1.0


def test_magnetic_disturbance_never_slows_the_inclination(backend):
    """Per-sensor lambda: a waved magnet lowers the heading's lambda, the accelerometer's stays up."""
    q, qt, lam, flags = _static_with(backend, 700, _magnet)
    f = make(backend)
    q0 = Q.from_euler(0.2, -0.1, 0.5)
    qt = np.tile(q0, (700, 1))
    gyr, acc, mag = sensors(qt, np.zeros((700, 3)), np.random.default_rng(1), gyr_noise=0.001,
                            acc_noise=0.03, mag_noise=0.2)
    _magnet(gyr, acc, mag, q0)
    lam, lam_a = [], []
    for i in range(700):
        f.update(gyr[i], acc[i], mag[i])
        lam.append(f.internals["lambda"])
        lam_a.append(f.internals["lambda_acc"])
    assert min(lam[305:500]) < 0.5
    assert min(lam_a[305:500]) > 1.8
    assert np.all(flags[305:500] & ahf.MAG_REJECTED)


def test_recovery_phase_removes_a_30_degree_step_error_within_seconds(backend):
    """After a step error (a clipped flick), the low-passed vertical disagrees with the prediction
    while the raw readings agree with it: the recovery phase raises the correction rate, and 30 deg of
    tilt fall under 8 deg in 4 s and under 2 deg in 10 s (measured 1.8 and 0.04; 5.8 and 0.2 with
    recovery_hold=False), not tens of seconds."""
    q0 = Q.from_euler(0.1, 0.2, -0.5)
    n = 2000
    qt = np.tile(q0, (n, 1))
    gyr, acc, mag = sensors(qt, np.zeros((n, 3)), np.random.default_rng(3), gyr_noise=0.001,
                            acc_noise=0.03, mag_noise=0.2)
    errs = {}
    for gain in (10.0, 1.0):
        f = make(backend, recovery_gain=gain)
        run(f, gyr[:1000], acc[:1000], mag[:1000])
        s = f.state
        s["q"] = Q.multiply(q0, Q.from_axis_angle([1, 0, 0], math.radians(30.0)))
        f.state = s
        errs[gain] = err_deg(run(f, gyr[1000:], acc[1000:], mag[1000:]), qt[1000:])
    assert errs[10.0][400] < 8.0 and errs[10.0][999] < 2.0
    assert errs[1.0][400] > 15.0  # the eq. 20 rate alone: about 2.3 deg/s


def test_fast_spin_is_not_absorbed_into_the_bias(backend):
    """A 340 deg/s spin: the correction then mostly reflects the gyroscope's scale and timing errors,
    not its bias, so the motion bias hardly moves (bias_motion_rate)."""
    bias = np.radians([0.2, -0.1, 0.15])
    omega = np.array([0.4, -0.3, 5.9])
    q0 = Q.from_euler(0.2, 0.1, 0.3)
    n = 3000
    qt = constant_rate(q0, omega, n)
    gyr, acc, mag = sensors(qt, np.tile(omega * 1.01 + bias, (n, 1)), np.random.default_rng(8),
                            gyr_noise=0.001, acc_noise=0.03, mag_noise=0.2)
    f = make(backend)
    run(f, gyr, acc, mag)
    assert np.degrees(np.abs(f.internals["bias"] - bias)).max() < 0.3
    g = make(backend, bias_motion_rate=0.0)
    run(g, gyr, acc, mag)
    assert np.degrees(np.abs(g.internals["bias"] - bias)).max() > np.degrees(np.abs(f.internals["bias"] - bias)).max()


def test_free_parameters_are_valid_and_include_the_defaults():
    for name, grid in ahf.FREE_PARAMETERS.items():
        assert ahf.AdaptiveHybridFilter._DEFAULTS[name] in grid
        for v in grid:
            ahf.AdaptiveHybridFilter(**{name: v})
    assert len(ahf.FREE_PARAMETERS) <= 11  # each costs one leave-one-out sweep step


def _inclination_deg(q, q_true):
    from hmcs_daemon import metrics
    return np.degrees(metrics.inclination_error(q, q_true))


def test_inclination_at_rest_averages_the_accelerometer_noise(backend):
    """At rest with the MPU6050's accelerometer noise (0.033 m/s^2, 0.19 deg a sample) the
    proportional correction (incl_tau, default 0.5 s) averages the noise: measured 0.025 deg RMS,
    against 0.057 with the eq. 20 rate alone, which follows the raw reading by the sign of its error."""
    q0 = Q.from_euler(0.1, 0.2, -0.5)
    n = 2500
    qt = np.tile(q0, (n, 1))
    gyr, acc, mag = sensors(qt, np.zeros((n, 3)), np.random.default_rng(3), gyr_noise=0.001,
                            acc_noise=0.033, mag_noise=0.2)
    rms = {}
    for label, kw in (("default", {}), ("eq. 20 rate", {"incl_tau": 0.0})):
        e = _inclination_deg(make(backend, **kw).update_batch(gyr, acc, mag)[1000:], qt[1000:])
        rms[label] = float(np.sqrt(np.mean(e * e)))
    assert rms["default"] < 0.035 and rms["eq. 20 rate"] > 1.8 * rms["default"], rms


def test_small_tilt_error_decays_with_the_inclination_time_constant(backend):
    """A 2 deg tilt error (below the recovery angle) decays like a first-order lag of incl_tau:
    to about 1/e (0.73 deg measured) after incl_tau and to about 1/e^2 after twice that."""
    q0 = Q.from_euler(0.1, 0.2, -0.5)
    n = 1600
    qt = np.tile(q0, (n, 1))
    gyr, acc, mag = sensors(qt, np.zeros((n, 3)), np.random.default_rng(4), gyr_noise=0.001,
                            acc_noise=0.033, mag_noise=0.2)
    for tau in (1.0, 2.0):
        f = make(backend, incl_tau=tau)
        f.update_batch(gyr[:1000], acc[:1000], mag[:1000])
        s = f.state
        s["q"] = Q.multiply(s["q"], Q.from_axis_angle([1, 0, 0], math.radians(2.0)))
        f.state = s
        e = _inclination_deg(f.update_batch(gyr[1000:], acc[1000:], mag[1000:]), qt[1000:])
        i = int(round(tau * RATE))
        assert 0.25 < e[i] / e[0] < 0.5 and e[2 * i] / e[0] < 0.2, (tau, e[0], e[i], e[2 * i])


def test_inclination_time_constant_leaves_flags_and_paper_mode_alone(backend):
    """incl_tau belongs to the continuous mode: the flags mode and the paper's filter are the same
    bit for bit whatever its value."""
    rng = np.random.default_rng(8)
    q, omega = wavy_motion(800, rng)
    gyr, acc, mag = sensors(q, omega, rng, gyr_noise=0.002, acc_noise=0.05, mag_noise=0.3)
    for mode in ({"continuous": False}, dict(ahf.PAPER_PARAMETERS)):
        a = make(backend, **mode, incl_tau=0.0).update_batch(gyr, acc, mag)
        b = make(backend, **mode, incl_tau=2.0).update_batch(gyr, acc, mag)
        assert np.array_equal(a, b)
    a = make(backend, incl_tau=0.0).update_batch(gyr, acc, mag)
    b = make(backend, incl_tau=2.0).update_batch(gyr, acc, mag)
    assert not np.array_equal(a, b)
