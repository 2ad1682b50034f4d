"""The field reference learned from the readings at the correction's weight (``mag_ref_follow``).

After the start's rest in a field that varies with position (the simulator's ``indoor_field`` seed 1:
46.5 uT at the rest, 50.3 uT on average along the loop), the field in motion is off the rest's
reference norm by more than the norm tolerance, so the tolerance's weight, by which the reference
learns, is zero while the heading correction still takes the field in at its inconsistency-blended
weight. With the option the reference learns at that weight, so it moves from the rest position's
field towards the loop's, and the heading leaves the rest position's field sooner. Off (the
default) the filter is the one without the option, bit for bit. Both backends.
"""

from __future__ import annotations


import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, assert_backends_agree, assert_default_is, run_trace, simulated_trace

scenarios = pytest.importorskip("hmcs_daemon.simulator.scenarios")


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_reference_leaves_the_rest_positions_field(backend):
    trace = simulated_trace("indoor_field", 60.0, 1)
    moving = trace.t >= 15.0
    norm = np.linalg.norm(trace.mag, axis=1)
    rest_norm = float(np.nanmean(norm[trace.t < 9.0]))
    loop_norm = float(np.nanmean(norm[moving]))
    assert loop_norm - rest_norm > 3.0  # uT: the loop's field is well off the rest's
    q0, s0 = run_trace(backend, trace)
    q1, s1 = run_trace(backend, trace, mag_ref_follow=True)
    at = trace.t.searchsorted([9.0, 59.9])
    r0, r1 = s0[at, ahf.S_REF_NORM], s1[at, ahf.S_REF_NORM]
    # the rest learns alike (the tolerance's weight and the correction's are one there)
    assert abs(r1[0] - rest_norm) < 0.3 and abs(r1[0] - r0[0]) < 1e-6
    # in motion the reference moves towards the loop's field at least twice as far as without
    # (measured: 0.7 uT without, 1.9 uT with, of 3.8)
    assert r1[1] - r1[0] > 2.0 * (r0[1] - r0[0]) > 0.0
    assert r1[1] < loop_norm
    # and the heading leaves the rest position's field sooner (measured 1.91 -> 1.77 deg RMS)
    rms = lambda q: float(np.sqrt(np.mean(np.degrees(metrics.heading_error(q, trace.q))[moving] ** 2)))
    assert rms(q1) < rms(q0) - 0.08


@pytest.mark.parametrize("backend", BACKENDS)
def test_off_is_the_filter_without_it(backend):
    assert_default_is(backend, simulated_trace("indoor_field", 30.0, 3), "mag_ref_follow", False, True)
    # a field at its reference norm (no inconsistency blend) learns alike
    trace = simulated_trace("arm_swing", 30.0, 0)
    a, _ = run_trace(backend, trace)
    b, _ = run_trace(backend, trace, mag_ref_follow=True)
    assert np.abs(np.degrees(metrics.heading_error(a, trace.q)) - np.degrees(metrics.heading_error(b, trace.q))).max() < 0.05


def test_backends_agree_with_it_on():
    if not accel.available():
        pytest.skip("_ahf_accel not built")
    trace = simulated_trace("indoor_field", 40.0, 2)
    for kw in (dict(mag_ref_follow=True), dict(mag_ref_follow=True, rest_gate_sigma=3.0)):
        assert_backends_agree(trace, str(kw), **kw)


def test_option_off_by_default_and_layout():
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_MAG_REF_FOLLOW] == 0.0
    on = AdaptiveHybridFilter(sample_rate=100.0, backend="python", mag_ref_follow=True)
    assert on._pp[ahf.P_MAG_REF_FOLLOW] == 1.0
    assert ahf.P_MAG_REF_FOLLOW == 76 < ahf.N_PARAMS
    assert accel.LAYOUT_VERSION >= 30
    with pytest.raises(ValueError, match="mag_ref_follow"):
        AdaptiveHybridFilter(sample_rate=100.0, mag_ref_follow="sometimes")
