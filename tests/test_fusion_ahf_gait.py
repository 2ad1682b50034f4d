"""The inclination and the motion bias in a gait (``gait_incl_time``, off by default).

A runner (the simulator's ``running``: 10 s standing, then round an ellipse) speeds up at the start
and turns on every bend; both are accelerations that last longer than the accelerometer's low-pass,
so its mean is tilted off gravity, and the motion bias learning takes the corrections that follow
that tilt for a drift of the gyroscope. The option measures the gait from the accelerometer's norm
(its RMS deviation from g over ``recovery_time``), learns no bias from the corrections while it
lasts and lets the gyroscope carry the inclination longer. Motion without a gait (a slow turn) is
left exactly as it was. Both backends.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, assert_default_is, run_trace, simulated_trace

pytest.importorskip("hmcs_daemon.simulator.scenarios")


def _bias_error(trace, states):
    """The bias estimate's error against the simulator's bias, deg/s, per sample."""
    return np.degrees(np.linalg.norm(states[:, ahf.S_BIAS:ahf.S_BIAS + 3] - trace.gyro_bias, axis=1))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_runs_sustained_accelerations_are_not_learned_as_bias(backend):
    trace = simulated_trace("running", 60.0, 3)
    _, s0 = run_trace(backend, trace)
    _, s1 = run_trace(backend, trace, gait_incl_time=9.0)
    pp = AdaptiveHybridFilter(sample_rate=trace.rate, backend="python")._pp
    w = np.array([ahf._gait_weight(pp, row) for row in s1])
    assert w[trace.t < 10.0].max() == 0.0  # standing: no gait
    assert w[trace.t >= 20.0].min() == 1.0  # running
    e0, e1 = _bias_error(trace, s0), _bias_error(trace, s1)
    run = trace.t >= 20.0
    # without the option the start's speeding up and the bends are taken in (0.04 deg/s on average)
    assert e0[run].mean() > 0.035
    assert e1[run].mean() < 0.6 * e0[run].mean()
    # until the gait shows, the filter is the one without the option, bit for bit
    still = trace.t < 10.0
    assert s0[still].tobytes() == s1[still].tobytes()


@pytest.mark.parametrize("backend", BACKENDS)
def test_motion_without_a_gait_is_unchanged(backend):
    # a slow turn and a hand held still: the accelerometer's norm stays at g, the weight at 0
    for name in ("slow_rotation", "gyro_bias_rest"):
        trace = simulated_trace(name, 30.0, 2)
        q0, s0 = run_trace(backend, trace)
        q1, s1 = run_trace(backend, trace, gait_incl_time=9.0)
        assert q0.tobytes() == q1.tobytes(), name
        assert s0.tobytes() == s1.tobytes(), name


@pytest.mark.parametrize("backend", BACKENDS)
def test_off_by_default(backend):
    trace = simulated_trace("running", 20.0, 1)
    assert_default_is(backend, trace, "gait_incl_time", 0.0, 9.0)


def test_the_time_constant_is_the_gait_weight_times_the_time_over_the_rate_factor():
    pp = list(AdaptiveHybridFilter(sample_rate=100.0, backend="python", gait_incl_time=9.0)._pp)
    s = [0.0] * ahf.N_STATE
    tol = pp[ahf.P_ACC_TOL] * pp[ahf.P_GRAVITY]
    s[ahf.S_LIN2_LP] = (0.4 * tol) ** 2  # below half the tolerance: no gait
    base = ahf._incl_time_constant(pp, s)
    assert ahf._gait_weight(pp, s) == 0.0 and base < 9.0
    s[ahf.S_LIN2_LP] = (1.5 * tol) ** 2  # past the tolerance: a gait
    assert ahf._incl_time_constant(pp, s) == 9.0
    w0 = pp[ahf.P_BIAS_MOTION_RATE]
    s[ahf.S_INCL_RATE2_LP] = w0 * w0  # the rate at bias_motion_rate: half of it
    assert ahf._incl_time_constant(pp, s) == pytest.approx(4.5)
    s[ahf.S_LIN2_LP] = (0.75 * tol) ** 2  # halfway through the smoothstep: weight 1/2
    assert ahf._gait_weight(pp, s) == pytest.approx(0.5)


def test_layout_and_bad_value():
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_GAIT_TIME] == 0.0
    assert ahf.P_GAIT_TIME == 81 < ahf.N_PARAMS and accel.LAYOUT_VERSION >= 33
    with pytest.raises(ValueError, match="gait_incl_time"):
        AdaptiveHybridFilter(sample_rate=100.0, gait_incl_time=-1.0)


@pytest.mark.skipif(not accel.available(), reason="_ahf_accel not built")
def test_backends_agree_through_a_run():
    trace = simulated_trace("running", 30.0, 4)
    qp, sp = run_trace("python", trace, gait_incl_time=9.0)
    qc, sc = run_trace("c", trace, gait_incl_time=9.0)
    assert qp.tobytes() == qc.tobytes()
    assert sp.tobytes() == sc.tobytes()
