"""Gyroscope bias at rest and the rest tracker."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.calibration.gyro_bias import RestBiasTracker, bias_at_rest
from hmcs_daemon.errors import CalibrationError
from hmcs_daemon.fusion import quaternion as Q

FS = 100.0
BIAS = np.radians([1.5, -2.2, 0.8])
G_UP = np.array([0.0, 0.0, 9.81])
FIELD = np.array([0.0, 25.0, -43.3])


def still(n, rng, bias=BIAS, q=None):
    q = Q.from_euler(0.1, -0.2, 0.5) if q is None else q
    gyr = bias + rng.normal(scale=math.radians(0.05), size=(n, 3))
    acc = Q.rotate_inverse(q, G_UP) + rng.normal(scale=0.03, size=(n, 3))
    mag = Q.rotate_inverse(q, FIELD) + rng.normal(scale=0.2, size=(n, 3))
    return gyr, acc, mag


def rotating(n, rng, rate_dps, axis, bias=BIAS, q0=None):
    """A node turning steadily at ``rate_dps`` about body ``axis``."""
    q0 = Q.from_euler(0.1, -0.2, 0.5) if q0 is None else q0
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.arange(n) / FS
    q = Q.multiply(q0, Q.from_axis_angle(axis, math.radians(rate_dps) * t))
    gyr = math.radians(rate_dps) * axis + bias + rng.normal(scale=math.radians(0.05), size=(n, 3))
    acc = Q.rotate_inverse(q, G_UP) + rng.normal(scale=0.03, size=(n, 3))
    mag = Q.rotate_inverse(q, FIELD) + rng.normal(scale=0.2, size=(n, 3))
    return gyr, acc, mag


def test_bias_at_rest():
    rng = np.random.default_rng(1)
    gyr, acc, mag = still(500, rng)
    est = bias_at_rest(gyr, acc, FS, mag=mag, temp=np.full(500, 31.0))
    assert np.allclose(est.bias, BIAS, atol=math.radians(0.02))
    assert est.n_samples == 500 and est.temperature_c == 31.0


def test_bias_at_rest_skips_moving_parts_and_refuses_no_rest():
    rng = np.random.default_rng(2)
    g1, a1, _ = still(300, rng)
    g2, a2, _ = rotating(300, rng, 30.0, [1, 0, 0])
    est = bias_at_rest(np.vstack((g2, g1)), np.vstack((a2, a1)), FS)
    assert np.allclose(est.bias, BIAS, atol=math.radians(0.03))
    with pytest.raises(CalibrationError, match="still data"):
        bias_at_rest(g2, a2, FS)


def test_tracker_startup_and_tracking():
    rng = np.random.default_rng(3)
    tr = RestBiasTracker(FS)
    gyr, acc, mag = still(150, rng)
    for i in range(150):
        tr.update(gyr[i], acc[i], mag[i])
    assert not tr.valid  # 1.5 s is less than the 2 s start-up
    gyr, acc, mag = still(100, rng)
    for i in range(100):
        tr.update(gyr[i], acc[i], mag[i])
    assert tr.valid and tr.at_rest
    assert np.allclose(tr.bias, BIAS, atol=math.radians(0.03))
    # the bias drifts by 0.3 deg/s on x: at rest the tracker follows it
    drifted = BIAS + np.radians([0.3, 0.0, 0.0])
    gyr, acc, mag = still(30000, rng, bias=drifted)
    for i in range(len(gyr)):
        tr.update(gyr[i], acc[i], mag[i])
    assert np.allclose(tr.bias, drifted, atol=math.radians(0.03))


def test_tracker_does_not_absorb_slow_rotation():
    rng = np.random.default_rng(4)
    tr = RestBiasTracker(FS, initial_bias=BIAS)
    # 2 deg/s about the vertical (invisible to the accelerometer), then about a horizontal axis
    for axis in ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]):
        q0 = Q.IDENTITY
        gyr, acc, mag = rotating(3000, rng, 2.0, axis, q0=q0)
        for i in range(len(gyr)):
            tr.update(gyr[i], acc[i], mag[i])
        assert not tr.at_rest
        assert np.allclose(tr.bias, BIAS, atol=math.radians(0.01))


def test_tracker_startup_waits_for_stillness_not_rotation():
    rng = np.random.default_rng(5)
    tr = RestBiasTracker(FS)
    gyr, acc, mag = rotating(1000, rng, 2.0, [0.0, 1.0, 0.0])  # tilting: seen by the accelerometer
    for i in range(len(gyr)):
        tr.update(gyr[i], acc[i], mag[i])
    assert not tr.valid
    gyr, acc, mag = rotating(1000, rng, 2.0, [0.0, 0.0, 1.0], q0=Q.IDENTITY)  # about Up: seen by the magnetometer
    for i in range(len(gyr)):
        tr.update(gyr[i], acc[i], mag[i])
    assert not tr.valid


def test_tracker_rejects_bad_arguments():
    with pytest.raises(ValueError):
        RestBiasTracker(0.0)
    with pytest.raises(ValueError):
        RestBiasTracker(100.0, tau_s=-1.0)
