"""AHF gyroscope bias at rest (continuous mode), both backends.

Until a rest has set the bias it is unknown (an uncalibrated MPU6050 reads up to its +-20 deg/s
zero-rate tolerance). By default (``bias_rest_kalman``) the bias at rest is a random-walk Kalman
filter: from an unknown bias the running mean of the rest, settling to ``bias_rest_tau`` as its
information grows, and forgetting that information while the sensor moves (the bias may have wandered).
Without it (``bias_rest_kalman=False``) the first rest follows the resting gyroscope's low-pass at that
low-pass's own time constant (``rest_lp_tau``, ``bias_first_rest``) and later rests refine it with
``bias_rest_tau``.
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
BIAS = np.radians([5.0, -0.5, 0.8])  # an uncalibrated gyroscope, deg/s


def _rest_then_turning(t_rest: float, t_end: float, seed: int = 0):
    """A level sensor at rest for ``t_rest`` s, then turning about the vertical back and forth
    (1 rad/s peak, 0.3 Hz) until ``t_end``, with the gyroscope bias ``BIAS``. Returns gyr, acc, mag
    (N, 3), the true orientations (N, 4) and the times (N,)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(t_end * RATE)) * DT
    f = 0.3
    on = t > t_rest
    w = np.where(on, np.sin(2.0 * math.pi * f * (t - t_rest)), 0.0)
    yaw = np.where(on, (1.0 - np.cos(2.0 * math.pi * f * (t - t_rest))) / (2.0 * math.pi * f), 0.0)
    q = Q.from_rotation_vector(np.stack([np.zeros_like(t), np.zeros_like(t), yaw], axis=1))
    gyr = np.stack([np.zeros_like(t), np.zeros_like(t), w], axis=1) + BIAS + rng.normal(0.0, 0.001, (t.size, 3))
    acc = Q.rotate_inverse(q, np.broadcast_to([0.0, 0.0, G], (t.size, 3))) + rng.normal(0.0, 0.03, (t.size, 3))
    mag = Q.rotate_inverse(q, np.broadcast_to(FIELD, (t.size, 3))) + rng.normal(0.0, 0.2, (t.size, 3))
    return gyr, acc, mag, q, t


def _err_deg(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    return np.degrees(Q.angle_between(q, q_ref))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_short_first_rest_sets_an_unknown_bias(backend):
    """2.5 s of rest after power-on (the rest is found after about 1.5 s): the first rest learns most
    of a 5 deg/s bias, and the motion after it stays accurate; at bias_rest_tau (2 s) it would not.
    The Kalman filter's running mean of the rest learns all of it (measured: 0.1 % left, against 5 %
    with the first-rest rule and 48 % with neither)."""
    gyr, acc, mag, q_ref, t = _rest_then_turning(2.5, 30.0)
    i = int(2.5 * RATE)
    out = {}
    for name, kw in (("kalman", {}), ("first", dict(bias_rest_kalman=False)),
                     ("neither", dict(bias_rest_kalman=False, bias_first_rest=False))):
        f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw)
        q, v = f.update_batch(gyr, acc, mag, internals=True)
        out[name] = (np.linalg.norm(v["bias"][i] - BIAS) / np.linalg.norm(BIAS), _err_deg(q, q_ref))
    # share of the bias still unknown when the motion starts
    assert out["kalman"][0] < 0.01 < out["first"][0] < 0.25 < 0.4 < out["neither"][0]
    moving = t > 3.0
    assert out["first"][1][moving].mean() < 0.5 * out["neither"][1][moving].mean()
    assert out["kalman"][1][moving].mean() < 0.9 * out["first"][1][moving].mean()


@pytest.mark.parametrize("backend", BACKENDS)
def test_once_a_rest_has_set_the_bias_later_rests_refine_it_slowly(backend):
    """The first-rest rule (``bias_rest_kalman=False``). After a long first rest the bias is set; a later step of the resting rate (a slow turn that
    looks like rest) is then followed with bias_rest_tau, not with the first rest's time constant."""
    gyr, acc, mag, q_ref, t = _rest_then_turning(40.0, 40.0)
    i0 = int(20.0 * RATE)
    gyr = gyr.copy()
    gyr[i0:, 2] += math.radians(0.2)  # 0.2 deg/s more from 20 s on: a slow turn not seen as motion
    followed = {}
    for kw in ({}, {"bias_first_rest": False}, {"bias_rest_tau": 0.5}):
        f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, bias_rest_kalman=False, **kw)
        _, v = f.update_batch(gyr, acc, mag, internals=True)
        assert v["rest"][i0 - 1] and v["rest"][i0:].all()
        followed[tuple(kw)] = (v["bias"][i0 + 100, 2] - v["bias"][i0 - 1, 2]) / math.radians(0.2)
    # 1 s after the step: as with the rule off (measured 0.25), well short of the first rest's time
    # constant (bias_rest_tau = rest_lp_tau = 0.5 s: 0.63)
    assert abs(followed[()] - followed[("bias_first_rest",)]) < 0.01
    assert followed[()] < 0.35 < 0.5 < followed[("bias_rest_tau",)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_kalman_rest_bias_settles_to_bias_rest_tau_and_refines_like_it(backend):
    """A long rest: the Kalman filter's information grows to ``bias_rest_tau`` (its steady averaging
    time, N / sqrt(q)) and a later step of the resting rate is then followed as the exponential mean
    of ``bias_rest_tau`` follows it (measured 0.251 after 1 s, as with the previous rule)."""
    gyr, acc, mag, q_ref, t = _rest_then_turning(40.0, 40.0)
    i0 = int(20.0 * RATE)
    gyr = gyr.copy()
    gyr[i0:, 2] += math.radians(0.2)
    followed = {}
    for kw in ({}, {"bias_rest_kalman": False}, {"bias_rest_tau": 0.5}):
        f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw)
        _, v = f.update_batch(gyr[:i0], acc[:i0], mag[:i0], internals=True)
        if not kw:
            assert f.state["bias_rest_time"] == pytest.approx(2.0, rel=0.01)
        _, w = f.update_batch(gyr[i0:], acc[i0:], mag[i0:], internals=True)
        assert v["rest"][-1] and w["rest"].all()
        followed[tuple(kw)] = (w["bias"][100, 2] - v["bias"][-1, 2]) / math.radians(0.2)
    assert abs(followed[()] - followed[("bias_rest_kalman",)]) < 0.01
    assert followed[()] < 0.35 < 0.5 < followed[("bias_rest_tau",)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_kalman_rest_bias_forgets_while_moving_and_relearns_a_wandered_bias(backend):
    """The information decays while moving as a random walk's: ``T(t) = T0 / (1 + T0 t / tau^2)``
    (2 s after 30 s of motion: 0.125 s), so a bias that wandered during the motion (here 0.3 deg/s on
    z) is relearned at the next rest by a running mean, faster than by the exponential mean of
    ``bias_rest_tau`` (2 s after the second rest is found: measured 10 % left against 39 %)."""
    rest1, move, rest2 = 30.0, 30.0, 10.0
    gyr, acc, mag, q_ref, t = _rest_then_turning(rest1, rest1 + move)
    # the turn ends where it started (9 whole periods), so the second rest is level at yaw 0
    gyr2, acc2, mag2, _, _ = _rest_then_turning(rest2, rest2, seed=1)
    shift = np.radians([0.0, 0.0, 0.3])
    gyr2 = gyr2 + shift
    out = {}
    for name, kw in (("kalman", {}), ("rule", dict(bias_rest_kalman=False))):
        f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw)
        f.update_batch(gyr, acc, mag)
        if name == "kalman":
            # after the rest's information has settled at 2 s and 30 s of motion: 2 / (1 + 2 * 30 / 4)
            assert f.state["bias_rest_time"] == pytest.approx(2.0 / 16.0, rel=0.05)
        b0 = f.state["bias"].copy()
        _, v = f.update_batch(gyr2, acc2, mag2, internals=True)
        k = np.flatnonzero(v["rest"])[0] + int(2 * RATE)  # 2 s into the second rest
        out[name] = (BIAS[2] + shift[2] - v["bias"][k, 2]) / (BIAS[2] + shift[2] - b0[2])
    assert out["kalman"] < 0.15 < 0.25 < out["rule"]
