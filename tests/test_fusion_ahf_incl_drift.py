"""The inclination time constant's drift term measured from the correction (``incl_drift``, off by default).

The inclination's time constant weighs the accelerometer's error (what of a linear acceleration
passes the earth-frame low-pass) against the gyroscope's drift. Without the option the drift is
assumed to grow with the rate (``1 + LP(|w|^2) / bias_motion_rate^2``: a sensitivity error), so a
swinging arm always gets the shortest time constant. With it the drift is measured: the mean rate,
over ``mag_tau_max``, of the inclination correction itself (at most the rate's term). A correction that follows a swing's
acceleration back and forth sums to nothing; one that keeps removing the gyroscope's error sums to
that drift. An exact gyroscope then averages the forearm's accelerometer longer, one with the
datasheet's sensitivity tolerance keeps the short time constant. Both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, assert_backends_agree, assert_default_is, run_trace

pytest.importorskip("hmcs_daemon.simulator.scenarios")


def _forearm(seed: int, tolerance: bool = False, duration: float = 40.0):
    """The forearm's trace of the simulator's ``arm_swing`` (with the gyroscope's datasheet sensitivity
    tolerance when ``tolerance``)."""
    from hmcs_daemon.simulator import scenarios
    from hmcs_daemon.simulator.sensors import GYRO_SENSITIVITY_TOLERANCE, SensorConfig

    kw = dict(sensor=SensorConfig(**GYRO_SENSITIVITY_TOLERANCE)) if tolerance else {}
    return scenarios.simulate("arm_swing", duration=duration, seed=seed, **kw).nodes["forearm"]


def _drift_rate(states):
    """The measured drift rate, deg/s, per sample: the correction's leaky sums over their time."""
    s = states[:, ahf.S_INCL_DRIFT:ahf.S_INCL_DRIFT + 2]
    t = states[:, ahf.S_INCL_DRIFT_T]
    return np.degrees(np.linalg.norm(s, axis=1) / np.where(t > 0.0, t, np.inf))


def _time_constants(trace, states, **params):
    pp = AdaptiveHybridFilter(sample_rate=trace.rate, backend="python", **params)._pp
    return np.array([ahf._incl_time_constant(pp, row, ahf._gait_weight(pp, row)) for row in states])


def _incl_rmse(trace, q, t0=10.0):
    m = trace.t >= t0
    return float(np.degrees(np.sqrt(np.mean(metrics.inclination_error(q, trace.q)[m] ** 2))))


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_exact_gyroscope_averages_the_swing_longer_one_with_a_scale_error_does_not(backend):
    exact, tol = _forearm(3), _forearm(3, tolerance=True)
    q0, s0 = run_trace(backend, exact)
    q1, s1 = run_trace(backend, exact, incl_drift=True)
    _, s2 = run_trace(backend, tol, incl_drift=True)
    swing = exact.t >= 10.0
    # the sensitivity error leaves a drift the swing does not undo: several times the exact one's
    d_exact, d_tol = _drift_rate(s1)[swing].mean(), _drift_rate(s2)[swing].mean()
    assert d_tol > 3.0 * d_exact
    # without the option the swing's rate holds the time constant at incl_tau; with it the exact
    # gyroscope's is longer (toward acc_tau), the errored one's stays near incl_tau
    t0 = _time_constants(exact, s0)[swing]
    t1 = _time_constants(exact, s1, incl_drift=True)[swing]
    t2 = _time_constants(tol, s2, incl_drift=True)[swing]
    assert np.median(t0) == pytest.approx(0.5)
    assert np.median(t1) > 1.5 and np.median(t2) < 1.0
    # and the exact forearm's inclination error falls by a third or more
    assert _incl_rmse(exact, q1) < 0.67 * _incl_rmse(exact, q0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_off_by_default(backend):
    trace = _forearm(1, duration=20.0)
    _, s = assert_default_is(backend, trace, "incl_drift", False, True)
    assert not s[:, ahf.S_INCL_DRIFT:ahf.S_INCL_DRIFT_T + 1].any()  # its sums are never kept


def test_the_drift_term_is_the_measured_rate_over_incl_stage_angle_per_mag_tau_max():
    pp = list(AdaptiveHybridFilter(sample_rate=100.0, backend="python", incl_drift=True, gait_incl_time=0.0)._pp)
    c, window = pp[ahf.P_INCL_STAGE], pp[ahf.P_MAG_TAU_MAX]
    assert pp[ahf.P_INCL_DRIFT] == pytest.approx(math.radians(1.0) / 36.0)
    s = [0.0] * ahf.N_STATE
    s[ahf.S_STAGE2_LP] = 15.0 * c * c  # the reading's error: sqrt(16) = 4 times incl_tau
    s[ahf.S_INCL_RATE2_LP] = 100.0  # a fast swing, which the measured term does not read
    assert ahf._incl_time_constant(pp, s, ahf._gait_weight(pp, s)) == pytest.approx(2.0)  # (at most acc_tau)
    s[ahf.S_INCL_DRIFT_T] = window
    # a correction that has summed to incl_stage_angle * sqrt(3) over the window: 1 + 3 = 4, half of 4x
    s[ahf.S_INCL_DRIFT], s[ahf.S_INCL_DRIFT + 1] = c, c * math.sqrt(2.0)
    assert ahf._incl_time_constant(pp, s, ahf._gait_weight(pp, s)) == pytest.approx(1.0)
    s[ahf.S_INCL_DRIFT], s[ahf.S_INCL_DRIFT + 1] = 10.0 * c, 0.0  # a large drift: the shortest
    assert ahf._incl_time_constant(pp, s, ahf._gait_weight(pp, s)) == pytest.approx(0.5)
    # at most the rate's term: in a slow turn a mean correction beyond it is the reading's error
    w0 = pp[ahf.P_BIAS_MOTION_RATE]
    s[ahf.S_INCL_RATE2_LP] = 3.0 * w0 * w0
    assert ahf._incl_time_constant(pp, s, ahf._gait_weight(pp, s)) == pytest.approx(1.0)
    s[ahf.S_INCL_DRIFT_T] = 0.0  # nothing summed yet: no drift measured
    assert ahf._incl_time_constant(pp, s, ahf._gait_weight(pp, s)) == pytest.approx(2.0)


def test_layout_and_bad_value():
    assert ahf.P_INCL_DRIFT < ahf.N_PARAMS and ahf.S_INCL_DRIFT_T < ahf.N_STATE and accel.LAYOUT_VERSION >= 43
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_INCL_DRIFT] == 0.0
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python", incl_drift=True,
                                continuous=False)._pp[ahf.P_INCL_DRIFT] == 0.0
    with pytest.raises(ValueError, match="incl_drift"):
        AdaptiveHybridFilter(sample_rate=100.0, incl_drift=True, mag_tau_max=0.0)


@pytest.mark.skipif(not accel.available(), reason="_ahf_accel not built")
def test_backends_agree_through_a_run():
    assert_backends_agree(_forearm(4, tolerance=True, duration=30.0), incl_drift=True)
