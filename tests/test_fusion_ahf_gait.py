"""The inclination and the motion bias in a gait (``gait_incl_time`` with ``gait_lever``, on by default).

A runner (the simulator's ``running``: 10 s standing, then round an ellipse) speeds up at the start
and turns on every bend; both are accelerations that last longer than the accelerometer's low-pass,
so its mean is tilted off gravity, and the motion bias learning takes the corrections that follow
that tilt for a drift of the gyroscope. The option measures the gait from the accelerometer's norm
(its RMS deviation from g over ``recovery_time``), learns no bias from the corrections while it
lasts and lets the gyroscope carry the inclination longer. Motion without a gait (a slow turn) is
left exactly as it was. ``gait_lever`` takes out of the norm's deviation the part a rotation on an
arm's length makes, so a swinging arm is no gait. Both backends.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, assert_backends_agree, assert_default_is, run_trace, simulated_trace

pytest.importorskip("hmcs_daemon.simulator.scenarios")


def _bias_error(trace, states):
    """The bias estimate's error against the simulator's bias, deg/s, per sample."""
    return np.degrees(np.linalg.norm(states[:, ahf.S_BIAS:ahf.S_BIAS + 3] - trace.gyro_bias, axis=1))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_runs_sustained_accelerations_are_not_learned_as_bias(backend):
    trace = simulated_trace("running", 60.0, 3)
    _, s0 = run_trace(backend, trace, gait_incl_time=0.0, gait_lever=0.0)
    _, s1 = run_trace(backend, trace, gait_incl_time=9.0, gait_lever=0.0)
    pp = AdaptiveHybridFilter(sample_rate=trace.rate, backend="python", gait_lever=0.0)._pp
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
        q0, s0 = run_trace(backend, trace, gait_incl_time=0.0)
        q1, s1 = run_trace(backend, trace)
        assert q0.tobytes() == q1.tobytes(), name
        keep = [i for i in range(ahf.N_STATE) if i != ahf.S_GAIT_W4]  # (the lever's own low-pass)
        assert s0[:, keep].tobytes() == s1[:, keep].tobytes(), name


@pytest.mark.parametrize("backend", BACKENDS)
def test_on_by_default(backend):
    trace = simulated_trace("running", 20.0, 1)
    assert_default_is(backend, trace, "gait_incl_time", 9.0, 0.0)


def test_the_time_constant_is_the_gait_weight_times_the_time_over_the_rate_factor():
    pp = list(AdaptiveHybridFilter(sample_rate=100.0, backend="python", gait_incl_time=9.0, gait_lever=0.0)._pp)
    s = [0.0] * ahf.N_STATE
    tol = pp[ahf.P_ACC_TOL] * pp[ahf.P_GRAVITY]
    s[ahf.S_LIN2_LP] = (0.4 * tol) ** 2  # below half the tolerance: no gait
    base = ahf._incl_time_constant(pp, s, ahf._gait_weight(pp, s))
    assert ahf._gait_weight(pp, s) == 0.0 and base < 9.0
    s[ahf.S_LIN2_LP] = (1.5 * tol) ** 2  # past the tolerance: a gait
    assert ahf._incl_time_constant(pp, s, ahf._gait_weight(pp, s)) == 9.0
    w0 = pp[ahf.P_BIAS_MOTION_RATE]
    s[ahf.S_INCL_RATE2_LP] = w0 * w0  # the rate at bias_motion_rate: half of it
    assert ahf._incl_time_constant(pp, s, ahf._gait_weight(pp, s)) == pytest.approx(4.5)
    s[ahf.S_LIN2_LP] = (0.75 * tol) ** 2  # halfway through the smoothstep: weight 1/2
    assert ahf._gait_weight(pp, s) == pytest.approx(0.5)


def test_layout_and_bad_value():
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_GAIT_TIME] == 9.0
    assert ahf.P_GAIT_TIME == 81 < ahf.N_PARAMS and accel.LAYOUT_VERSION >= 33
    with pytest.raises(ValueError, match="gait_incl_time"):
        AdaptiveHybridFilter(sample_rate=100.0, gait_incl_time=-1.0)


@pytest.mark.skipif(not accel.available(), reason="_ahf_accel not built")
def test_backends_agree_through_a_run():
    trace = simulated_trace("running", 30.0, 4)
    assert_backends_agree(trace, gait_incl_time=9.0, gait_lever=0.0)


# ---- gait_lever: a body carried through space, not a sensor turned ----------------------------------
# A sensor turned on a lever r reads the centripetal |w|^2 r: a swinging arm's norm deviation is
# made by its rotation on a lever shorter than the arm, a runner's trunk's is not.

def _weights(trace, states, **params):
    pp = AdaptiveHybridFilter(sample_rate=trace.rate, backend="python", **params)._pp
    return np.array([ahf._gait_weight(pp, row) for row in states])


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_swinging_arm_is_no_gait_with_the_lever(backend):
    # the upper arm swings at up to 300 deg/s: its norm passes the gait's test, its rotation explains it
    trace = simulated_trace("arm_swing", 40.0, 2)
    on = dict(gait_incl_time=9.0)
    q0, s0 = run_trace(backend, trace, gait_incl_time=0.0)
    q1, s1 = run_trace(backend, trace, gait_lever=0.0, **on)
    q2, s2 = run_trace(backend, trace, gait_lever=0.75, **on)
    swing = (trace.t >= 18.0) & (trace.t < 22.0)
    assert _weights(trace, s1, gait_lever=0.0, **on)[swing].min() == 1.0  # the norm alone: a gait
    assert _weights(trace, s2, gait_lever=0.75, **on).max() == 0.0  # with the lever: never
    # so the filter is the one without the gait stage, bit for bit but for the stage's own state
    assert q0.tobytes() == q2.tobytes()
    keep = [i for i in range(ahf.N_STATE) if i != ahf.S_GAIT_W4]
    assert s0[:, keep].tobytes() == s2[:, keep].tobytes()
    assert q0.tobytes() != q1.tobytes()


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_runner_is_a_gait_with_the_lever(backend):
    trace = simulated_trace("running", 60.0, 3)
    on = dict(gait_incl_time=9.0, gait_lever=0.75)
    _, s0 = run_trace(backend, trace, gait_incl_time=0.0)
    _, s1 = run_trace(backend, trace, **on)
    w = _weights(trace, s1, **on)
    assert w[trace.t < 10.0].max() == 0.0
    assert w[trace.t >= 20.0].min() == 1.0  # the trunk's deviation needs a lever of metres
    run = trace.t >= 20.0
    assert _bias_error(trace, s1)[run].mean() < 0.6 * _bias_error(trace, s0)[run].mean()


@pytest.mark.parametrize("backend", BACKENDS)
def test_lever_on_by_default(backend):
    trace = simulated_trace("running_pocket", 20.0, 1)
    assert_default_is(backend, trace, "gait_lever", 0.75, 0.0)
    # and without the gait stage the lever changes nothing the filter outputs
    qa, sa = run_trace(backend, trace, gait_incl_time=0.0)
    qb, sb = run_trace(backend, trace, gait_incl_time=0.0, gait_lever=0.0)
    assert qa.tobytes() == qb.tobytes()
    keep = [i for i in range(ahf.N_STATE) if i != ahf.S_GAIT_W4]
    assert sa[:, keep].tobytes() == sb[:, keep].tobytes()


def test_the_lever_takes_the_rotations_part_out_of_the_deviation():
    pp = list(AdaptiveHybridFilter(sample_rate=100.0, backend="python", gait_incl_time=9.0, gait_lever=0.8)._pp)
    s = [0.0] * ahf.N_STATE
    tol = pp[ahf.P_ACC_TOL] * pp[ahf.P_GRAVITY]
    s[ahf.S_LIN2_LP] = (2.0 * tol) ** 2  # the norm's test passed: weight 1 from the deviation alone
    assert ahf._gait_weight(pp, s) == 1.0  # no rotation at all: none of it is explained

    def leaving(rest):  # |w|^4 at which the rotation on the lever leaves this RMS deviation unexplained
        return (s[ahf.S_LIN2_LP] - rest ** 2) / 0.8 ** 2

    s[ahf.S_GAIT_W4] = leaving(1.01 * tol)
    assert ahf._gait_weight(pp, s) == 1.0
    s[ahf.S_GAIT_W4] = leaving(0.75 * tol)  # the norm's smoothstep, on what is left
    assert ahf._gait_weight(pp, s) == pytest.approx(0.5)
    s[ahf.S_GAIT_W4] = leaving(0.49 * tol)
    assert ahf._gait_weight(pp, s) == 0.0
    s[ahf.S_GAIT_W4] = 2.0 * s[ahf.S_LIN2_LP] / 0.8 ** 2  # the rotation makes more than all of it
    assert ahf._gait_weight(pp, s) == 0.0


def test_lever_layout_and_bad_value():
    assert ahf.P_GAIT_LEVER == 84 < ahf.N_PARAMS and ahf.S_GAIT_W4 == 106 < ahf.N_STATE
    assert accel.LAYOUT_VERSION >= 42
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_GAIT_LEVER] == 0.75
    with pytest.raises(ValueError, match="gait_lever"):
        AdaptiveHybridFilter(sample_rate=100.0, gait_lever=-0.5)


@pytest.mark.skipif(not accel.available(), reason="_ahf_accel not built")
def test_backends_agree_with_the_lever():
    trace = simulated_trace("running_pocket", 30.0, 4)
    assert_backends_agree(trace, gait_incl_time=9.0, gait_lever=0.75)
