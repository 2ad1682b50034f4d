"""The field's recovery thresholds widened by the tilt the accelerometer made (``recovery_tilt``).

A sensor rests facing north, then is pushed east with a sustained acceleration (a sled: no rotation
about a horizontal axis, so the gyroscope sees none of the tilt) while it turns slowly about Up. The
estimate follows the apparent vertical, tilted about north by atan(lin / g); the field read through
that tilt shows a heading offset of about tan(dip) times it, which raises a field recovery's level
and turns a heading that is right, faster. With ``recovery_tilt`` (the default) that tilt, made by
the accelerometer's correction without the gyroscope, widens the field's thresholds and the level
stays low. (The heading still follows the field's offset at the normal rate, ``mag_tau``: a tilt
that lasts is a limit of any field heading.) A heading error the gyroscope missed, with no such
tilt, raises the same level with and without it. Both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS

RATE = 100.0
FIELD = np.array([0.0, 20.0, -40.0])  # uT, earth frame (ENU): north and down (tan(dip) = 2)
REST = 20.0  # s at rest before the push or the jump


def _recording(lin: float = 0.0, missed_deg: float = 0.0, duration: float = 30.0, seed: int = 5):
    """Rest for ``REST`` s facing north, then a turn about Up at 0.1 rad/s that starts with a 0.1 s
    jump of ``missed_deg`` the gyroscope does not report, and an east acceleration ramped to ``lin``
    m/s^2 over 1 s and held."""
    rng = np.random.default_rng(seed)
    n = int(duration * RATE)
    t = np.arange(n) / RATE
    moving = t >= REST
    w = 0.1
    yaw = np.where(moving, w * (t - REST), 0.0) + math.radians(missed_deg) * np.clip((t - REST) / 0.1, 0.0, 1.0)
    q = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], axis=1)
    specific = np.tile([0.0, 0.0, 9.81], (n, 1))
    specific[:, 0] += lin * np.clip(t - REST, 0.0, 1.0)
    inv = quat.conjugate(q)
    acc = quat.rotate(inv, specific) + rng.normal(0.0, 0.02, (n, 3))
    mag = quat.rotate(inv, np.tile(FIELD, (n, 1))) + rng.normal(0.0, 0.1, (n, 3))
    gyr = np.stack([np.zeros(n), np.zeros(n), np.where(moving, w, 0.0)], axis=1) + rng.normal(0.0, 0.002, (n, 3))
    return gyr, acc, mag, q, t


def _run(backend: str, gyr, acc, mag, q_ref, **params):
    """Inclination and heading errors (deg) and the states after every sample."""
    f = AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **params)
    q = np.empty((gyr.shape[0], 4))
    states = np.empty((gyr.shape[0], ahf.N_STATE))
    f._batchfn(f._pp, f._s, gyr, acc, mag, None, q, states)
    return (np.degrees(metrics.inclination_error(q, q_ref)), np.degrees(np.abs(metrics.heading_error(q, q_ref))),
            states)


@pytest.mark.parametrize("backend", BACKENDS)
def test_tilt_the_accelerometer_made_starts_no_recovery(backend):
    lin = 1.0  # m/s^2: an apparent vertical 5.8 deg off, its image in the field's heading 11.6 deg
    gyr, acc, mag, q_ref, t = _recording(lin=lin)
    inc0, hdg0, s0 = _run(backend, gyr, acc, mag, q_ref, recovery_tilt=False)
    inc1, hdg1, s1 = _run(backend, gyr, acc, mag, q_ref)
    after = (t >= REST) & (t < REST + 6.0)
    # the estimate follows the apparent vertical in both (the push is sustained)
    tilt = math.degrees(math.atan2(lin, 9.81))
    assert inc0[t >= REST + 5.0].mean() > 0.8 * tilt and inc1[t >= REST + 5.0].mean() > 0.8 * tilt
    # the tilt about north the inclination correction made is measured (summed over recovery_tau)
    made = np.degrees(np.abs(s1[after, ahf.S_ACC_ROT])).max()
    assert 0.3 * tilt < made < 1.2 * tilt
    # without the option the field's offset raises the recovery level, which turns the right heading
    # off faster; with it the level stays low and the heading's excursion is smaller
    assert s0[after, ahf.S_BOOST].max() > 0.15
    assert s1[after, ahf.S_BOOST].max() < 0.4 * s0[after, ahf.S_BOOST].max()
    assert hdg1[after].max() < hdg0[after].max() - 1.0
    # until the push the two are the same filter
    before = t < REST
    assert np.array_equal(s0[before, ahf.S_Q:ahf.S_Q + 4], s1[before, ahf.S_Q:ahf.S_Q + 4])


@pytest.mark.parametrize("backend", BACKENDS)
def test_heading_error_without_tilt_recovers_alike(backend):
    gyr, acc, mag, q_ref, t = _recording(missed_deg=12.0)
    _, hdg0, s0 = _run(backend, gyr, acc, mag, q_ref, recovery_tilt=False)
    _, hdg1, s1 = _run(backend, gyr, acc, mag, q_ref)
    after = t >= REST
    # no tilt is made (the accelerometer agrees with the gyroscope): the measure stays near 0
    assert np.degrees(np.abs(s1[after, ahf.S_ACC_ROT])).max() < 0.2
    # so the field raises the same recovery level and the heading comes back as fast
    assert s0[after, ahf.S_BOOST].max() > 0.15
    assert abs(s1[after, ahf.S_BOOST].max() - s0[after, ahf.S_BOOST].max()) < 0.01
    at3 = (t >= REST + 3.0) & (t < REST + 3.1)
    assert abs(hdg1[at3].mean() - hdg0[at3].mean()) < 0.1


def test_option_on_by_default_and_layout():
    assert AdaptiveHybridFilter(sample_rate=RATE, backend="python")._pp[ahf.P_RECOVERY_TILT] == 1.0
    assert AdaptiveHybridFilter(sample_rate=RATE, backend="python", recovery_tilt=False)._pp[ahf.P_RECOVERY_TILT] == 0.0
    # off in paper mode (a continuous-mode extension)
    f = AdaptiveHybridFilter(sample_rate=RATE, backend="python", continuous=False)
    assert f._pp[ahf.P_CONTINUOUS] == 0.0
    # the state fields' names and places
    names = [name for name, _ in ahf.STATE_FIELDS]
    for name, at in (("acc_tilt_north", ahf.S_ACC_ROT), ("acc_tilt_north_slow", ahf.S_ACC_ROT_SLOW)):
        assert sum(n for _, n in ahf.STATE_FIELDS[:names.index(name)]) == at
