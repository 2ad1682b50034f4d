"""The heading drift learned in proportion to the rate about Up (``heading_scale``, on by default): a
gyroscope's scale error.

An uncalibrated MPU6050's sensitivity is within +-3 % of nominal; a 1 % error at 380 deg/s turns the
heading by 3.8 deg/s, which the constant drift rate of ``heading_drift`` cannot follow once the spin
reverses. The option regresses the drift rate's residual on the low-passed rate about Up (and on its
change, which a late field makes) and turns the heading by the scale error as far as the evidence
goes. Tested on the simulator's ``fast_spin`` (two 20 s spins about Up, one each way) with its
gyroscope scaled by 1 +- 1 %, and with an exact one; both backends.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, assert_backends_agree, assert_default_is, run_states, simulated_trace

pytest.importorskip("hmcs_daemon.simulator.scenarios")

ON = dict(heading_scale=0.01)  # (the default)
OFF = dict(heading_scale=0.0)


def _heading_rms(q, trace) -> float:
    """Heading RMSE (deg) from 10 s on, after the rest the drift stage needs."""
    e = np.degrees(metrics.heading_error(q, trace.q))[trace.t >= 10.0]
    return float(np.sqrt(np.mean(e ** 2)))


def _scale(states, **params) -> np.ndarray:
    """The scale error the heading is turned by (relative), per sample."""
    pp = AdaptiveHybridFilter(sample_rate=100.0, backend="python", **params)._pp
    return np.array([ahf._heading_scale_used(pp, list(row)) for row in states])


@pytest.fixture(scope="module")
def spin():
    return simulated_trace("fast_spin", 60.0, 3)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("factor", [1.01, 0.99])
def test_a_scale_error_in_a_spin_is_learned_and_followed(backend, spin, factor):
    gyr = spin.gyr * factor
    q0, _ = run_states(backend, gyr, spin.acc, spin.mag, sample_rate=spin.rate, **OFF)
    q1, s1 = run_states(backend, gyr, spin.acc, spin.mag, sample_rate=spin.rate, **ON)
    # without the option the reversed spin doubles the error the first one left (16-24 deg RMS)
    assert _heading_rms(q0, spin) > 15.0
    assert _heading_rms(q1, spin) < 0.5 * _heading_rms(q0, spin)
    # the learned error is the gyroscope's (the heading is turned against it), within a third,
    # and already by the end of the first spin
    s = _scale(s1, **ON)
    end_first, end = int(29.0 * spin.rate), len(s) - 1
    for i in (end_first, end):
        assert 0.6 < -s[i] / (factor - 1.0) < 1.2


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_exact_gyroscope_learns_next_to_nothing(backend):
    for seed in (2, 3):
        trace = simulated_trace("fast_spin", 60.0, seed)
        q0, _ = run_states(backend, trace.gyr, trace.acc, trace.mag, sample_rate=trace.rate, **OFF)
        q1, s1 = run_states(backend, trace.gyr, trace.acc, trace.mag, sample_rate=trace.rate, **ON)
        assert np.abs(_scale(s1, **ON)).max() < 2e-4, seed
        assert _heading_rms(q1, trace) < _heading_rms(q0, trace) + 0.03, seed


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_late_field_is_not_taken_for_a_scale_error(backend, spin):
    # the field read 20 ms late (two samples) on an exact gyroscope: in a spin its heading lags by
    # 7.6 deg, and at the spin's start that looks like a drift in proportion to the rate
    mag = np.concatenate([np.repeat(spin.mag[:1], 2, axis=0), spin.mag[:-2]])
    q0, _ = run_states(backend, spin.gyr, spin.acc, mag, sample_rate=spin.rate, **OFF)
    q1, s1 = run_states(backend, spin.gyr, spin.acc, mag, sample_rate=spin.rate, **ON)
    # with the late field's own term the learned scale stays under a third of the prior's sigma
    assert np.abs(_scale(s1, **ON)).max() < 0.0035
    assert _heading_rms(q1, spin) < 1.15 * _heading_rms(q0, spin)


@pytest.mark.parametrize("backend", BACKENDS)
def test_on_by_default_and_off_is_the_filter_without_it(backend):
    trace = simulated_trace("fast_spin", 30.0, 1)
    assert_default_is(backend, trace, "heading_scale", 0.01, 0.0)
    # off, the stage's states are never written
    _, s0 = run_states(backend, trace.gyr, trace.acc, trace.mag, sample_rate=trace.rate, heading_scale=0.0)
    assert not s0[:, ahf.S_HS_WLP:ahf.S_HS_COV + 2].any()
    # and without heading_drift, the stage it extends, it is inactive
    pp = AdaptiveHybridFilter(sample_rate=100.0, backend="python", heading_drift=False, **ON)._pp
    assert pp[ahf.P_HDG_SCALE] == 0.0


def test_the_scale_used_shrinks_by_its_evidence():
    pp = list(AdaptiveHybridFilter(sample_rate=100.0, backend="python", **ON)._pp)
    s = [0.0] * ahf.N_STATE
    assert ahf._heading_scale_used(pp, s) == 0.0  # nothing seen: nothing used
    # a strong regression: rate variance 4 (rad/s)^2, residual covariance -0.02 (a -0.5 % error)
    s[ahf.S_HDG_RATE_VAR] = 1e-8
    s[ahf.S_HS_VAR] = 4.0
    s[ahf.S_HS_COV] = -0.02
    strong = ahf._heading_scale_used(pp, s)
    assert -0.0051 < strong < -0.0049
    # the same covariance over a rate variance 10^4 times smaller: the prior and the field's own
    # trend (1 deg over mag_tau) leave a fraction of the slope it implies (50)
    s[ahf.S_HS_VAR] = 4e-4
    s[ahf.S_HS_COV] = -0.02 * 1e-4
    weak = ahf._heading_scale_used(pp, s)
    assert -0.005 * 0.5 < weak < 0.0
    # the late field's term takes what the rate's change explains: a residual that follows only the
    # change leaves the scale at (about) nothing
    s[ahf.S_HS_VAR] = 4.0
    s[ahf.S_HS_VAR + 2] = 1.0
    s[ahf.S_HS_VAR + 1] = 0.0
    s[ahf.S_HS_COV] = 0.0
    s[ahf.S_HS_COV + 1] = -0.02
    assert abs(ahf._heading_scale_used(pp, s)) < 1e-12


def test_parameters_are_checked():
    with pytest.raises(ValueError, match="heading_scale"):
        AdaptiveHybridFilter(sample_rate=100.0, heading_scale=-0.01)


@pytest.mark.skipif(not accel.available(), reason="_ahf_accel not built")
def test_backends_agree():
    trace = simulated_trace("fast_spin", 40.0, 3)
    assert_backends_agree(trace, "exact", **ON)
    assert_backends_agree(trace, "no timing term", mag_timing=0.0, **ON)
    gyr = trace.gyr * 1.02  # (a scale error: the stage's turn applied)
    qp, sp = run_states("python", gyr, trace.acc, trace.mag, sample_rate=trace.rate, **ON)
    qc, sc = run_states("c", gyr, trace.acc, trace.mag, sample_rate=trace.rate, **ON)
    assert qp.tobytes() == qc.tobytes()
    assert sp.tobytes() == sc.tobytes()
