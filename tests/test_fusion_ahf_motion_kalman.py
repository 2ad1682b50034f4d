"""The motion bias learning as a second measurement of the rest bias's Kalman filter
(``bias_motion_kalman``, off by default).

A sensor rests facing north (the rest's random-walk Kalman filter measures the bias, here zero), then
is pushed east with a sustained acceleration while it turns slowly about Up. The estimate follows the
apparent vertical, tilted by atan(lin / g); the corrections that take it there are no drift of the
gyroscope, but the motion learning takes them in as bias. With the option the learning's gain is the
Kalman gain of a measurement whose noise is what makes it settle at ``bias_motion_gain`` alone: small
while the rest's information is fresh, back to ``bias_motion_gain`` as the random walk forgets it.
Both backends; the option off leaves the filter as it is without it.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, simulated_trace
from tests.ahf_turns import RATE, REST, run_with_states, turn_recording


def _bias_deg(states):
    return np.degrees(np.linalg.norm(states[:, ahf.S_BIAS:ahf.S_BIAS + 3], axis=1))


@pytest.mark.parametrize("backend", BACKENDS)
def test_sustained_push_is_learned_less_as_bias(backend):
    gyr, acc, mag, q, t = turn_recording(0.0, 1.0, ramp_s=1.0, duration=60.0)
    moving = t >= REST
    inc0, _, s0 = run_with_states(backend, gyr, acc, mag, q)
    inc1, _, s1 = run_with_states(backend, gyr, acc, mag, q, bias_motion_kalman=True)
    b0, b1 = _bias_deg(s0), _bias_deg(s1)
    # the true bias is zero: without the option the push is taken in up to 0.5 deg/s
    assert b0[moving].max() > 0.4
    assert b1[moving].max() < 0.5 * b0[moving].max()
    first = moving & (t < REST + 5.0)
    assert b1[first].max() < 0.4 * b0[first].max()
    # both follow the apparent vertical alike (atan(1 / 9.81) = 5.8 deg): the option moves the bias only
    late = t >= REST + 10.0
    assert abs(inc1[late].mean() - inc0[late].mean()) < 0.2
    # the motion's information is added to the rest's: forgotten more slowly than by the walk alone
    end = int((REST + 39.0) * RATE)
    assert s1[end, ahf.S_BIAS_REST_T] > 2.0 * s0[end, ahf.S_BIAS_REST_T]


def test_gain_is_the_kalman_gain_and_settles_at_the_motion_gain():
    f = AdaptiveHybridFilter(sample_rate=RATE, backend="python", bias_motion_kalman=True)
    P = list(f._pp)
    tau = P[ahf.P_BIAS_REST_TAU]
    gk, dt = 0.05, 1.0 / RATE
    # right after a long rest (T = tau): gk times gk tau^2 / T, the information's ratio
    S = [0.0] * ahf.N_STATE
    S[ahf.S_BIAS_REST_T] = tau
    g = ahf._motion_bias_gain(P, S, gk, dt)
    T = tau + (gk * tau) ** 2 * dt
    assert g == pytest.approx(gk * gk * tau * tau / T, rel=1e-12)
    assert g < 0.15 * gk
    # with the walk's forgetting every sample, T settles at gk tau^2 and the gain at gk
    for _ in range(int(600 * RATE)):
        S[ahf.S_BIAS_REST_T] = S[ahf.S_BIAS_REST_T] / (1.0 + dt * S[ahf.S_BIAS_REST_T] / (tau * tau))
        g = ahf._motion_bias_gain(P, S, gk, dt)
    assert S[ahf.S_BIAS_REST_T] == pytest.approx(gk * tau * tau, rel=0.01)
    assert g == pytest.approx(gk, rel=0.01)
    # an unknown bias (T below what the motion alone holds): the gain as without the option
    S[ahf.S_BIAS_REST_T] = 0.0
    assert ahf._motion_bias_gain(P, S, gk, dt) == gk


@pytest.mark.parametrize("backend", BACKENDS)
def test_off_by_default_and_without_the_rest_kalman(backend):
    pytest.importorskip("hmcs_daemon.simulator.scenarios")
    trace = simulated_trace("running", 40.0, 3)

    def run(**kw):
        f = AdaptiveHybridFilter(sample_rate=trace.rate, backend=backend, **kw)
        return f.update_batch(trace.gyr, trace.acc, trace.mag), f.state

    q_def, _ = run()
    q_off, _ = run(bias_motion_kalman=False)
    assert np.array_equal(q_def, q_off)
    # it is a measurement of the rest's Kalman filter: without that filter nothing changes
    q_a, _ = run(bias_rest_kalman=False)
    q_b, _ = run(bias_rest_kalman=False, bias_motion_kalman=True)
    assert np.array_equal(q_a, q_b)
    # on, after the run's 10 s rest the motion learns less: the outputs differ
    q_on, _ = run(bias_motion_kalman=True)
    assert not np.array_equal(q_def, q_on)


def test_layout():
    f = AdaptiveHybridFilter(sample_rate=RATE, backend="python")
    assert f._pp[ahf.P_BIAS_MOTION_KALMAN] == 0.0
    assert AdaptiveHybridFilter(sample_rate=RATE, backend="python", bias_motion_kalman=True)._pp[
        ahf.P_BIAS_MOTION_KALMAN] == 1.0
    assert ahf.P_BIAS_MOTION_KALMAN == 74
    with pytest.raises(ValueError, match="bias_motion_kalman"):
        AdaptiveHybridFilter(sample_rate=RATE, bias_motion_kalman="yes")
