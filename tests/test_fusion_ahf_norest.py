"""The AHF started while the arm already swings (continuous mode, ``dip_after_rest``), both backends.

With ``lambda_errors="reference"`` eq. 21's error counts the field's dip deviation from its
reference. Before any rest that test has nothing good to stand on: the reference was learned from
the verticals of a moving start (10-15 deg off in the swing below) and each reading's own vertical
is off by tens of degrees in a swing. Counted anyway, the dip keeps lambda at its floor and the
heading of a start in motion recovers at about 1 deg/s; counted only as far as a rest has been
seen, the heading converges within seconds, and a start at rest is unchanged.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion.base import create
from hmcs_daemon.simulator import foreign

BACKENDS = ["python"] + (["c"] if accel.available() else [])


def _arm(rest_s: float, seed: int = 1):
    """The independent arm swing (simulator/foreign.py), 30 s, starting in motion or after a rest."""
    return foreign.simulate_arm(foreign.ForeignConfig(rest_s=rest_s, duration=30.0), seed)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_start_in_a_swing_recovers_the_heading(backend):
    run = _arm(0.0)
    m = run.t >= 10.0
    out = {}
    for name, p in (("default", {}), ("dip from the start", dict(dip_after_rest=False))):
        q, values = create("ahf", backend=backend, **p).update_batch(run.gyr, run.acc, run.mag, internals=True)
        head = np.degrees(np.abs(metrics.heading_error(q, run.q)))[m]
        out[name] = (float(np.sqrt(np.mean(head * head))), float(np.mean(values["lambda"][m])))
    # measured (seed 1): heading 1.64 deg RMS from 10 s on, lambda 1.9; with the dip counted from
    # the start 60.9 deg and 0.13 (lambda at its 0.1 floor most of the time)
    assert out["default"][0] < 3.0 and out["default"][1] > 1.5
    assert out["dip from the start"][0] > 30.0 and out["dip from the start"][1] < 0.5


def _digest(run, **p) -> str:
    q = create("ahf", **p).update_batch(run.gyr, run.acc, run.mag)
    return hashlib.sha256(np.ascontiguousarray(q).tobytes()).hexdigest()


def test_a_start_at_rest_and_the_other_modes_are_unchanged():
    run = _arm(10.0)
    # at rest the reference is learned from the readings it is tested against and lambda stays at
    # its clip: the same outputs to rounding (measured 1.7e-15)
    q0 = create("ahf").update_batch(run.gyr, run.acc, run.mag)
    q1 = create("ahf", dip_after_rest=False).update_batch(run.gyr, run.acc, run.mag)
    assert float(np.max(np.abs(q0 - q1))) < 1e-9
    # flags mode and the paper's filter do not read the parameter
    assert _digest(run, continuous=False) == _digest(run, continuous=False, dip_after_rest=False)
    paper = dict(ahf.PAPER_PARAMETERS)
    assert _digest(run, **paper) == _digest(run, **paper, dip_after_rest=False)
    moving = _arm(0.0)
    assert _digest(moving) != _digest(moving, dip_after_rest=False)


def test_dip_after_rest_is_a_bool():
    with pytest.raises(ValueError, match="dip_after_rest"):
        create("ahf", dip_after_rest="sometimes")
