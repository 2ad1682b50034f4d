"""The field's Cauchy weight measured against the norm tolerance's angle (``mag_weight_angle``).

Carried slowly round a loop through a field that varies with position (the simulator's
``indoor_field``: direction 2 deg RMS, norm a few percent off the start's rest reference), the field
moves against the rotation by about a degree a second: its inconsistency measure is many times the
noise's. Without the option that measure, in units of the noise, keeps the field's weight at the
norm tolerance's cut-off, so the heading leaves the start position's field only slowly. With it
(the default) the measure counts in units of the direction error the tolerance stands for
(``mag_norm_tol`` rad): the weight is higher and the heading error smaller. A field at its reference
norm (within half the tolerance) has no Cauchy blend to weigh: the option changes nothing there.
Both backends.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, run_trace, simulated_trace

scenarios = pytest.importorskip("hmcs_daemon.simulator.scenarios")


def _run(backend, trace, **params):
    q, states = run_trace(backend, trace, **params)
    return np.degrees(metrics.heading_error(q, trace.q)), states


@pytest.mark.parametrize("backend", BACKENDS)
def test_field_varying_in_place_keeps_its_weight(backend):
    trace = simulated_trace("indoor_field", 60.0, 3)
    moving = trace.t >= 15.0
    h0, s0 = _run(backend, trace, mag_weight_angle=False)
    h1, s1 = _run(backend, trace, mag_weight_angle=True)
    # the field moves against the rotation: the measure is well above the noise's (about 0.2)
    assert np.median(s1[moving, ahf.S_MAG_INCONS]) > 0.5
    # the weight rises, and the heading leaves the start's field sooner
    assert s1[moving, ahf.S_MAG_W].mean() > 1.1 * s0[moving, ahf.S_MAG_W].mean()
    rms = lambda h: float(np.sqrt(np.mean(h[moving] ** 2)))
    assert rms(h1) < rms(h0) - 0.2
    # before a rest has measured the bias (the first seconds) the blend is off: the same filter
    start = trace.t < 2.0
    assert np.array_equal(s0[start, ahf.S_Q:ahf.S_Q + 4], s1[start, ahf.S_Q:ahf.S_Q + 4])


@pytest.mark.parametrize("backend", BACKENDS)
def test_field_at_its_reference_norm_is_unchanged(backend):
    trace = simulated_trace("arm_swing", 30.0, 2)
    h0, s0 = _run(backend, trace, mag_weight_angle=False)
    h1, s1 = _run(backend, trace, mag_weight_angle=True)
    assert np.array_equal(h0, h1)


def test_option_on_by_default_and_layout():
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_MAG_WEIGHT_ANGLE] == 1.0
    off = AdaptiveHybridFilter(sample_rate=100.0, backend="python", mag_weight_angle=False)
    assert off._pp[ahf.P_MAG_WEIGHT_ANGLE] == 0.0
    assert ahf.P_MAG_WEIGHT_ANGLE == 71 < ahf.N_PARAMS
