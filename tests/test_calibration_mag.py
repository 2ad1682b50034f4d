"""Magnetometer ellipsoid fit: recovers a known hard/soft-iron distortion, refuses data it cannot fit."""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.calibration.magnetometer import fit_ellipsoid, fit_magnetometer, sphere_coverage
from hmcs_daemon.errors import CalibrationError
from hmcs_daemon.fusion import quaternion as Q

FIELD = 50.0 * np.array([0.0, np.cos(np.radians(60)), -np.sin(np.radians(60))])  # ENU, uT
HARD = np.array([18.0, -32.0, 7.5])
SOFT = np.array([[1.12, 0.06, -0.04], [0.06, 0.91, 0.03], [-0.04, 0.03, 1.05]])  # distortion (applied)


def distorted(q, rng, noise=0.2):
    m_true = Q.rotate_inverse(q, FIELD)
    return m_true @ SOFT.T + HARD + rng.normal(scale=noise, size=m_true.shape), m_true


def test_fit_recovers_hard_and_soft_iron():
    rng = np.random.default_rng(3)
    q = Q.normalize(rng.normal(size=(800, 4)))
    m_u, m_true = distorted(q, rng)
    fit = fit_magnetometer(m_u, field_norm=50.0)
    # offsets within 1 % of the field
    assert np.max(np.abs(fit.hard_iron - HARD)) < 0.01 * 50.0
    # corrected magnitude within 1 % across orientations (on fresh, noise-free orientations)
    q2 = Q.normalize(rng.normal(size=(500, 4)))
    test_u, test_true = distorted(q2, rng, noise=0.0)
    mc = fit.apply(test_u)
    assert np.max(np.abs(np.linalg.norm(mc, axis=1) / 50.0 - 1.0)) < 0.01
    # the soft-iron matrix undoes the distortion (up to noise): A_inv @ SOFT ~ I (symmetric, no rotation)
    assert np.allclose(fit.soft_iron @ SOFT, np.eye(3), atol=0.01)
    assert np.allclose(mc, test_true, atol=0.6)
    assert fit.rms_residual < 0.01 and fit.coverage > 0.9 and fit.n_samples == 800


def test_default_field_norm_is_mean_radius():
    rng = np.random.default_rng(4)
    m_u, _ = distorted(Q.normalize(rng.normal(size=(600, 4))), rng, noise=0.0)
    fit = fit_magnetometer(m_u)
    assert fit.field_norm == pytest.approx(50.0 * np.cbrt(np.linalg.det(SOFT)), rel=1e-3)
    assert fit.rms_residual < 1e-3


def test_rejects_rotation_about_one_axis():
    rng = np.random.default_rng(5)
    angles = np.linspace(0, 4 * np.pi, 600)
    q = Q.multiply(Q.from_axis_angle(np.array([0.3, -0.2, 1.0]), angles), Q.from_euler(0.3, 0.1, 0.0))
    m_u, _ = distorted(q, rng)
    with pytest.raises(CalibrationError, match="one axis only"):
        fit_magnetometer(m_u)


def test_rejects_too_few_samples_and_poor_coverage():
    rng = np.random.default_rng(6)
    m_u, _ = distorted(Q.normalize(rng.normal(size=(40, 4))), rng)
    with pytest.raises(CalibrationError, match="usable samples"):
        fit_magnetometer(m_u)
    # orientations confined to a cap: tilts within 35 degrees of level, any heading
    n = 600
    q = Q.from_euler(rng.uniform(-0.6, 0.6, n), rng.uniform(-0.6, 0.6, n), rng.uniform(-np.pi, np.pi, n))
    m_u, _ = distorted(q, rng)
    with pytest.raises(CalibrationError, match="cover"):
        fit_magnetometer(m_u)


def test_nan_rows_are_ignored():
    rng = np.random.default_rng(7)
    m_u, _ = distorted(Q.normalize(rng.normal(size=(500, 4))), rng)
    m_u[::3] = np.nan
    fit = fit_magnetometer(m_u, field_norm=50.0)
    assert fit.n_samples == 500 - len(range(0, 500, 3))
    assert np.max(np.abs(fit.hard_iron - HARD)) < 0.5


def test_sphere_coverage_counts_cells():
    rng = np.random.default_rng(8)
    assert sphere_coverage(rng.normal(size=(20000, 3))) == 1.0
    assert sphere_coverage(np.array([[0, 0, 1.0], [0, 0, 1.0]])) == pytest.approx(1 / 72)


def test_fit_ellipsoid_is_exact_on_a_sphere():
    rng = np.random.default_rng(9)
    d = rng.normal(size=(50, 3))
    p = 3.0 * d / np.linalg.norm(d, axis=1, keepdims=True) + [1, 2, 3]
    b, A, F = fit_ellipsoid(p, 1.0)
    assert np.allclose(b, [1, 2, 3]) and np.allclose(A, np.eye(3) / 3.0) and F == 1.0
