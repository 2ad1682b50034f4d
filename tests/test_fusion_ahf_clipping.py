"""AHF gyroscope clipping seen from the data, and the recovery after it (continuous mode), both backends.

A gyroscope driven beyond its full scale repeats its extreme count while the true rate is above it, so
the integrated turn falls short. ``hmcs fuse`` on a CSV does not know the range; the filter then
infers the clipping from the readings themselves: a component held at the largest magnitude seen,
after a fast rise. Rotations that merely repeat a count (slowly changing rates on a coarse
converter) or frames repeated by a transport below the extreme are not clipping.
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
FIELD = 50.0 * np.array([0.0, math.cos(DIP), -math.sin(DIP)])


def _min_jerk_rate(t: np.ndarray, t0: float, duration: float, angle: float) -> np.ndarray:
    """Rate (rad/s) of a minimum-jerk turn by ``angle`` (rad) from ``t0`` over ``duration`` (s)."""
    s = np.clip((t - t0) / duration, 0.0, 1.0)
    return angle / duration * 30.0 * s * s * (1.0 - s) ** 2


def _quantised(rate_dps: np.ndarray, full_scale_dps: float, rng: np.random.Generator,
               noise_dps: float = 0.05) -> np.ndarray:
    """Readings (rad/s) of a 16-bit gyroscope at ``full_scale_dps``: noise, rounded to counts, clipped."""
    lsb = 32768.0 / full_scale_dps  # counts per deg/s (65.5 at 500 deg/s)
    counts = np.clip(np.round((rate_dps + rng.normal(0.0, noise_dps, rate_dps.shape)) * lsb), -32768, 32767)
    return np.radians(counts / lsb)


def _flicks(peak_dps: float = 800.0, full_scale_dps: float = 500.0, seed: int = 0, t_end: float = 14.0,
            axis: int = 2):
    """A level sensor at rest, then two flicks about the body's ``axis`` (2: the vertical, a turn; 0: a
    tilt) by 90 deg out at ``peak_dps`` (at 5 s and 10 s) and back at 300 deg/s, on a
    ``full_scale_dps`` gyroscope. Returns gyr, acc, mag (N, 3), the true orientations (N, 4) and the
    times (N,)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(t_end * RATE)) * DT
    a = math.radians(90.0)
    w = np.zeros_like(t)
    for t0 in (5.0, 10.0):
        t_out = 1.875 * 90.0 / peak_dps
        w += _min_jerk_rate(t, t0, t_out, a) - _min_jerk_rate(t, t0 + t_out + 0.5, 1.875 * 90.0 / 300.0, a)
    angle = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * DT)])
    rotvec = np.zeros((t.size, 3))
    rotvec[:, axis] = angle
    q = Q.from_rotation_vector(rotvec)
    others = [k for k in range(3) if k != axis]
    gyr = np.zeros((t.size, 3))
    gyr[:, axis] = _quantised(np.degrees(w), full_scale_dps, rng)
    gyr[:, others] = _quantised(np.zeros((t.size, 2)), full_scale_dps, rng)
    acc = Q.rotate_inverse(q, np.broadcast_to([0.0, 0.0, G], (t.size, 3))) + rng.normal(0.0, 0.03, (t.size, 3))
    mag = Q.rotate_inverse(q, np.broadcast_to(FIELD, (t.size, 3))) + rng.normal(0.0, 0.2, (t.size, 3))
    return gyr, acc, mag, q, t


def _err_deg(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    return np.degrees(Q.angle_between(q, q_ref))


def _run(backend: str, gyr, acc, mag, **kw):
    f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw)
    return f.update_batch(gyr, acc, mag, internals=True)


@pytest.mark.parametrize("backend", BACKENDS)
def test_clipped_flicks_are_seen_without_a_range_and_start_the_recovery(backend):
    gyr, acc, mag, q_ref, t = _flicks()
    held = np.abs(gyr[:, 2]) >= math.radians(499.9)  # at +32767 or -32768 counts
    assert held.sum() >= 16  # the flicks do clip (10 samples each)
    q, v = _run(backend, gyr, acc, mag)  # default range 2000 deg/s: the clipped readings look valid
    sat = v["gyr_saturated"].astype(bool)
    # flagged on each flick's held samples once held longer than a transport repeats a frame, nowhere else
    assert sat[t < 8.0].any() and sat[t > 8.0].any() and not (sat & ~held).any()
    assert v["recovery"][sat].min() == 1.0
    assert v["recovery"][(t > 4.5) & (t < 5.0)].max() < 0.05  # the start-up phase is over
    q0, _ = _run(backend, gyr, acc, mag, gyr_clip_rate=0.0)  # detection off
    qr, _ = _run(backend, gyr, acc, mag, gyr_range=math.radians(500.0))  # the range known
    e, e0, er = _err_deg(q, q_ref), _err_deg(q0, q_ref), _err_deg(qr, q_ref)
    after = (t > 6.5) & (t < 9.5)
    assert e0[after].mean() > 3.0  # the clipped flick left a heading error
    assert e[after].mean() < 0.5 * e0[after].mean()
    assert abs(e[after].mean() - er[after].mean()) < 0.2 * er[after].mean()  # as good as knowing the range


@pytest.mark.parametrize("backend", BACKENDS)
def test_clipping_seen_through_one_count_of_noise(backend):
    """Each reading moved by one count either way (as a perturbation test does): the held value is
    still held, and the result moves by little."""
    gyr, acc, mag, q_ref, t = _flicks()
    lsb = math.radians(500.0 / 32768.0)
    rng = np.random.default_rng(7)
    gyr1 = gyr + lsb * rng.choice([-1.0, 1.0], gyr.shape)
    q, v = _run(backend, gyr, acc, mag)
    q1, v1 = _run(backend, gyr1, acc, mag)
    assert v1["gyr_saturated"].sum() >= v["gyr_saturated"].sum() - 2
    e, e1 = _err_deg(q, q_ref), _err_deg(q1, q_ref)
    assert abs(math.sqrt(np.mean(e1 ** 2)) - math.sqrt(np.mean(e ** 2))) < 0.05


@pytest.mark.parametrize("backend", BACKENDS)
def test_repeated_counts_that_are_not_clipping(backend):
    rng = np.random.default_rng(3)
    t = np.arange(3000) * DT
    # a slow ramp to 320 deg/s on a 2000 deg/s gyroscope: its 0.061 deg/s count is larger than the
    # noise, so the same count repeats, also at each new largest value, but after no fast rise
    ramp = np.degrees(np.minimum(t / 20.0, 1.0) * math.radians(320.0))
    gyr = np.zeros((t.size, 3))
    gyr[:, 2] = _quantised(ramp, 2000.0, rng)
    assert (np.diff(gyr[:, 2]) == 0.0)[t[1:] > 10.0].mean() > 0.1
    # fast motion whose frames a transport repeats four times (as in BROAD), also where a frame sets a
    # new largest value after a fast rise
    fast = 400.0 * np.sin(2.0 * math.pi * 1.5 * t)
    rep = _quantised(fast, 2000.0, rng)
    rep[1:] = np.repeat(rep[::4], 4)[: t.size - 1]
    acc = np.broadcast_to([0.0, 0.0, G], (t.size, 3)).copy()
    mag = np.broadcast_to(FIELD, (t.size, 3)).copy()
    for g in (gyr, np.stack([rep, 0.3 * rep, np.zeros_like(rep)], axis=1)):
        q, v = _run(backend, g, acc, mag)
        assert not v["gyr_saturated"].any()
        q0, _ = _run(backend, g, acc, mag, gyr_clip_rate=0.0)
        assert np.array_equal(q, q0)  # as if the detection were off


@pytest.mark.parametrize("backend", BACKENDS)
def test_recovery_lasts_while_the_readings_disagree(backend):
    """After a clip the level stays up until the readings agree with the estimate (the heading error
    falls below recovery_angle / 3), instead of decaying after a set time; the error falls faster."""
    gyr, acc, mag, q_ref, t = _flicks(t_end=9.0)
    # (clip_recovery off: it removes the heading error within a fraction of a second, so the hold
    # would have nothing left to hold; the hold on its own is what is tested here)
    q, v = _run(backend, gyr, acc, mag, clip_recovery=False)
    q0, v0 = _run(backend, gyr, acc, mag, recovery_hold=False, clip_recovery=False)
    e, e0 = _err_deg(q, q_ref), _err_deg(q0, q_ref)
    i = int(np.flatnonzero(v["gyr_saturated"])[-1])  # the last clipped sample of the first flick
    j = i + int(1.0 * RATE)
    assert v["recovery"][j] > 0.6 and v0["recovery"][j] < 0.45  # without the hold: exp(-1)
    k = i + int(3.0 * RATE)
    assert e[k] < 0.5 * e0[k]  # measured: 0.7 against 2.4 deg
    # once the readings agree the level decays as before
    assert v["recovery"][-1] < 0.1


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_recovery_level_decays_to_zero_not_to_a_subnormal(backend):
    """At rest the start-up level decays geometrically; it must end at exactly 0 (the boost is then
    1), not stuck at a subnormal number that rounding can no longer shrink."""
    n = 6000  # 60 s at rest: the level falls by 1 % a sample (recovery_tau 3 s), to 1e-26 by 20 s
    rng = np.random.default_rng(3)
    gyr = rng.normal(0.0, 0.001, (n, 3))
    acc = np.broadcast_to([0.0, 0.0, G], (n, 3)) + rng.normal(0.0, 0.03, (n, 3))
    mag = np.broadcast_to(FIELD, (n, 3)) + rng.normal(0.0, 0.2, (n, 3))
    _, v = _run(backend, gyr, acc, mag)
    level = np.asarray(v["recovery"])
    assert level[0] > 0.5  # the start-up phase
    assert level[-1] == 0.0
    assert not np.any((level != 0.0) & (np.abs(level) < np.finfo(float).tiny))
