"""The heading time constant bounded by the time of field readings since a rest (``heading_field_time``).

Carried slowly round a loop through a field that varies with position (the simulator's
``indoor_field``: direction 2 deg RMS, norm a few percent off the start's rest reference), the field
moves against the rotation and its inconsistency measure lengthens the heading time constant up to
the drift cap (tens of seconds). After the start's rest the heading holds one position's field, whose
offset an average that long keeps for a minute. With the option the lengthened time constant is at
most its base plus the time of field readings taken since the rest, so the heading leaves the start
position's field sooner. Off (the default) the filter is the one without the option, bit for bit.
Both backends.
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
def test_the_start_positions_field_is_left_sooner(backend):
    trace = simulated_trace("indoor_field", 60.0, 1)
    moving = trace.t >= 15.0
    q0, s0 = run_trace(backend, trace)
    q1, s1 = run_trace(backend, trace, heading_field_time=True)
    t_field = s1[:, ahf.S_HDG_FIELD_T]
    # the start's rest (until 10 s) restarts the time; in motion it grows by the field's weight
    # (measured: 4.0 s at 20 s, 9.1 s at 40 s, 15.0 s at 60 s: a weight of about 0.3)
    assert t_field[trace.t.searchsorted(9.0)] == 0.0
    assert 2.0 < t_field[trace.t.searchsorted(20.0)] < 10.0
    assert np.all(np.diff(t_field[moving]) >= 0.0)
    assert t_field[-1] < 50.0
    # the heading leaves the start position's -3 deg sooner (measured 1.91 -> 1.72 deg RMS)
    rms = lambda q: float(np.sqrt(np.mean(np.degrees(metrics.heading_error(q, trace.q))[moving] ** 2)))
    assert rms(q1) < rms(q0) - 0.1


@pytest.mark.parametrize("backend", BACKENDS)
def test_off_is_the_filter_without_it(backend):
    _, s0 = assert_default_is(backend, simulated_trace("indoor_field", 30.0, 3), "heading_field_time", False, True)
    # off, the time is never counted
    assert not np.any(s0[:, ahf.S_HDG_FIELD_T])


def test_backends_agree_with_it_on():
    if not accel.available():
        pytest.skip("_ahf_accel not built")
    trace = simulated_trace("indoor_field", 40.0, 2)
    _, sp = assert_backends_agree(trace, heading_field_time=True)
    assert sp[-1, ahf.S_HDG_FIELD_T] > 0.0


def test_option_off_by_default_and_layout():
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_HDG_FIELD_TIME] == 0.0
    on = AdaptiveHybridFilter(sample_rate=100.0, backend="python", heading_field_time=True)
    assert on._pp[ahf.P_HDG_FIELD_TIME] == 1.0
    assert ahf.P_HDG_FIELD_TIME == 72 < ahf.N_PARAMS
    assert ahf.S_HDG_FIELD_T == 74 < ahf.N_STATE
    assert ("heading_field_time", 1) in ahf.STATE_FIELDS
    with pytest.raises(ValueError, match="heading_field_time"):
        AdaptiveHybridFilter(sample_rate=100.0, heading_field_time="sometimes")
