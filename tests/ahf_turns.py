"""A recording shared by the AHF's recovery tests: a rest, then a slow turn about Up that may start with
a heading jump the gyroscope misses, under a sustained east acceleration; and a run of the filter that
keeps its states after every sample."""

from __future__ import annotations

import math

import numpy as np

from hmcs_daemon import metrics
from hmcs_daemon.fusion import quaternion as quat
from tests.ahf_backends import run_states

RATE = 100.0
FIELD = np.array([0.0, 20.0, -40.0])  # uT, earth frame (ENU): north and down (tan(dip) = 2)
REST = 20.0  # s at rest before the turn


def turn_recording(missed_deg: float, lin: float, ramp_s: float = 0.0, duration: float = 30.0, seed: int = 5):
    """Rest for :data:`REST` s facing north, then a turn about Up at 0.1 rad/s that starts with a 0.1 s
    jump of ``missed_deg`` the gyroscope does not report, and an east acceleration of ``lin`` m/s^2 from
    the turn's start (ramped over ``ramp_s`` seconds; 0: at once). Returns ``gyr, acc, mag`` (N, 3) in
    rad/s, m/s^2, uT, the true orientation (N, 4) and the times (N,), s."""
    rng = np.random.default_rng(seed)
    n = int(duration * RATE)
    t = np.arange(n) / RATE
    moving = t >= REST
    w = 0.1
    yaw = np.where(moving, w * (t - REST), 0.0) + math.radians(missed_deg) * np.clip((t - REST) / 0.1, 0.0, 1.0)
    q = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], axis=1)
    specific = np.tile([0.0, 0.0, 9.81], (n, 1))
    share = np.clip((t - REST) / ramp_s, 0.0, 1.0) if ramp_s > 0 else moving.astype(float)
    specific[:, 0] += lin * share
    inv = quat.conjugate(q)
    acc = quat.rotate(inv, specific) + rng.normal(0.0, 0.02, (n, 3))
    mag = quat.rotate(inv, np.tile(FIELD, (n, 1))) + rng.normal(0.0, 0.1, (n, 3))
    gyr = np.stack([np.zeros(n), np.zeros(n), np.where(moving, w, 0.0)], axis=1) + rng.normal(0.0, 0.002, (n, 3))
    return gyr, acc, mag, q, t


def run_with_states(backend: str, gyr, acc, mag, q_ref, **params):
    """Inclination and heading errors (deg, (N,)) and the filter's states after every sample (N, N_STATE)."""
    q, states = run_states(backend, gyr, acc, mag, sample_rate=RATE, **params)
    return (np.degrees(metrics.inclination_error(q, q_ref)), np.degrees(np.abs(metrics.heading_error(q, q_ref))),
            states)
