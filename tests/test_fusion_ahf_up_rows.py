"""The plain-Python step's written-out rows at Up (0, 0, 1) give the same doubles as the general ones.

The inclination's Gauss-Newton direction takes the Jacobian at Up as 2.0 times +-w, x, y, z: with a
finite q and every component nonzero, each entry of the general Jacobian is one such product plus or
minus zeros. Any other q (a zero component, a component not finite) takes the general rows, so the
two must agree bit for bit everywhere, NaN and signed zeros included.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hmcs_daemon.fusion import ahf

_GENERAL_UP = (0.0, 0.0, 1.0)  # equal to ahf._UP but another object: the general rows


def _bits(v):
    return None if v is None else struct.pack(f"{len(v)}d", *v)


def _direction(q, r, meas, rho, damping, f):
    try:
        return ahf._direction_one(q, r, meas, rho, damping, f)
    except ZeroDivisionError:  # (a pivot of exactly 0 from an extreme q: both paths must raise it)
        return "ZeroDivisionError"


def _both(q, meas, rho=1.0, damping=1e-3):
    f = ahf.predict(q, ahf._UP)
    return _direction(q, ahf._UP, meas, rho, damping, f), _direction(q, _GENERAL_UP, meas, rho, damping, f)


def test_random_unit_quaternions_give_the_same_direction():
    rng = np.random.default_rng(7)
    for _ in range(3000):
        q = rng.normal(size=4)
        q = tuple((q / np.linalg.norm(q)).tolist())
        meas = tuple(rng.normal(size=3).tolist())
        fast, general = _both(q, meas)
        assert fast is not None and _bits(fast) == _bits(general), q


_component = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 1e-300, 1e154, -1e154, 1e300]),
)


@settings(max_examples=400, deadline=None)
@given(st.tuples(_component, _component, _component, _component))
def test_zero_tiny_huge_and_non_finite_components_give_the_same_bits(q):
    fast, general = _both(q, (0.1, -0.2, 0.97))
    if fast is None or general is None or isinstance(fast, str) or isinstance(general, str):
        assert fast == general, q
        return
    for u, v in zip(fast, general):
        assert (math.isnan(u) and math.isnan(v)) or struct.pack("d", u) == struct.pack("d", v), q
