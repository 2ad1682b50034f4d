"""Axis remap strings: parsing, errors, application to vectors and arrays."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.axes import IDENTITY, AxisRemap, as_remap


def test_identity_default():
    for spec in (None, "", "x,y,z"):
        r = AxisRemap(spec)
        assert r.is_identity and r == IDENTITY
        np.testing.assert_array_equal(r.apply([1, 2, 3]), [1, 2, 3])


def test_signed_permutation():
    r = AxisRemap(" -Z, x ,+y")
    assert r.spec == "-z,x,y"
    np.testing.assert_array_equal(r.apply([1.0, 2.0, 3.0]), [-3.0, 1.0, 2.0])
    assert r.apply_tuple(1.0, 2.0, 3.0) == (-3.0, 1.0, 2.0)
    m = r.matrix
    np.testing.assert_array_equal(m @ [1, 2, 3], [-3, 1, 2])
    assert round(abs(np.linalg.det(m))) == 1


def test_batch_shape():
    r = AxisRemap("x,-y,-z")
    a = np.arange(12.0).reshape(4, 3)
    out = r.apply(a)
    assert out.shape == (4, 3)
    np.testing.assert_array_equal(out, a * [1, -1, -1])
    with pytest.raises(ValueError):
        r.apply(np.zeros((4, 2)))


def test_composition():
    a, b = AxisRemap("-z,x,y"), AxisRemap("y,-x,z")
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(a.then(b).apply(v), b.apply(a.apply(v)))
    assert as_remap("x,y,z") == IDENTITY and as_remap(a) is a


@pytest.mark.parametrize("bad", ["x,y", "x,x,z", "x,y,w", "x,,z", "1,0,0", "xy,z", "x;y;z", "--x,y,z"])
def test_bad_strings_named(bad):
    with pytest.raises(ValueError, match="axis remap"):
        AxisRemap(bad)
