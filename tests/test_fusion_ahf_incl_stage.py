"""AHF inclination time constant from the low-pass's two stages (continuous mode, ``incl_stage_angle``).

The inclination correction follows the earth-frame accelerometer low-pass with the time constant
``incl_tau``; with ``incl_stage_angle`` that time constant is a Kalman filter's,
``sqrt(measurement error / drift)``: longer while the low-pass carries a slow linear acceleration (its
two stages disagree: what passes the first stage reaches the output) and the gyroscope turns slowly,
``incl_tau`` again in fast rotation, where the gyroscope's scale-factor error makes the drift, and
never longer than ``acc_tau``. Both backends.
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
FIELD = 50.0 * np.array([0.0, math.cos(math.radians(60.0)), -math.sin(math.radians(60.0))])


def _slow_translation(n: int, w: float, amp: float = 1.0, freq: float = 0.2, seed: int = 3):
    """A level sensor turning about the vertical at ``w`` rad/s while it is carried back and forth
    along earth x (``amp`` m/s^2 at ``freq`` Hz, a slow translation the earth-frame low-pass lets
    partly through). Returns gyr, acc, mag (N, 3) with MPU6050-like noise and the true orientations."""
    t = np.arange(n) * DT
    q = Q.from_rotation_vector(np.stack([np.zeros(n), np.zeros(n), w * t], axis=1))
    lin = np.zeros((n, 3))
    lin[:, 0] = amp * np.sin(2 * np.pi * freq * t)
    rng = np.random.default_rng(seed)
    acc = Q.rotate_inverse(q, lin + np.array([0.0, 0.0, G])) + rng.normal(0, 0.033, (n, 3))
    mag = Q.rotate_inverse(q, np.broadcast_to(FIELD, (n, 3))) + rng.normal(0, 0.2, (n, 3))
    gyr = np.broadcast_to([0.0, 0.0, w], (n, 3)) + rng.normal(0, 0.001, (n, 3))
    return gyr, acc, mag, q


def _tilt_deg(q: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    up = Q.rotate_inverse(q, [0.0, 0.0, 1.0])
    up_true = Q.rotate_inverse(q_true, [0.0, 0.0, 1.0])
    return np.degrees(np.arccos(np.clip(np.sum(up * up_true, axis=1), -1.0, 1.0)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_slow_translation_is_averaged_longer(backend):
    # carried back and forth at 0.2 Hz while turning slowly (0.3 rad/s, so never at rest): the
    # low-pass passes about two fifths of the acceleration and the estimate with incl_tau follows
    # it; the longer time constant averages it. (Without the raw-reading cone, which follows a slow
    # acceleration as it follows a push that is never undone: this tests the low-pass's path.)
    n = 6000
    gyr, acc, mag, qt = _slow_translation(n, 0.3)
    q_on = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend,
                                    acc_raw_angle=0.0).update_batch(gyr, acc, mag)
    q_off = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, acc_raw_angle=0.0,
                                     incl_stage_angle=0.0).update_batch(gyr, acc, mag)
    rms_on = float(np.sqrt(np.mean(_tilt_deg(q_on, qt)[2000:] ** 2)))
    rms_off = float(np.sqrt(np.mean(_tilt_deg(q_off, qt)[2000:] ** 2)))
    assert rms_off > 0.3, rms_off  # the low-pass lets the slow translation through
    assert rms_on < 0.85 * rms_off, (rms_on, rms_off)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_stage_disagreement_and_rate_are_low_passed(backend):
    # the state fields the time constant reads: the stages' squared angle grows with a slow
    # translation, and the squared rate is the rate's square
    n = 3000
    f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend)
    gyr, acc, mag, _ = _slow_translation(n, 0.3)
    f.update_batch(gyr, acc, mag)
    moved = f.state["stage_sq_lp"]
    assert f.state["incl_rate_sq_lp"] == pytest.approx(0.09, rel=0.05)
    g = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend)
    gyr, acc, mag, _ = _slow_translation(n, 0.3, amp=0.0)
    g.update_batch(gyr, acc, mag)
    still = g.state["stage_sq_lp"]
    assert still < math.radians(0.1) ** 2 < math.radians(0.5) ** 2 < moved, (still, moved)


def test_time_constant_law():
    # incl_tau 0.5 s, acc_tau 2 s, bias_motion_rate 0.5 rad/s, incl_stage_angle 1 deg
    f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend="python")
    P = f._p_tuple
    S = [0.0] * ahf.N_STATE
    assert ahf._incl_time_constant(P, S, ahf._gait_weight(P, S)) == 0.5  # stages agree: incl_tau
    S[ahf.S_STAGE2_LP] = math.radians(2.0) ** 2
    assert ahf._incl_time_constant(P, S, ahf._gait_weight(P, S)) == pytest.approx(0.5 * math.sqrt(5.0))
    # in fast rotation (3 rad/s) the gyroscope's drift outweighs it: incl_tau
    S[ahf.S_INCL_RATE2_LP] = 9.0
    assert ahf._incl_time_constant(P, S, ahf._gait_weight(P, S)) == 0.5
    # never longer than the low-pass it follows
    S[ahf.S_INCL_RATE2_LP] = 0.0
    S[ahf.S_STAGE2_LP] = math.radians(10.0) ** 2
    assert ahf._incl_time_constant(P, S, ahf._gait_weight(P, S)) == 2.0
    g = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend="python", incl_stage_angle=0.0)
    assert ahf._incl_time_constant(g._p_tuple, S, ahf._gait_weight(g._p_tuple, S)) == 0.5


@pytest.mark.parametrize("backend", BACKENDS)
def test_flags_and_paper_mode_do_not_use_it(backend):
    gyr, acc, mag, _ = _slow_translation(2000, 0.3)
    for mode in ({"continuous": False}, dict(ahf.PAPER_PARAMETERS)):
        a = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **mode).update_batch(gyr, acc, mag)
        b = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **mode,
                                     incl_stage_angle=0.0).update_batch(gyr, acc, mag)
        assert np.array_equal(a, b)


def test_is_a_free_parameter_with_its_default_in_the_grid():
    assert ahf.AdaptiveHybridFilter._DEFAULTS["incl_stage_angle"] in ahf.FREE_PARAMETERS["incl_stage_angle"]
    with pytest.raises(ValueError, match="incl_stage_angle"):
        ahf.AdaptiveHybridFilter(incl_stage_angle=-1.0)
