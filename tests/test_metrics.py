"""Error metrics: heading/inclination split, RMSE masking, Euler errors with wrap-around."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import quaternion as quat


def _rand_q(rng, n):
    return quat.normalize(rng.normal(size=(n, 4)))


def test_identical_orientations_have_zero_error():
    q = _rand_q(np.random.default_rng(1), 50)
    for f in (metrics.total_error, metrics.heading_error, metrics.inclination_error):
        assert np.allclose(f(q, q), 0.0, atol=1e-7)
    assert np.allclose(metrics.total_error(-q, q), 0.0, atol=1e-7)  # q and -q are one rotation


def test_pure_heading_offset_is_heading_error_only():
    rng = np.random.default_rng(2)
    ref = _rand_q(rng, 20)
    off = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(7.0))
    est = quat.multiply(np.broadcast_to(off, ref.shape), ref)  # rotated about earth Up
    assert np.allclose(np.degrees(metrics.heading_error(est, ref)), 7.0, atol=1e-6)
    assert np.allclose(metrics.inclination_error(est, ref), 0.0, atol=1e-6)
    assert np.allclose(np.degrees(metrics.total_error(est, ref)), 7.0, atol=1e-6)
    est_neg = quat.multiply(np.broadcast_to(quat.conjugate(off), ref.shape), ref)
    assert np.allclose(np.degrees(metrics.heading_error(est_neg, ref)), -7.0, atol=1e-6)


def test_pure_tilt_offset_is_inclination_error_only():
    rng = np.random.default_rng(3)
    ref = _rand_q(rng, 20)
    off = quat.from_axis_angle(np.array([1.0, 1.0, 0.0]), np.radians(4.0))  # horizontal earth axis
    est = quat.multiply(np.broadcast_to(off, ref.shape), ref)
    assert np.allclose(np.degrees(metrics.inclination_error(est, ref)), 4.0, atol=1e-6)
    assert np.allclose(metrics.heading_error(est, ref), 0.0, atol=1e-6)


def test_heading_and_inclination_compose_to_total():
    rng = np.random.default_rng(4)
    ref = _rand_q(rng, 200)
    h = rng.uniform(-1, 1, 200)
    inc = rng.uniform(0, 1, 200)
    ang = rng.uniform(0, 2 * math.pi, 200)
    axis = np.stack((np.cos(ang), np.sin(ang), np.zeros(200)), axis=-1)
    e = quat.multiply(quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), h), quat.from_axis_angle(axis, inc))
    est = quat.multiply(e, ref)
    assert np.allclose(metrics.heading_error(est, ref), h, atol=1e-9)
    assert np.allclose(metrics.inclination_error(est, ref), inc, atol=1e-9)
    assert np.all(metrics.total_error(est, ref) <= np.abs(h) + inc + 1e-9)


def test_rmse_skips_nan_and_honours_mask():
    x = np.array([3.0, 4.0, np.nan, 100.0])
    mask = np.array([True, True, True, False])
    assert metrics.rmse(x, mask) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(metrics.rmse(np.array([np.nan])))
    with pytest.raises(ValueError):
        metrics.rmse(x, mask[:2])


def test_euler_errors_wrap_around():
    a = quat.from_euler(0.0, 0.0, np.radians(179.0))
    b = quat.from_euler(0.0, 0.0, np.radians(-179.0))
    assert np.degrees(metrics.euler_errors(a, b))[2] == pytest.approx(2.0, abs=1e-6)


def test_summarize_skips_nan_rows_and_masks():
    ref = np.tile(quat.from_euler(0.1, 0.2, 0.3), (10, 1))
    est = quat.multiply(np.broadcast_to(quat.from_euler(np.radians(1.0), 0.0, 0.0), ref.shape), ref)
    est[0] = quat.from_euler(1.0, 1.0, 1.0)  # excluded by the mask
    ref[1] = np.nan  # no reference
    mask = np.ones(10, dtype=bool)
    mask[0] = False
    s = metrics.summarize(est, ref, mask)
    assert s.samples == 8
    assert s.total_rmse == pytest.approx(1.0, abs=1e-6)
    assert s.roll_max < 1.2 and s.heading_max < 0.5
    with pytest.raises(ValueError):
        metrics.summarize(est[:, :3], ref[:, :3])
