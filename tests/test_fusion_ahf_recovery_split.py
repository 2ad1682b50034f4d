"""The inclination's own recovery level (``recovery_split``).

After a rest, a sensor turns slowly about Up after a 12 deg jump the gyroscope missed (a heading
error the field reveals: it starts a recovery) while the accelerometer carries a sustained horizontal
acceleration of 0.5 m/s^2 (an apparent vertical 2.9 deg off the true one, within the raw reading's
agreement cone). With one level the recovery also speeds the inclination towards the accelerometer's
readings, and the heading read through that tilt and the dip with it; with ``recovery_split`` the
field raises the inclination's level only by the rate's share, small in slow motion, so the tilt is
not pulled and the heading is recovered sooner. A recovery
the accelerometer or the gyroscope starts raises both levels. Both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS
from tests.ahf_turns import RATE, REST, run_with_states as _run, turn_recording


def _recording(missed_deg: float = 12.0, lin: float = 0.5):
    """The module text's turn: a 12 deg jump the gyroscope missed, 0.5 m/s^2 east at once."""
    return turn_recording(missed_deg, lin, ramp_s=0.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_field_started_recovery_leaves_the_tilt(backend):
    gyr, acc, mag, q_ref, t = _recording()
    inc0, hdg0, s0 = _run(backend, gyr, acc, mag, q_ref, recovery_split=False)
    inc1, hdg1, s1 = _run(backend, gyr, acc, mag, q_ref, recovery_split=True)
    after = (t >= REST) & (t < REST + 3.0)
    # the field starts a recovery in both (the shared level rises)
    assert s0[after, ahf.S_BOOST].max() > 0.3 and s1[after, ahf.S_BOOST].max() > 0.3
    # the inclination's own level stays low in the slow turn (0.1 rad/s against bias_motion_rate 0.5)
    assert s1[after, ahf.S_BOOST_INCL].max() < 0.1
    # so the tilt is not pulled towards the acceleration's apparent vertical in the recovery, and the
    # heading, read through that tilt and the dip, is recovered sooner
    assert inc1[after].mean() < 0.7 * inc0[after].mean()
    at3 = (t >= REST + 3.0) & (t < REST + 3.1)
    assert hdg1[at3].mean() < 1.5 < hdg0[at3].mean()
    # later both sit where the sustained acceleration puts them (its tilt times tan(dip) in heading)
    late = t >= REST + 8.0
    assert abs(hdg1[late].mean() - hdg0[late].mean()) < 0.5 and abs(inc1[late].mean() - inc0[late].mean()) < 0.1
    # until the turn the two are the same filter
    before = t < REST
    assert np.array_equal(inc0[before], inc1[before])


@pytest.mark.parametrize("backend", BACKENDS)
def test_clipping_raises_both_levels(backend):
    # a gyroscope held at a clipped value (saturated): the orientation is wrong about any axis, so both
    gyr, acc, mag, q_ref, t = _recording(missed_deg=0.0, lin=0.0)
    f = AdaptiveHybridFilter(sample_rate=RATE, backend=backend, recovery_split=True, gyr_range=math.radians(250.0))
    n0 = int((REST + 2.0) * RATE)
    f.update_batch(gyr[:n0], acc[:n0], mag[:n0])
    g = gyr[n0].copy()
    g[0] = math.radians(250.0)  # at the configured full scale: saturated
    f.update(g, acc[n0], mag[n0])
    st = f.state
    assert st["error_lp"] >= 0.0 and f._s[ahf.S_BOOST] == 1.0
    assert st["recovery_level_incl"] == 1.0


def test_on_by_default_and_off_is_one_shared_level():
    gyr, acc, mag, q_ref, t = _recording()
    f = AdaptiveHybridFilter(sample_rate=RATE)
    g = AdaptiveHybridFilter(sample_rate=RATE, recovery_split=True)
    h = AdaptiveHybridFilter(sample_rate=RATE, recovery_split=False)
    q_default = f.update_batch(gyr, acc, mag)
    assert np.array_equal(q_default, g.update_batch(gyr, acc, mag))
    assert f._p[ahf.P_RECOVERY_SPLIT] == 1.0 and h._p[ahf.P_RECOVERY_SPLIT] == 0.0
    # this recording has a recovery the field starts, so the shared level gives another estimate
    assert not np.array_equal(q_default, h.update_batch(gyr, acc, mag))
