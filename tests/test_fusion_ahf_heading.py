"""AHF heading correction (continuous mode): how fast the heading follows the field, over both backends.

The heading time constant goes from ``mag_tau_clean`` in a field whose norm matches its reference to
``mag_tau`` in a field whose norm is off it (a slightly wrong field: a magnet near the sensor, a
building's field that varies from place to place), whose direction is then off by a like angle; such a
field that also moves against the rotation (in the frame the gyroscope carries) is averaged longer,
up to ``mag_tau_max``, once a rest has measured the bias.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion import quaternion as Q
from tests.ahf_backends import BACKENDS

RATE = 100.0
DT = 1.0 / RATE
G = 9.81
DIP = math.radians(60.0)


def _turning_through_a_field_step(step_deg: float, norm_factor: float, t_step: float = 20.0,
                                  t_end: float = 30.0):
    """A level sensor turning about the vertical at 0.6 rad/s (never at rest) in a 50 uT field at 60 deg
    dip; at ``t_step`` the field turns by ``step_deg`` about the vertical and its norm is multiplied by
    ``norm_factor``. Returns gyr, acc, mag (N, 3), the true orientations (N, 4) and the step's index."""
    n = int(t_end * RATE)
    w = 0.6
    t = np.arange(n) * DT
    q = Q.from_rotation_vector(np.stack([np.zeros(n), np.zeros(n), w * t], axis=1))
    field = 50.0 * np.array([0.0, math.cos(DIP), -math.sin(DIP)])
    i0 = int(t_step * RATE)
    fields = np.broadcast_to(field, (n, 3)).copy()
    c, s = math.cos(math.radians(step_deg)), math.sin(math.radians(step_deg))
    turned = norm_factor * np.array([c * field[0] - s * field[1], s * field[0] + c * field[1], field[2]])
    fields[i0:] = turned
    mag = Q.rotate_inverse(q, fields)
    acc = Q.rotate_inverse(q, np.broadcast_to([0.0, 0.0, G], (n, 3)))
    gyr = np.broadcast_to([0.0, 0.0, w], (n, 3)).copy()
    return gyr, acc, mag, q, i0


def _heading_deg(q: np.ndarray) -> np.ndarray:
    """Heading (rotation about earth Up) of level orientations, degrees."""
    return np.degrees(2.0 * np.arctan2(q[:, 3], q[:, 0]))


def _fraction_left(backend: str, norm_factor: float, after: float, **kw) -> float:
    """Share of a 3 deg turn of the field (with its norm times ``norm_factor``) not yet followed by the
    estimated heading ``after`` seconds later (the estimate follows the field: north turns by 3 deg)."""
    gyr, acc, mag, q, i0 = _turning_through_a_field_step(3.0, norm_factor)
    f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw)
    est = f.update_batch(gyr, acc, mag)
    # the estimate's heading relative to the truth; after the field turns by +3 deg (north moves
    # towards -x, east of it), the estimate settles 3 deg the other way
    d = (_heading_deg(est) - _heading_deg(q) + 180.0) % 360.0 - 180.0
    before = d[i0 - 1]
    assert abs(before) < 0.2, before  # converged on the undisturbed field
    i = i0 + int(after * RATE)
    return float((d[i] - (-3.0)) / (before - (-3.0)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_heading_follows_a_clean_field_with_mag_tau_clean(backend):
    # a 3 deg turn (below the recovery trigger) in a field of unchanged norm: exp(-t / mag_tau_clean)
    left = _fraction_left(backend, 1.0, 5.0)
    assert left == pytest.approx(math.exp(-1.0), abs=0.06), left
    assert _fraction_left(backend, 1.0, 5.0, mag_tau_clean=2.5) < 0.2


@pytest.mark.parametrize("backend", BACKENDS)
def test_heading_averages_a_slightly_wrong_field_longer(backend):
    # the same turn with the norm off the reference by 2 % (a third of mag_norm_tol, so the field's
    # weight is still 1): followed with mag_tau, 9 s, not 5 s
    left = _fraction_left(backend, 1.02, 5.0)
    assert left == pytest.approx(math.exp(-5.0 / 9.0), abs=0.06), left
    assert left > _fraction_left(backend, 1.0, 5.0) + 0.12
    # with both time constants equal the norm does not matter to the heading's own law (it still
    # decides how much of the heading correction the motion bias learns: bias_clean_heading)
    same = _fraction_left(backend, 1.02, 5.0, mag_tau=5.0, bias_clean_heading=False)
    assert same == pytest.approx(_fraction_left(backend, 1.0, 5.0, bias_clean_heading=False), abs=0.02)


def test_heading_time_constants_are_free_parameters():
    for name in ("mag_tau", "mag_tau_clean"):
        assert ahf.AdaptiveHybridFilter._DEFAULTS[name] in ahf.FREE_PARAMETERS[name]
    with pytest.raises(ValueError, match="mag_tau_clean"):
        ahf.AdaptiveHybridFilter(mag_tau_clean=-1.0)


# ---- a field that moves against the rotation (mag_inconsistency, mag_timing, mag_tau_max) ----------

def _swinging_with_a_magnet(offset_ut: float, rest_s: float = 10.0, t_end: float = 70.0, jump_deg: float = 0.0):
    """A level sensor at rest for ``rest_s``, then swung about the vertical (60 deg at 0.1 Hz) in a
    50 uT field at 60 deg dip. From ``rest_s + 5`` s a magnet fixed to the sensor adds ``offset_ut``
    along its y axis (north at rest: a field off its reference by up to 3 % that turns with the sensor,
    so that in the earth frame it moves against the rotation); or, with ``jump_deg``, the field itself
    turns by that much then, at its norm (as after a rotation the gyroscope missed). Returns gyr, acc,
    mag (N, 3), the true orientations (N, 4) and the index where the change starts."""
    n = int(t_end * RATE)
    t = np.arange(n) * DT
    amp, w = math.radians(60.0), 2.0 * math.pi * 0.1
    moving = np.clip(t - rest_s, 0.0, None)
    yaw = amp * np.sin(w * moving)
    rate = np.where(t > rest_s, amp * w * np.cos(w * moving), 0.0)
    q = Q.from_rotation_vector(np.stack([np.zeros(n), np.zeros(n), yaw], axis=1))
    field = 50.0 * np.array([0.0, math.cos(DIP), -math.sin(DIP)])
    i0 = int((rest_s + 5.0) * RATE)
    fields = np.broadcast_to(field, (n, 3)).copy()
    c, s = math.cos(math.radians(jump_deg)), math.sin(math.radians(jump_deg))
    fields[i0:] = [c * field[0] - s * field[1], s * field[0] + c * field[1], field[2]]
    mag = Q.rotate_inverse(q, fields)
    mag[i0:, 1] += offset_ut
    acc = Q.rotate_inverse(q, np.broadcast_to([0.0, 0.0, G], (n, 3)))
    gyr = np.stack([np.zeros(n), np.zeros(n), rate], axis=1)
    return gyr, acc, mag, q, i0


def _heading_error_deg(backend: str, data, **kw) -> np.ndarray:
    gyr, acc, mag, q, _ = data
    est = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw).update_batch(gyr, acc, mag)
    return (_heading_deg(est) - _heading_deg(q) + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_moving_against_the_rotation_is_averaged_longer(backend):
    # a 3 uT magnet on the sensor (6 % of the field), after a rest has measured the bias: its field
    # turns with the sensor, so the measured field moves in the frame the gyroscope carries; the
    # heading follows it less than without the inconsistency measure (which is VQF-like: mag_tau only)
    # (heading_drift off: its cap replaces mag_tau_max, and its drift estimate is tested apart)
    data = _swinging_with_a_magnet(3.0)
    i0 = data[4]
    d_on = _heading_error_deg(backend, data, heading_drift=False)[i0:]
    d_off = _heading_error_deg(backend, data, heading_drift=False, mag_inconsistency=0.0)[i0:]
    rms_on, rms_off = float(np.sqrt(np.mean(d_on**2))), float(np.sqrt(np.mean(d_off**2)))
    assert rms_on < 0.9 * rms_off, (rms_on, rms_off)  # 1.14 against 1.33 deg
    # a bound of mag_tau_clean leaves nothing to lengthen: as without the measure, bit for bit (the
    # norm's soft weight, which also reads the measure, off)
    bounded = _heading_error_deg(backend, data, heading_drift=False, mag_tau_max=5.0, mag_norm_scale=0.0)
    assert np.array_equal(bounded[i0:], d_off)
    # with heading_drift (the default) the magnet's field, which turns with the sensor, is no evidence
    # of a drift: the inconsistency measure still keeps the heading closer than without it
    d_drift = _heading_error_deg(backend, data)[i0:]
    d_drift_off = _heading_error_deg(backend, data, mag_inconsistency=0.0)[i0:]
    assert float(np.sqrt(np.mean(d_drift**2))) < 0.9 * float(np.sqrt(np.mean(d_drift_off**2)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_inconsistency_waits_for_a_measured_bias(backend):
    # never at rest: a field turning in the gyroscope's frame cannot be told from a gyroscope bias, so
    # the heading follows the field exactly as without the measure
    data = _swinging_with_a_magnet(3.0, rest_s=0.0)
    assert np.array_equal(_heading_error_deg(backend, data), _heading_error_deg(backend, data, mag_inconsistency=0.0))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_at_its_reference_is_followed_as_before(backend):
    # a 3 deg turn of the field at its own norm after a rest (a state error: a rotation the gyroscope
    # missed, not a disturbance, which changes the norm too): followed with mag_tau_clean, not slowed
    data = _swinging_with_a_magnet(0.0, jump_deg=3.0)
    i0 = data[4]
    d_on = _heading_error_deg(backend, data)
    d_off = _heading_error_deg(backend, data, mag_inconsistency=0.0)
    # the response to the turn alone: against the same run without it (the estimate settles 3 deg the
    # other way, as in _fraction_left)
    d = d_on - _heading_error_deg(backend, _swinging_with_a_magnet(0.0))
    assert abs(d[i0 - 1]) < 1e-9
    left = (d[i0 + int(5.0 * RATE)] + 3.0) / 3.0
    assert left == pytest.approx(math.exp(-1.0), abs=0.08), left
    assert np.abs(d_on - d_off).max() < 0.05


def test_inconsistency_parameters_are_checked():
    assert ahf.AdaptiveHybridFilter._DEFAULTS["mag_tau_max"] in ahf.FREE_PARAMETERS["mag_tau_max"]
    for name in ("mag_inconsistency", "mag_timing", "mag_tau_max"):
        with pytest.raises(ValueError, match=name):
            ahf.AdaptiveHybridFilter(**{name: -1.0})


# ---- the norm's soft weight (mag_norm_scale) ------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_off_its_norm_that_agrees_with_the_rotation_still_corrects(backend):
    # after a rest, the field turns by 3 deg and grows by 10 % (beyond mag_norm_tol: a field varying in
    # place, indoors): the tolerance alone leaves it out until the reference has moved to it (about
    # recovery_time, here ~10 s), the soft weight follows it meanwhile (at 6 s: -0.81 vs +0.04 deg)
    gyr, acc, mag, q, i0 = _swinging_with_a_magnet(0.0, jump_deg=3.0)
    mag = mag.copy()
    mag[i0:] *= 1.10
    data = (gyr, acc, mag, q, i0)
    base = _heading_error_deg(backend, _swinging_with_a_magnet(0.0))
    soft = _heading_error_deg(backend, data) - base
    hard = _heading_error_deg(backend, data, mag_norm_scale=0.0) - base
    j = i0 + int(6.0 * RATE)
    assert abs(hard[j]) < 0.3, hard[j]  # left out
    assert soft[j] < -0.5, soft[j]  # towards the turned field (-3 deg)
    # the disturbance bookkeeping keeps the tolerance: the same rejection flags as without it
    f_soft = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend)
    f_soft.update_batch(gyr, acc, mag)
    f_hard = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, mag_norm_scale=0.0)
    f_hard.update_batch(gyr, acc, mag)
    assert f_soft.internals["mag_ref_norm"] == f_hard.internals["mag_ref_norm"]


def test_norm_scale_is_checked():
    assert ahf.AdaptiveHybridFilter._DEFAULTS["mag_norm_scale"] in ahf.FREE_PARAMETERS["mag_norm_scale"]
    with pytest.raises(ValueError, match="mag_norm_scale"):
        ahf.AdaptiveHybridFilter(mag_norm_scale=-1.0)


# ---- the rotation's timing error (mag_timing in the heading time constant) ------------------------

def _resting_then_spinning(rate: float, t_end: float = 40.0):
    """A level sensor at rest for 10 s, then turning about the vertical at ``rate`` rad/s in a 50 uT field
    at 60 deg dip whose norm is 2 % off the one at rest; from 25 s the field is turned by 3 deg (a state
    error, as after a rotation the gyroscope missed). Returns gyr, acc, mag, q and the turn's index."""
    n = int(t_end * RATE)
    t = np.arange(n) * DT
    # the rate varies by 20 % at 0.5 Hz (a constant one would look like a gyroscope at full scale)
    tm = np.clip(t - 10.0, 0.0, None)
    yaw = rate * (tm + 0.2 / math.pi * (1.0 - np.cos(math.pi * tm)))
    q = Q.from_rotation_vector(np.stack([np.zeros(n), np.zeros(n), yaw], axis=1))
    field = 50.0 * np.array([0.0, math.cos(DIP), -math.sin(DIP)])
    i0 = int(25.0 * RATE)
    fields = np.broadcast_to(field, (n, 3)).copy()
    fields[int(10.0 * RATE):] *= 1.02
    c, s = math.cos(math.radians(3.0)), math.sin(math.radians(3.0))
    fields[i0:, :2] = np.stack([c * fields[i0:, 0] - s * fields[i0:, 1], s * fields[i0:, 0] + c * fields[i0:, 1]], 1)
    mag = Q.rotate_inverse(q, fields)
    acc = Q.rotate_inverse(q, np.broadcast_to([0.0, 0.0, G], (n, 3)))
    gyr = np.stack([np.zeros(n), np.zeros(n), np.where(t > 10.0, rate * (1.0 + 0.2 * np.sin(math.pi * tm)), 0.0)], axis=1)
    return gyr, acc, mag, q, i0


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_field_read_in_fast_rotation_is_averaged_longer(backend):
    # the same 3 deg turn of a field 2 % off its norm, at 0.6 and 6 rad/s: at 6 rad/s a 0.01 s timing
    # error turns the reading by 3.4 deg, so the field is averaged over a longer time constant
    left = {}
    for rate in (0.6, 6.0):
        data = _resting_then_spinning(rate)
        i0 = data[4]
        d = _heading_error_deg(backend, data)
        left[rate] = (d[i0 + int(5.0 * RATE)] - d[i0 - 1] + 3.0) / 3.0
    assert left[0.6] < 0.65 and left[6.0] > left[0.6] + 0.15, left  # 0.57 and 0.81 left after 5 s
    # without a timing error (mag_timing ~ 0) both are followed alike
    data = _resting_then_spinning(6.0)
    d = _heading_error_deg(backend, data, mag_timing=1e-6)
    assert abs((d[data[4] + int(5.0 * RATE)] - d[data[4] - 1] + 3.0) / 3.0 - left[0.6]) < 0.1
