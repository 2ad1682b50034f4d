"""AHF rest bias as a level and a trend (``bias_trend_rate``, continuous mode), both backends.

A MEMS gyroscope's zero-rate output drifts with its temperature (the MPU6050's by up to 20 deg/s over
its range), so after power-on it ramps. With ``bias_trend_rate`` the rest bias is a two-state Kalman
filter, level and trend: a ramp at rest is followed without the lag ``r * bias_rest_tau`` of the
level-only mean, and the trend's gain grows with the rest's length (its variance shrinks as the rest
measures it), so a short rest learns little of a trend.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import ahf
from tests.ahf_backends import BACKENDS

RATE = 100.0
DT = 1.0 / RATE
G = 9.81
FIELD = 50.0 * np.array([0.0, math.cos(math.radians(60.0)), -math.sin(math.radians(60.0))])
RAMP = np.radians([0.01, 0.0, -0.01])  # bias drift, deg/s per s
TREND = dict(bias_trend_rate=math.radians(0.0027))  # the trend's prior scale, rad/s^2


def _resting(seconds: float, seed: int = 0):
    """A level sensor at rest whose gyroscope bias ramps by ``RAMP`` from 0.5 / -0.3 / 0.4 deg/s, with
    low noise (0.01 deg/s). Returns gyr, acc, mag (N, 3) and the true bias at the end (3,)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * RATE)) * DT
    bias = np.radians([0.5, -0.3, 0.4]) + np.outer(t, RAMP)
    gyr = bias + rng.normal(0.0, math.radians(0.01), (t.size, 3))
    acc = np.broadcast_to([0.0, 0.0, G], (t.size, 3)) + rng.normal(0.0, 0.03, (t.size, 3))
    mag = np.broadcast_to(FIELD, (t.size, 3)) + rng.normal(0.0, 0.2, (t.size, 3))
    return gyr, acc, mag, bias[-1]


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_drifting_bias_at_rest_is_followed_without_the_level_means_lag(backend):
    """60 s of rest with the bias ramping at 0.01 deg/s per s: the level-only Kalman mean settles to
    an exponential mean of bias_rest_tau (2 s) and lags the ramp by about 0.01 * 2 = 0.02 deg/s (the
    0.5 s rest low-pass adds its own 0.005); with the trend the mean's lag is gone (what is left is
    the low-pass's, rest_lp_tau = 0.5 s of ramp) and the trend is the ramp's."""
    gyr, acc, mag, true = _resting(60.0)
    lag = {}
    for name, kw in (("level", {}), ("trend", TREND)):
        f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **kw)
        f.update_batch(gyr, acc, mag)
        lag[name] = np.degrees(true - f.state["bias"])[[0, 2]] / np.degrees(RAMP[[0, 2]])  # s of ramp
        if name == "trend":
            assert np.degrees(f.state["bias_trend"]) == pytest.approx(np.degrees(RAMP), abs=0.001)
            assert f.state["bias_trend_known"] > 0.8
        else:
            assert np.all(f.state["bias_trend"] == 0.0)
    assert np.all(lag["level"] > 2.0) and np.all(lag["level"] < 3.0)
    assert np.all(np.abs(lag["trend"] - 0.5) < 0.2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_short_rest_learns_little_of_a_trend(backend):
    """3 s of rest (found after ~1.5 s): the trend's prior is the datasheet-scale drift, and 1.5 s of
    rest measures a slope no better than that, so the trend takes a small share of the ramp (and the
    level is the level-only mean's); after 30 s it has the whole ramp."""
    share = {}
    for seconds in (3.0, 30.0):
        gyr, acc, mag, _ = _resting(seconds)
        f = ahf.AdaptiveHybridFilter(sample_rate=RATE, backend=backend, **TREND)
        f.update_batch(gyr, acc, mag)
        share[seconds] = (np.degrees(f.state["bias_trend"])[[0, 2]] / np.degrees(RAMP[[0, 2]]),
                          f.state["bias_trend_known"])
    trend3, known3 = share[3.0]
    trend30, known30 = share[30.0]
    assert known3 < 0.3 and np.all(np.abs(trend3) < 0.3)
    assert known30 > 0.8 and np.all(np.abs(trend30 - 1.0) < 0.1)


def test_the_trend_is_off_by_default_and_in_paper_mode():
    """bias_trend_rate = 0 (the default) leaves the level-only filter: trend state stays 0."""
    gyr, acc, mag, _ = _resting(10.0)
    for kw in ({}, dict(ahf.PAPER_PARAMETERS), dict(continuous=False, **TREND)):
        f = ahf.AdaptiveHybridFilter(sample_rate=RATE, **kw)
        f.update_batch(gyr, acc, mag)
        assert np.all(f.state["bias_trend"] == 0.0) and f.state["bias_trend_known"] == 0.0
