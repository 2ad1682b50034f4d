"""``heading_field_time``'s bound applied as far as the field since a rest scatters (``heading_field_spread``).

A rest holds one position. If the field read since then scatters about its mean (a field varying
from place to place, the simulator's ``indoor_field``), the rest's field was one sample of that
spread and the heading should leave it as the data since allow (``heading_field_time``'s bound). If
the field since holds steadily off the rest's (another place: BROAD's sensor lifted off its table
into a field 7-8 % stronger), the rest's field is no worse a sample than the motion's and the
lengthening stays. The share that scatters is ``v / (v + m^2)``, ``m`` the mean and ``v`` the mean
square about it of the norm's relative deviation from the reference since the rest. Off (the default)
the filter is the one without the option, bit for bit. Both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import (BACKENDS, assert_backends_agree, assert_default_is, run_states, run_trace,
                                 simulated_trace)

scenarios = pytest.importorskip("hmcs_daemon.simulator.scenarios")


def _share(states: np.ndarray) -> np.ndarray:
    """The share of the field's norm deviation since the rest that scatters, per sample."""
    mu, v = states[:, ahf.S_SPREAD_MEAN], states[:, ahf.S_SPREAD_VAR]
    return v / np.maximum(v + mu * mu, 1e-300)


def _heading_rms(q: np.ndarray, q_ref: np.ndarray, mask: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.degrees(metrics.heading_error(q, q_ref))[mask] ** 2)))


def _to_body(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R(q)^T v`` per row: earth-frame vectors ``v`` (N, 3) in the body frames of ``q`` (N, 4)."""
    w, x, y, z = q.T
    r = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                  np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                  np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)
    return np.einsum("nji,nj->ni", r, v)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_varying_in_place_is_left_sooner(backend):
    trace = simulated_trace("indoor_field", 60.0, 2)
    moving = trace.t >= 15.0
    q0, _ = run_trace(backend, trace)
    q1, s1 = run_trace(backend, trace, heading_field_spread=True)
    # the start's rest (until 10 s) restarts the statistics; along the loop the norm scatters about
    # its mean (measured: share 0.99 at 30 s, 0.98 at 60 s)
    assert s1[trace.t.searchsorted(9.0), ahf.S_SPREAD_T] == 0.0
    assert 30.0 < s1[-1, ahf.S_SPREAD_T] <= 50.0  # (measured 37.2 s: the rest weight ramps out over the motion's start)
    assert _share(s1)[trace.t.searchsorted(30.0)] > 0.8
    # so the heading leaves the start position's field sooner (measured 1.69 -> 1.60 deg RMS)
    assert _heading_rms(q1, trace.q, moving) < _heading_rms(q0, trace.q, moving) - 0.05


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_steadily_off_the_rests_keeps_its_share_small(backend):
    # the same motion, its readings rebuilt from the true orientation in a field that from 12 s on
    # (a 1 s smooth step) is 7 % stronger and turned 3 deg about Up: another place, not a spread
    trace = simulated_trace("indoor_field", 60.0, 2)
    b = 50.0 * np.array([0.0, math.cos(math.radians(60.0)), -math.sin(math.radians(60.0))])
    a = math.radians(3.0)
    b2 = 1.07 * np.array([-b[1] * math.sin(a), b[1] * math.cos(a), b[2]])
    s = np.clip(trace.t - 12.0, 0.0, 1.0)
    s = s * s * (3.0 - 2.0 * s)
    mag = _to_body(trace.q, b[None, :] + s[:, None] * (b2 - b)[None, :])
    mag = mag + np.random.default_rng(7).normal(0.0, 0.3, mag.shape)
    _, st = run_states(backend, trace.gyr, trace.acc, mag, sample_rate=trace.rate, heading_field_spread=True)
    # measured: 0.22 at 20 s, 0.11 at 30 s and 60 s (mean 5.3 % off the reference)
    share = _share(st)
    assert share[trace.t.searchsorted(30.0)] < 0.3
    assert share[-1] < 0.3
    assert st[-1, ahf.S_SPREAD_MEAN] > 0.03


@pytest.mark.parametrize("backend", BACKENDS)
def test_off_is_the_filter_without_it(backend):
    _, s0 = assert_default_is(backend, simulated_trace("indoor_field", 30.0, 3), "heading_field_spread", False, True)
    # off, nothing of it is counted
    assert not np.any(s0[:, ahf.S_SPREAD_T:ahf.S_SPREAD_VAR + 1])


def test_backends_agree_with_it_on():
    if not accel.available():
        pytest.skip("_ahf_accel not built")
    trace = simulated_trace("indoor_field", 40.0, 2)
    _, sp = assert_backends_agree(trace, heading_field_spread=True)
    assert sp[-1, ahf.S_SPREAD_VAR] > 0.0


def test_option_off_by_default_and_layout():
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_HDG_FIELD_SPREAD] == 0.0
    on = AdaptiveHybridFilter(sample_rate=100.0, backend="python", heading_field_spread=True)
    assert on._pp[ahf.P_HDG_FIELD_SPREAD] == 1.0
    assert ahf.P_HDG_FIELD_SPREAD == 83 < ahf.N_PARAMS and accel.LAYOUT_VERSION >= 41
    assert (ahf.S_SPREAD_T, ahf.S_SPREAD_MEAN, ahf.S_SPREAD_VAR) == (103, 104, 105)
    assert ahf.S_SPREAD_VAR < ahf.N_STATE
    for name in ("field_motion_time", "field_norm_mean", "field_norm_var"):
        assert (name, 1) in ahf.STATE_FIELDS
    with pytest.raises(ValueError, match="heading_field_spread"):
        AdaptiveHybridFilter(sample_rate=100.0, heading_field_spread="sometimes")
