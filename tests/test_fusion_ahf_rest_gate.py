"""The rest bias's update weighed by its innovation against the rest's own noise
(``rest_gate_sigma``, off by default).

A slow turn that starts after a rest (the simulator's ``slow_rotation``: 0 to 2 deg/s over 3 s)
passes the rest test for over a second (its rate is under ``rest_bias_rate``), and the rest's
Kalman filter takes that rate into the bias. The innovation, the rest low-pass less the bias, is
then many times what the resting gyroscope's noise and the estimate's variance explain; gated at
three standard deviations it is left out. A sensor that stays still is estimated as before, and the
noise the gate measures is the gyroscope's. Both backends.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, run_trace, simulated_trace

scenarios = pytest.importorskip("hmcs_daemon.simulator.scenarios")


def _run(backend, trace, **params):
    q, states = run_trace(backend, trace, **params)
    err = np.degrees(np.linalg.norm(states[:, ahf.S_BIAS:ahf.S_BIAS + 3] - trace.gyro_bias, axis=1))
    return q, states, err


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_slow_turns_onset_is_not_taken_for_rest(backend):
    trace = simulated_trace("slow_rotation", 30.0, 3)
    _, _, e0 = _run(backend, trace)
    _, _, e1 = _run(backend, trace, rest_gate_sigma=3.0)
    after = (trace.t >= 12.0) & (trace.t < 16.0)
    assert e0[after].min() > 0.05  # deg/s: the onset taken in without the gate
    assert e1[after].max() < 0.25 * e0[after].min()
    # the rest itself is estimated alike
    rest = (trace.t >= 5.0) & (trace.t < 10.0)
    assert np.abs(e1[rest] - e0[rest]).max() < 1e-3


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_sensor_at_rest_is_estimated_as_before(backend):
    trace = simulated_trace("gyro_bias_rest", 60.0, 3)
    _, _, e0 = _run(backend, trace)
    _, s1, e1 = _run(backend, trace, rest_gate_sigma=3.0)
    late = trace.t >= 5.0
    assert np.abs(e1[late] - e0[late]).max() < 2e-3  # deg/s
    # the gate's noise is the gyroscope's white noise: its density, per axis, as the simulator draws it
    # (0.005 deg/s/sqrt(Hz), the MPU6050's), to 20 %
    dens = np.degrees(np.sqrt(s1[-1, ahf.S_REST_NOISE] / 3.0 / trace.rate))
    assert dens == pytest.approx(0.005, rel=0.2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_off_by_default(backend):
    trace = simulated_trace("slow_rotation", 20.0, 1)
    q0, s0, _ = _run(backend, trace)
    qz, sz, _ = _run(backend, trace, rest_gate_sigma=0.0)
    assert np.array_equal(q0, qz) and np.array_equal(s0, sz)
    assert not s0[:, ahf.S_REST_NOISE].any()
    # without the rest's Kalman filter there is nothing to gate
    qa, _, _ = _run(backend, trace, bias_rest_kalman=False)
    qb, _, _ = _run(backend, trace, bias_rest_kalman=False, rest_gate_sigma=3.0)
    assert np.array_equal(qa, qb)


def test_layout_and_bad_value():
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_REST_GATE] == 0.0
    assert ahf.P_REST_GATE == 75 < ahf.N_PARAMS
    assert ahf.S_REST_NOISE == 75 < ahf.N_STATE
    names = [name for name, _ in ahf.STATE_FIELDS]
    assert sum(n for _, n in ahf.STATE_FIELDS[:names.index("rest_gyr_noise")]) == ahf.S_REST_NOISE
    with pytest.raises(ValueError, match="rest_gate_sigma"):
        AdaptiveHybridFilter(sample_rate=100.0, rest_gate_sigma=-1.0)
