"""The raw accelerometer reading's agreement scale in continuous mode (``acc_agree_angle``).

A reading that agrees with the prediction is blended into the low-passed vertical by how well it
agrees. The scale of that agreement is what the estimate's error and the reading's noise explain
(full weight to 1.25 deg), not the 5 deg bound of the switch (``acc_raw_angle``): a support that sways the
sensor by a few degrees of acceleration keeps every reading inside 5 deg, and with that scale the
inclination followed each one.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import accel
from hmcs_daemon.fusion.base import create
from hmcs_daemon.simulator import foreign

BACKENDS = ["python"] + (["c"] if accel.available() else [])


def _swaying_support(seed: int):
    """A still sensor on a support swaying 2 cm at about 1 Hz (0.5-0.8 m/s^2, 3-5 deg of the
    reading's direction) after 10 s of rest, no rotation; 30 s."""
    return foreign.simulate_arm(foreign.ForeignConfig(rest_s=10.0, amplitude=0.0, sway_m=0.02, duration=30.0), seed)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_swaying_support_does_not_tilt_the_estimate(backend):
    run = _swaying_support(3)
    m = run.t >= 15.0
    err = {}
    for name, p in (("default", {}), ("switch scale", dict(acc_agree_angle=0.0))):
        q = create("ahf", backend=backend, **p).update_batch(run.gyr, run.acc, run.mag)
        inc = np.degrees(metrics.inclination_error(q, run.q))[m]
        err[name] = (float(np.sqrt(np.mean(inc * inc))), float(inc.max()))
    # measured: 0.047 deg RMS with the default, 0.61 / 1.06 deg (RMS / max) on the switch's 5 deg scale
    assert err["default"][0] < 0.1 and err["default"][1] < 0.3, err
    assert err["switch scale"][0] > 5 * err["default"][0], err


def _digest(q: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(q).tobytes()).hexdigest()


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_scale_is_at_most_the_switch_and_zero_leaves_the_switch_alone(backend):
    run = _swaying_support(4)
    n = 1500
    g, a, m = run.gyr[:n], run.acc[:n], run.mag[:n]

    def out(**p):
        return _digest(create("ahf", backend=backend, **p).update_batch(g, a, m))

    # a scale at or above acc_raw_angle is acc_raw_angle's own (the filter before this parameter)
    assert out(acc_agree_angle=0.0) == out(acc_agree_angle=5.0) == out(acc_agree_angle=30.0)
    assert out() != out(acc_agree_angle=0.0)
    # acc_raw_angle = 0 (the low-pass only) still means no raw readings, whatever the scale
    assert out(acc_raw_angle=0.0) == out(acc_raw_angle=0.0, acc_agree_angle=0.0)
    # the switch of continuous=False does not use it
    assert out(continuous=False) == out(continuous=False, acc_agree_angle=0.0)


def test_bad_values_are_refused():
    with pytest.raises(ValueError, match="acc_agree_angle"):
        create("ahf", acc_agree_angle=-1.0)
