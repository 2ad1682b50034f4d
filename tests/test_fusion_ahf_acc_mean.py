"""The accelerometer read as its gyro-compensated mean over ``acc_mean_time`` (10 ms by default).

A sensor sampled at 285.7 Hz (BROAD's rate) rests, then turns about a tilted axis while a 40 Hz
vibration of 2.5 m/s^2 RMS per axis shakes it (4.3 m/s^2 in all: BROAD trial 26's 20-60 Hz band,
a phone's vibration motor next to the sensor), and the field it moves into is turned 5 deg from the rest's. Read sample by sample, the
vibration tilts the raw reading's vertical by up to tens of degrees, the field's dip against it is
off by as much, and eq. 21's joint lambda (which bounds the heading's rate) stays at its floor; the
mean over 10 ms is closer to gravity, so lambda is higher and the heading follows the new field
sooner. A rotation does not make the mean lag (it is turned with the gyroscope), and at 100 Hz the
mean is the reading itself: bit for bit as with ``acc_mean_time=0``. Both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion import quaternion as quat
from tests.ahf_backends import BACKENDS, run_states

RATE = 2000.0 / 7.0  # Hz, BROAD's
FIELD = np.array([0.0, 20.0, -40.0])  # uT, earth frame (ENU): north and down
REST = 10.0  # s at rest before the motion


def _axis_angle(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate(([math.cos(angle / 2)], math.sin(angle / 2) * axis))


def _recording(vibration: float = 2.5, field_turn_deg: float = 5.0, rate_rad_s: float = 0.6,
               duration: float = 40.0, sample_rate: float = RATE, seed: int = 3):
    """Rest for ``REST`` s, then a turn at ``rate_rad_s`` about an axis 30 deg off Up, with a 40 Hz
    vibration of ``vibration`` m/s^2 RMS per axis (and 0.04 rad/s on the gyroscope) from the turn's start;
    the field from the turn's start turned by ``field_turn_deg`` about Up (another place's field).
    Returns gyr, acc, mag, the true orientation and the times."""
    rng = np.random.default_rng(seed)
    n = int(duration * sample_rate)
    t = np.arange(n) / sample_rate
    moving = t >= REST
    axis = np.array([math.sin(math.radians(30.0)), 0.0, math.cos(math.radians(30.0))])
    angle = np.where(moving, rate_rad_s * (t - REST), 0.0)
    q = np.array([_axis_angle(axis, a) for a in angle])
    inv = quat.conjugate(q)
    acc = quat.rotate(inv, np.tile([0.0, 0.0, 9.81], (n, 1))) + rng.normal(0.0, 0.02, (n, 3))
    turn = math.radians(field_turn_deg)
    moved = np.array([[math.cos(turn), -math.sin(turn), 0.0], [math.sin(turn), math.cos(turn), 0.0],
                      [0.0, 0.0, 1.0]]) @ FIELD
    field = np.where(moving[:, None], moved, FIELD)
    mag = quat.rotate(inv, field) + rng.normal(0.0, 0.1, (n, 3))
    gyr = np.where(moving[:, None], rate_rad_s * axis, 0.0) + rng.normal(0.0, 0.002, (n, 3))
    phase = rng.uniform(0.0, 2 * math.pi, 3)
    f_v = 40.0
    shake = np.sin(2 * math.pi * f_v * t[:, None] + phase) * math.sqrt(2.0)
    acc += moving[:, None] * vibration * shake
    gyr += moving[:, None] * 0.04 * np.roll(shake, 1, axis=1)
    # the truth for the heading is the field's north where the sensor is
    q_ref = np.where(moving[:, None], quat.multiply(np.tile(_axis_angle([0, 0, 1], -turn), (n, 1)), q), q)
    return gyr, acc, mag, q_ref, t


def _run(backend: str, gyr, acc, mag, sample_rate=RATE, **params):
    """q and the states after every sample."""
    return run_states(backend, gyr, acc, mag, sample_rate=sample_rate, **params)


@pytest.mark.parametrize("backend", BACKENDS)
def test_vibration_keeps_the_heading_rate(backend):
    """Under the vibration the joint lambda is several times higher with the 10 ms mean than with
    the raw readings, and the heading follows the moved field sooner."""
    gyr, acc, mag, q_ref, t = _recording()
    out = {}
    for label, kw in (("mean", {}), ("raw", dict(acc_mean_time=0.0))):
        q, s = _run(backend, gyr, acc, mag, **kw)
        heading = np.degrees(np.abs(metrics.heading_error(q, q_ref)))
        window = (t > REST + 5.0) & (t < REST + 15.0)
        out[label] = (np.median(s[window, ahf.S_LAMBDA]), heading[(t > REST + 8.0) & (t < REST + 12.0)].mean())
    (lam_mean, h_mean), (lam_raw, h_raw) = out["mean"], out["raw"]
    assert lam_raw < 0.15  # the floor is lambda_min, 0.1
    assert lam_mean > 4.0 * lam_raw, (lam_mean, lam_raw)
    assert h_mean < 0.7 * h_raw, (h_mean, h_raw)


@pytest.mark.parametrize("backend", BACKENDS)
def test_mean_does_not_lag_a_rotation(backend):
    """Turning at 3 rad/s about an axis 30 deg off Up with no vibration, the mean stays within 0.1
    deg of the true vertical in the body frame on average (0.07 measured; the same low-pass not
    turned with the gyroscope lags by 0.56 deg here, and a single reading's noise is 0.15 deg)."""
    gyr, acc, mag, q_ref, t = _recording(vibration=0.0, rate_rad_s=3.0, duration=14.0)
    _, s = _run(backend, gyr, acc, mag)
    m = s[:, ahf.S_ACC_MEAN:ahf.S_ACC_MEAN + 3]
    up = quat.rotate(quat.conjugate(q_ref), np.tile([0.0, 0.0, 1.0], (len(t), 1)))
    turning = t > REST + 0.5
    cos = np.sum(m[turning] * up[turning], axis=1) / np.linalg.norm(m[turning], axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).mean() < 0.1


@pytest.mark.parametrize("backend", BACKENDS)
def test_at_100_hz_the_reading_is_the_mean(backend):
    """At 100 Hz one sample covers the 10 ms: the output is the same bit for bit as without the mean."""
    gyr, acc, mag, _, _ = _recording(duration=20.0, sample_rate=100.0)
    q_default, _ = _run(backend, gyr, acc, mag, sample_rate=100.0)
    q_off, _ = _run(backend, gyr, acc, mag, sample_rate=100.0, acc_mean_time=0.0)
    assert q_default.tobytes() == q_off.tobytes()
    q_long, _ = _run(backend, gyr, acc, mag, sample_rate=100.0, acc_mean_time=0.05)
    assert q_long.tobytes() != q_off.tobytes()  # a longer time does average at 100 Hz
