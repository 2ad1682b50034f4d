"""The motion bias learning of a start in motion (``bias_motion_mean``), both backends.

The motion learning integrates the correction's rate into the bias, slowed by ``1 / (1 + (|w| /
bias_motion_rate)^2)`` because in rotation the correction also carries the gyroscope's scale-factor
error. That error enters the learned bias only through the learning's own average, the mean rate
over ``1 / bias_motion_gain``, and a swing's mean rate is a small part of its instantaneous one. An
arm that swings from the first sample (the independent simulation of ``simulator/foreign.py``) has
no rest to measure the bias: with the instantaneous rate its bias is learned over minutes and the
heading lags the gyroscope's drift by the heading time constant; with the mean rate it is learned in
tens of seconds. The mean rate is used for the inclination's part of the correction only; the
heading's, referenced to a field whose errors as the sensor turns do not average out, keeps the
instantaneous rate's. Once a rest has measured the bias (``rest_seen`` 1) nothing changes. On by
default; ``bias_motion_mean=False`` is the filter without it.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from hmcs_daemon.simulator import foreign
from tests.ahf_backends import BACKENDS, assert_default_is, run_states


def _arm(rest_s: float, seed: int):
    return foreign.simulate_arm(foreign.ForeignConfig(rest_s=rest_s, duration=40.0), seed)


def _true_bias(seed: int) -> np.ndarray:
    """The constant gyroscope bias (rad/s) the foreign simulation draws for ``seed``."""
    rng = np.random.default_rng([seed, 9001])
    foreign._Swing(rng, 0.0)  # the motion's draws come first
    return np.radians(rng.normal(0.0, foreign.ForeignConfig().gyro_bias_dps, 3))


def _run(backend, run, **p):
    q, s = run_states(backend, run.gyr, run.acc, run.mag, sample_rate=run.rate, **p)
    return q, s


@pytest.mark.parametrize("backend", BACKENDS)
# measured after 40 s: seed 100 (a 2.2 deg/s bias) bias error 2.13 -> 1.53 deg/s, heading 9.88 ->
# 8.48 deg RMS from 10 s; seed 0 0.75 -> 0.42 deg/s, heading 1.41 -> 1.36 deg
@pytest.mark.parametrize("seed, ratio, heading_gain", [(100, 0.8, 1.0), (0, 0.65, 0.0)])
def test_a_start_in_a_swing_learns_the_bias(backend, seed, ratio, heading_gain):
    run = _arm(0.0, seed)
    b = _true_bias(seed)
    q0, s0 = _run(backend, run, bias_motion_mean=False)
    q1, s1 = _run(backend, run)
    err = lambda s: float(np.linalg.norm(s[-1, ahf.S_BIAS:ahf.S_BIAS + 3] - b))
    assert s1[-1, ahf.S_REST_SEEN] == 0.0  # no rest in the recording
    assert err(s1) < ratio * err(s0)
    m = run.t >= 10.0
    head = lambda q: float(np.sqrt(np.mean(np.degrees(metrics.heading_error(q, run.q))[m] ** 2)))
    # and the heading's lag behind the drift is no longer
    assert head(q1) < head(q0) - heading_gain


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_start_at_rest_is_unchanged_from_its_rest_on(backend):
    run = _arm(10.0, 100)
    q0, s0 = _run(backend, run, bias_motion_mean=False)
    q1, s1 = _run(backend, run)
    seen = np.flatnonzero(s1[:, ahf.S_REST_SEEN] == 1.0)
    assert seen.size and run.t[seen[0]] < 3.0
    # before the rest has measured the bias the motion learning's factor differs at rest (both rates
    # are small there): the outputs agree to 1e-7 (measured 4e-9); the mean is no longer kept after it
    assert float(np.max(np.abs(q0 - q1))) < 1e-7
    assert np.all(s1[seen[0]:, ahf.S_GYR_MEAN_T] == s1[seen[0], ahf.S_GYR_MEAN_T])


@pytest.mark.parametrize("backend", BACKENDS)
def test_on_by_default_and_flags_mode_and_the_paper_never_read_it(backend):
    run = _arm(0.0, 1)
    q0, _ = assert_default_is(backend, run, "bias_motion_mean", True, False)
    q2, _ = _run(backend, run, bias_motion_mean=False)
    assert q2.tobytes() != q0.tobytes()


def test_backends_agree():
    if not accel.available():
        pytest.skip("_ahf_accel not built")
    for run in (_arm(0.0, 2), _arm(10.0, 2)):
        for kw in (dict(), dict(bias_motion_kalman=True)):
            qp, sp = _run("python", run, **kw)
            qc, sc = _run("c", run, **kw)
            assert qp.tobytes() == qc.tobytes()
            assert sp.tobytes() == sc.tobytes()


def test_option_and_layout():
    assert ahf.P_BIAS_MOTION_MEAN == 80 < ahf.N_PARAMS
    assert ahf.S_GYR_MEAN == 92 and ahf.S_GYR_MEAN_T == 95 < ahf.N_STATE
    names = [name for name, _ in ahf.STATE_FIELDS]
    assert sum(n for _, n in ahf.STATE_FIELDS[:names.index("gyr_motion_mean")]) == ahf.S_GYR_MEAN
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_BIAS_MOTION_MEAN] == 1.0
    off = AdaptiveHybridFilter(sample_rate=100.0, backend="python", bias_motion_mean=False)
    assert off._pp[ahf.P_BIAS_MOTION_MEAN] == 0.0
    with pytest.raises(ValueError, match="bias_motion_mean"):
        AdaptiveHybridFilter(sample_rate=100.0, bias_motion_mean="sometimes")
