"""AHF started in the middle of motion (continuous mode, ``start_mean``), both backends.

A node that is switched on, or reconnects with a fresh filter, while its wearer runs takes its first
reading during an impact: its vertical can point anywhere, even down. The earth-frame low-pass is
the running mean of the readings until it has averaged ``acc_tau`` of them, and until then the
estimate is turned toward that mean vertical (and the heading toward the field's north), so the
start costs the time of the mean instead of the time a correction needs to cross 180 degrees.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import ahf
from hmcs_daemon.simulator import accuracy
from tests.ahf_backends import BACKENDS


@pytest.fixture(scope="module")
def running_pocket():
    """``running_pocket`` (seed 0) from 26.1 s on, 30 s of it: the first sample is an impact whose
    vertical is 177 deg off the true one. Returns gyr, acc, mag, q_ref and the rate."""
    r = accuracy.scenario_datasets(["running_pocket"], [0], progress=False)[0].recordings[0]
    k = int(26.1 * r.rate)
    n = int(30.0 * r.rate)
    return r.gyr[k:k + n], r.acc[k:k + n], r.mag[k:k + n], r.q_ref[k:k + n], r.rate


def _errors(backend, data, **kw):
    gyr, acc, mag, q_ref, rate = data
    q = ahf.AdaptiveHybridFilter(sample_rate=rate, backend=backend, **kw).update_batch(gyr, acc, mag)
    return (np.degrees(metrics.inclination_error(q, q_ref)), np.degrees(np.abs(metrics.heading_error(q, q_ref))),
            rate)


@pytest.mark.parametrize("backend", BACKENDS)
def test_start_in_motion_converges_within_seconds(backend, running_pocket):
    incl, head, rate = _errors(backend, running_pocket)
    assert incl[0] > 170.0  # the first reading's vertical points almost down
    # the inclination within 2 s (VQF needs about as long), the heading within 3 s
    assert float(np.sqrt(np.mean(incl[int(2 * rate):] ** 2))) < 4.0
    assert float(np.max(incl[int(2 * rate):])) < 12.0
    assert float(np.sqrt(np.mean(head[int(3 * rate):] ** 2))) < 5.0
    # without the start-up from the mean the estimate is still upside down after 10 s
    incl0, _, _ = _errors(backend, running_pocket, start_mean=False)
    assert float(np.min(incl0[:int(10 * rate)])) > 150.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_start_at_rest_is_left_to_the_correction(backend):
    """At rest the first reading is right: the alignment does nothing and the dip reference stays
    the first reading's (the state after 3 s differs from ``start_mean=False`` only by the running
    mean's effect on the low-pass, well under 0.01 deg)."""
    rng = np.random.default_rng(3)
    n = 300
    up = np.array([0.3, -0.2, 1.0])
    up /= np.linalg.norm(up)
    acc = 9.81 * up + rng.normal(0.0, 0.03, (n, 3))
    gyr = rng.normal(0.0, 0.002, (n, 3))
    mag = np.array([5.0, 20.0, -40.0]) + rng.normal(0.0, 0.2, (n, 3))
    f = ahf.AdaptiveHybridFilter(sample_rate=100.0, backend=backend)
    q = f.update_batch(gyr, acc, mag)
    f0 = ahf.AdaptiveHybridFilter(sample_rate=100.0, backend=backend, start_mean=False)
    q0 = f0.update_batch(gyr, acc, mag)
    assert f.state["start_error"] == 0.0
    assert f.state["mag_ref_up"] == f0.state["mag_ref_up"]
    assert float(np.max(np.degrees(metrics.total_error(q, q0)))) < 0.05
