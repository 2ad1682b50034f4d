"""The AHF's heading drift measured from the trend of the heading innovation (``heading_drift``).

After a rest, a sensor swings in a field 8 % stronger than the rest's and turned by 3 deg (a place's
offset, as BROAD's sensor reads when lifted off its rest position). The gyroscope either holds the
heading or drifts about Up at a constant rate. The field alone cannot tell the two apart at any one
time; its trend can: the offset stays, the drift grows. Both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS, run_states

RATE = 100.0
FIELD = np.array([0.0, 20.0, -40.0])  # uT, earth frame (ENU): north and down
REST = 20.0  # s at rest before the swing


def _recording(drift_dps: float, turn_deg: float = 3.0, duration: float = 140.0, seed: int = 7):
    """Rest for ``REST`` s, then a roll swing (20 deg, 0.4 Hz) while the field reads 8 % stronger and
    3 deg turned about Up; the gyroscope's z reads ``drift_dps`` deg/s more from the swing on."""
    rng = np.random.default_rng(seed)
    n = int(duration * RATE)
    t = np.arange(n) / RATE
    moving = t >= REST
    amp, f = math.radians(20.0), 0.4
    roll = np.where(moving, amp * np.sin(2.0 * math.pi * f * (t - REST)), 0.0)
    rate = np.where(moving, amp * 2.0 * math.pi * f * np.cos(2.0 * math.pi * f * (t - REST)), 0.0)
    q = np.stack([np.cos(roll / 2), np.sin(roll / 2), np.zeros(n), np.zeros(n)], axis=1)
    c, s = math.cos(math.radians(turn_deg)), math.sin(math.radians(turn_deg))
    turned = np.array([c * FIELD[0] + s * FIELD[1], -s * FIELD[0] + c * FIELD[1], FIELD[2]]) * 1.08
    field = np.where(moving[:, None], turned, FIELD)
    inv = quat.conjugate(q)
    acc = quat.rotate(inv, np.tile([0.0, 0.0, 9.81], (n, 1))) + rng.normal(0.0, 0.02, (n, 3))
    mag = quat.rotate(inv, field) + rng.normal(0.0, 0.1, (n, 3))
    gyr = np.stack([rate, np.zeros(n), np.zeros(n)], axis=1) + rng.normal(0.0, 0.002, (n, 3))
    gyr[moving, 2] += math.radians(drift_dps)
    return gyr, acc, mag, q, t


def _run(backend: str, drift_dps: float, turn_deg: float, **params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading error (deg) and measured drift rate (deg/s) after every sample, and the times."""
    gyr, acc, mag, q_ref, t = _recording(drift_dps, turn_deg)
    q, states = run_states(backend, gyr, acc, mag, sample_rate=RATE, **params)
    return np.degrees(metrics.heading_error(q, q_ref)), np.degrees(states[:, ahf.S_HDG_RATE]), t


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_drifting_gyroscope_is_measured_and_followed(backend):
    # 0.05 deg/s about Up (BROAD 15's measured drift) in a field 8 % off its rest reference (weighted
    # low, averaged long): the innovation's trend measures it (the sign: the field turns against the
    # estimate) and the heading is turned by it; the motion bias takes part of it in later on
    he_on, d, t = _run(backend, 0.05, 0.0, heading_drift=True, heading_drift_rate=0.3)
    he_off, d_off, _ = _run(backend, 0.05, 0.0, heading_drift=False)
    late = t >= 60.0
    assert np.all(d_off == 0.0)
    assert -0.05 < d[(t >= 80.0) & (t < 100.0)].mean() < -0.025
    assert _rms(he_on[late]) < 0.7 * _rms(he_off[late])


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_offset_passes_where_a_drift_stays(backend):
    # the field turned by 3 deg (no drift) moves the innovation's low-pass once, at the rate of a step
    # over mag_tau (0.33 deg/s, near heading_drift_rate: a quiet field's step is taken in as a drift
    # for a while); its trend passes: at the end the measured rate is a small part of its largest,
    # where a drift's stays most of it
    _he, d_step, t = _run(backend, 0.0, 3.0, heading_drift=True, heading_drift_rate=0.3)
    _he, d_drift, _t = _run(backend, 0.05, 0.0, heading_drift=True, heading_drift_rate=0.3)
    assert abs(d_step[-1]) < 0.2 * np.abs(d_step).max()
    assert abs(d_drift[-1]) > 0.5 * np.abs(d_drift).max()
    # a tighter soft bound takes in less of the step
    _he, d_tight, _t = _run(backend, 0.0, 3.0, heading_drift=True, heading_drift_rate=0.05)
    assert np.abs(d_tight).max() < 0.5 * np.abs(d_step).max()


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_change_before_a_rest_or_off(backend):
    # without a rest the bias is not measured and the trend is not the gyroscope's: nothing changes,
    # bit for bit (the swing from the first sample on)
    gyr, acc, mag, _q, t = _recording(0.05)
    keep = t >= REST
    runs = [AdaptiveHybridFilter(sample_rate=RATE, backend=backend, heading_drift=on).update_batch(
        gyr[keep], acc[keep], mag[keep]) for on in (True, False)]
    assert runs[0].tobytes() == runs[1].tobytes()
    paper = [AdaptiveHybridFilter(sample_rate=RATE, backend=backend, continuous=False, heading_drift=on)
             .update_batch(gyr, acc, mag) for on in (True, False)]
    assert paper[0].tobytes() == paper[1].tobytes()


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="mag_tau_max"):
        AdaptiveHybridFilter(heading_drift=True, mag_tau_max=0.0)
    with pytest.raises(ValueError, match="heading_drift_rate"):
        AdaptiveHybridFilter(heading_drift=True, heading_drift_rate=0.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_default_is_inactive_where_its_averaging_times_are_off(backend):
    # on by default, but with the heading time constant (or its cap) turned off there is nothing to
    # average over: no error, and the same output as with the option off
    gyr, acc, mag, _q, _t = _recording(0.05)
    for kw in (dict(mag_tau=0.0), dict(mag_tau_max=0.0)):
        default = AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw).update_batch(gyr, acc, mag)
        off = AdaptiveHybridFilter(sample_rate=RATE, backend=backend, heading_drift=False, **kw).update_batch(
            gyr, acc, mag)
        assert default.tobytes() == off.tobytes()
    assert AdaptiveHybridFilter().params["heading_drift"] is True
