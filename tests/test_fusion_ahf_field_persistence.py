"""The AHF's persistence of a field off its reference (``mag_new_time``, ``gyr_g_sensitivity``).

Once a rest has confirmed the field reference, a field that differs from it is taken for the new one
over ``mag_new_time`` instead of ``recovery_time``, and sooner the more linear acceleration the
gyroscope endures (its drift grows with it). Both backends.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS

RATE = 100.0
FIELD = np.array([0.0, 20.0, -40.0])  # uT, body aligned with ENU: north and down


def _run(backend: str, shake: float, step_at: float = 10.0, until: float = 13.0, **params) -> dict:
    """A level sensor at rest for 4 s, then (``shake`` m/s^2 amplitude, 3 Hz, along Up) shaken in
    place; the field 8 % stronger from ``step_at``. Returns the filter's state at ``until``."""
    rng = np.random.default_rng(3)
    n = int(until * RATE)
    t = np.arange(n) / RATE
    gyr = rng.normal(0.0, 0.002, (n, 3))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + rng.normal(0.0, 0.02, (n, 3))
    moving = t >= 4.0
    acc[moving, 2] += shake * np.sin(2.0 * np.pi * 3.0 * t[moving])
    mag = np.tile(FIELD, (n, 1)) + rng.normal(0.0, 0.1, (n, 3))
    mag[t >= step_at] *= 1.08
    f = AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **params)
    f.update_batch(gyr, acc, mag)
    return f.state


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_off_a_confirmed_reference_persists_longer(backend):
    # 3 s after the field changed, its persistence measure has risen over recovery_time (5 s) without
    # mag_new_time, over mag_new_time (20 s) with it: 1 - exp(-3/5) = 0.45 against 1 - exp(-3/20) = 0.14
    new = _run(backend, 0.0)["mag_disturbed"]
    old = _run(backend, 0.0, mag_new_time=0.0)["mag_disturbed"]
    assert 0.35 < old < 0.55
    assert 0.08 < new < 0.2


@pytest.mark.parametrize("backend", BACKENDS)
def test_linear_acceleration_shortens_the_persistence(backend):
    # shaken by 5 m/s^2 at 3 Hz, the norm's squared deviation from g averages 12.5 (m/s^2)^2; after 6 s
    # of its 5 s low-pass about 10.5: gyr_g_sensitivity 0.1 deg/s/g over 1 deg in 36 s is 0.367 per
    # m/s^2, (0.367^2 * 10.5) = 1.4, so the time constant is 5 + 15 / 2.4 = 11 s instead of 20 s:
    # 1 - exp(-3/11) = 0.24 against 0.14; without the sensitivity it stays at 20 s
    still = _run(backend, 0.0)
    shaken = _run(backend, 5.0)
    blind = _run(backend, 5.0, gyr_g_sensitivity=0.0)
    assert shaken["acc_lin_sq_lp"] == pytest.approx(10.5, rel=0.1)
    assert still["acc_lin_sq_lp"] < 0.01
    assert 0.2 < shaken["mag_disturbed"] < 0.27
    assert blind["mag_disturbed"] == pytest.approx(still["mag_disturbed"], rel=0.01)


@pytest.mark.parametrize("backend", BACKENDS)
def test_before_a_rest_the_persistence_is_recovery_time(backend):
    # started shaken (no rest seen): the first field counts over recovery_time, as without the option
    def moving_start(**params):
        rng = np.random.default_rng(5)
        n = int(8.0 * RATE)
        t = np.arange(n) / RATE
        gyr = np.zeros((n, 3))
        gyr[:, 2] = 0.6 * np.sin(2.0 * np.pi * 0.5 * t)  # turning back and forth: never at rest
        gyr += rng.normal(0.0, 0.002, (n, 3))
        acc = np.tile([0.0, 0.0, 9.81], (n, 1))
        mag = np.tile(FIELD, (n, 1))
        mag[t >= 5.0] *= 1.08
        f = AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **params)
        q = f.update_batch(gyr, acc, mag)
        return q, f.state

    q_new, s_new = moving_start()
    q_old, s_old = moving_start(mag_new_time=0.0)
    assert s_new["rest_seen"] == 0.0
    assert s_new["mag_disturbed"] == s_old["mag_disturbed"] and s_new["mag_disturbed"] > 0.3
    assert np.array_equal(q_new, q_old)


@pytest.mark.parametrize("backend", BACKENDS)
def test_flags_mode_ignores_the_option(backend):
    a = _run(backend, 3.0, continuous=False)
    b = _run(backend, 3.0, continuous=False, mag_new_time=0.0, gyr_g_sensitivity=0.0)
    assert np.array_equal(a["q"], b["q"]) and a["acc_lin_sq_lp"] == 0.0
