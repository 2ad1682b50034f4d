"""AHF motion bias and the heading correction (continuous mode, ``bias_clean_heading``), both backends.

The motion bias absorbs the rate of the correction the filter applies. A field whose norm is off its
reference is off in direction by a like angle (the principle that lengthens the heading time constant
from ``mag_tau_clean`` to ``mag_tau``), so the heading corrections it causes are its own error as much
as the gyroscope's drift; with ``bias_clean_heading`` the bias learns from the heading's part only as
far as the field is at its reference norm.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion import quaternion as Q

RATE = 100.0
DT = 1.0 / RATE
G = 9.81
DIP = math.radians(60.0)

BACKENDS = ["python", pytest.param("c", marks=pytest.mark.skipif(not accel.available(),
                                                                  reason="_ahf_accel not built"))]


def _turning_through_a_wavy_field(norm_factor: float, n: int = 4000, t_move: float = 5.0, mag_noise: float = 0.1):
    """A level sensor at rest for ``t_move`` s (a rest sets the bias: the gyroscope has none), then
    turning about the vertical at 0.3 rad/s through a field whose direction swings 3 deg about the
    vertical at 0.05 Hz (a field that varies from place to place) and whose norm is then
    ``norm_factor`` times the one at rest. Returns gyr, acc, mag (N, 3), with small noise (the
    magnetometer's ``mag_noise`` uT)."""
    t = np.arange(n) * DT
    moving = t >= t_move
    yaw = np.where(moving, 0.3 * (t - t_move), 0.0)
    q = Q.from_rotation_vector(np.stack([np.zeros(n), np.zeros(n), yaw], axis=1))
    swing = np.where(moving, math.radians(3.0) * np.sin(2 * np.pi * 0.05 * (t - t_move)), 0.0)
    scale = np.where(moving, norm_factor, 1.0)
    base = 50.0 * np.array([0.0, math.cos(DIP), -math.sin(DIP)])
    c, s = np.cos(swing), np.sin(swing)
    field = scale[:, None] * np.stack([-s * base[1], c * base[1], np.full(n, base[2])], axis=1)
    rng = np.random.default_rng(5)
    mag = Q.rotate_inverse(q, field) + rng.normal(0, 1.0, (n, 3)) * mag_noise
    acc = Q.rotate_inverse(q, np.broadcast_to([0.0, 0.0, G], (n, 3))) + rng.normal(0, 0.02, (n, 3))
    gyr = np.stack([np.zeros(n), np.zeros(n), np.where(moving, 0.3, 0.0)], axis=1) + rng.normal(0, 0.001, (n, 3))
    return gyr, acc, mag


def _bias_z(backend: str, norm_factor: float, mag_noise: float = 0.1, **kw) -> np.ndarray:
    gyr, acc, mag = _turning_through_a_wavy_field(norm_factor, mag_noise=mag_noise)
    f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw)
    _, internals = f.update_batch(gyr, acc, mag, internals=True)
    return np.asarray(internals["bias"])[:, 2]


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_off_its_norm_does_not_teach_the_bias(backend):
    # the field 5 % off its reference norm (inside mag_norm_tol, so it is still followed): the heading
    # follows its swings, and without the rule the bias learns them (the true bias is zero); with it
    # the bias stays as small as with no motion bias at all
    on = _bias_z(backend, 1.05)
    off = _bias_z(backend, 1.05, bias_clean_heading=False)
    none = _bias_z(backend, 1.05, bias_motion_gain=0.0)
    after = slice(1500, None)
    rms_on, rms_off, rms_none = (float(np.sqrt(np.mean(b[after] ** 2))) for b in (on, off, none))
    assert rms_off > math.radians(0.02), math.degrees(rms_off)
    assert rms_on < 0.3 * rms_off, (math.degrees(rms_on), math.degrees(rms_off))
    assert rms_on < 1.5 * rms_none, (math.degrees(rms_on), math.degrees(rms_none))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_at_its_norm_teaches_the_bias_as_before(backend):
    # at the reference norm (an exact magnetometer) the blend is 0 to rounding: the same bias
    on = _bias_z(backend, 1.0, mag_noise=0.0)
    off = _bias_z(backend, 1.0, mag_noise=0.0, bias_clean_heading=False)
    assert float(np.max(np.abs(off[1500:]))) > math.radians(0.01)  # the heading does teach it here
    assert np.allclose(on, off, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_flags_and_paper_mode_do_not_use_it(backend):
    gyr, acc, mag = _turning_through_a_wavy_field(1.03, n=2000)
    for mode in ({"continuous": False}, dict(ahf.PAPER_PARAMETERS)):
        a = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **mode).update_batch(gyr, acc, mag)
        b = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **mode,
                                     bias_clean_heading=False).update_batch(gyr, acc, mag)
        assert np.array_equal(a, b)
