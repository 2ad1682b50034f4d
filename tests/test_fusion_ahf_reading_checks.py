"""The plain-Python step's short cuts for its inputs give what the general checks give.

A float64 array takes a short cut past ``common.check_vector`` (its shape tested by unpacking it) and
a dt of None or a float in (0, max_dt] past ``common.resolve_dt``; every other input takes the general
path. Both must give the same reading (the same doubles, or None) and the same step for any input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import ahf, common

_ARRAYS = [
    np.zeros(3), np.ones(3), np.array([0.3, -0.2, 9.7]), np.ones(2), np.ones(4), np.empty(0), np.ones((3, 1)),
    np.ones((3, 0)), np.ones((1, 3)), np.ones((3, 3)), np.ones((3, 2, 1)), np.array(1.0), np.ones(6)[::2],
    np.array([math.nan, 1.0, 1.0]), np.array([math.inf, 0.0, 0.0]), np.array([1e200, 1.0, 1.0]),
    np.array([1e-13, 0.0, 0.0]), np.array([0.0, -0.0, 0.0]), np.array([1999.9, 0.0, 0.0]),
    np.array([-2000.0, 0.0, 0.0]), np.ones(3, dtype=np.float32), np.ones(3, dtype=np.int64),
    np.ones(3).astype(">f8"),
]


@pytest.mark.parametrize("i", range(len(_ARRAYS)))
@pytest.mark.parametrize("limit, allow_zero", [(2000.0 / common.SATURATION_FRACTION, True), (100.0, False),
                                               (math.inf, False)])
def test_an_array_reading_is_checked_as_check_vector_checks_it(i, limit, allow_zero):
    v = _ARRAYS[i]
    got = ahf._checked(v, limit, allow_zero)
    a = common.check_vector(v, limit, allow_zero)
    assert got == (None if a is None else tuple(a.tolist()))
    assert got is None or all(type(c) is float for c in got)


_DTS = [None, 0.01, 0.5, 0.5000000000000001, 5e-324, 0.0, -0.0, -0.01, math.nan, math.inf, -math.inf, 1e9,
        np.float64(0.01), np.float32(0.02), 1, True, "0.01", object()]


@pytest.mark.parametrize("i", range(len(_DTS)))
def test_a_dt_is_resolved_as_resolve_dt_resolves_it(i):
    # the step with dt against the step with resolve_dt's result handed over as a float (its
    # replaced flag ORed in as the step does)
    f = ahf.AdaptiveHybridFilter(sample_rate=100.0, backend="python")
    g = ahf.AdaptiveHybridFilter(sample_rate=100.0, backend="python")
    P = f._p_tuple
    d, flag = common.resolve_dt(_DTS[i], P[ahf.P_RATE], P[ahf.P_MAX_DT])
    assert P[ahf.P_MAX_DT] == 0.5
    reading = (np.array([0.1, 0.2, -0.1]), np.array([0.3, 0.1, 9.7]), np.array([20.0, 5.0, -40.0]))
    for _ in range(3):
        f.update(*reading, _DTS[i])
        g.update(*reading, d)
        s = g._s
        if flag:
            s[ahf.S_FLAGS] = float(int(s[ahf.S_FLAGS]) | ahf.DT_REPLACED)
        assert f._s.tobytes() == s.tobytes()


@pytest.mark.parametrize("lim", [34.9, 156.9, 1.0, 1e-160, 1e154, 5e-324])
def test_a_reading_at_the_saturation_bound_is_checked_as_check_vector_checks_it(lim):
    # components at the bound, an ulp either side of it, well inside and zero, in every mix: the
    # short cut's test of the sum of squares against the bound's square must agree
    limit = lim / common.SATURATION_FRACTION
    b = common.SATURATION_FRACTION * limit
    values = [b, -b, np.nextafter(b, 0.0), -np.nextafter(b, 0.0), np.nextafter(b, math.inf), 0.5 * b,
              -0.7 * b, 1e-9 * b, 0.0]
    rng = np.random.default_rng(5)
    for _ in range(3000):
        v = np.array(rng.choice(values, 3))
        got = ahf._checked(v, limit, True)
        a = common.check_vector(v, limit, True)
        assert got == (None if a is None else tuple(a.tolist())), v
