"""The field's recovery thresholds widened by the tilt the accelerometer made (``recovery_tilt``).

A sensor rests facing north, then is pushed east with a sustained acceleration (a sled: no rotation
about a horizontal axis, so the gyroscope sees none of the tilt) while it turns slowly about Up. The
estimate follows the apparent vertical, tilted about north by atan(lin / g); the field read through
that tilt shows a heading offset of about tan(dip) times it, which raises a field recovery's level
and turns a heading that is right, faster. With ``recovery_tilt`` (the default) that tilt, made by
the accelerometer's correction without the gyroscope, widens the field's thresholds and the level
stays low. (The heading still follows the field's offset at the normal rate, ``mag_tau``: a tilt
that lasts is a limit of any field heading.) A heading error the gyroscope missed, with no such
tilt, raises the same level with and without it. Both backends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import ahf
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import BACKENDS
from tests.ahf_turns import RATE, REST, run_with_states as _run, turn_recording


def _recording(lin: float = 0.0, missed_deg: float = 0.0):
    """The module text's push: ``lin`` m/s^2 east ramped over 1 s, and a jump of ``missed_deg``."""
    return turn_recording(missed_deg, lin, ramp_s=1.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_tilt_the_accelerometer_made_starts_no_recovery(backend):
    lin = 1.0  # m/s^2: an apparent vertical 5.8 deg off, its image in the field's heading 11.6 deg
    gyr, acc, mag, q_ref, t = _recording(lin=lin)
    inc0, hdg0, s0 = _run(backend, gyr, acc, mag, q_ref, recovery_tilt=False)
    inc1, hdg1, s1 = _run(backend, gyr, acc, mag, q_ref)
    after = (t >= REST) & (t < REST + 6.0)
    # the estimate follows the apparent vertical in both (the push is sustained)
    tilt = math.degrees(math.atan2(lin, 9.81))
    assert inc0[t >= REST + 5.0].mean() > 0.8 * tilt and inc1[t >= REST + 5.0].mean() > 0.8 * tilt
    # the tilt about north the inclination correction made is measured (summed over recovery_tau)
    made = np.degrees(np.abs(s1[after, ahf.S_ACC_ROT])).max()
    assert 0.3 * tilt < made < 1.2 * tilt
    # without the option the field's offset raises the recovery level, which turns the right heading
    # off faster; with it the level stays low and the heading's excursion is smaller
    assert s0[after, ahf.S_BOOST].max() > 0.15
    assert s1[after, ahf.S_BOOST].max() < 0.4 * s0[after, ahf.S_BOOST].max()
    assert hdg1[after].max() < hdg0[after].max() - 1.0
    # until the push the two are the same filter
    before = t < REST
    assert np.array_equal(s0[before, ahf.S_Q:ahf.S_Q + 4], s1[before, ahf.S_Q:ahf.S_Q + 4])


@pytest.mark.parametrize("backend", BACKENDS)
def test_heading_error_without_tilt_recovers_alike(backend):
    gyr, acc, mag, q_ref, t = _recording(missed_deg=12.0)
    _, hdg0, s0 = _run(backend, gyr, acc, mag, q_ref, recovery_tilt=False)
    _, hdg1, s1 = _run(backend, gyr, acc, mag, q_ref)
    after = t >= REST
    # no tilt is made (the accelerometer agrees with the gyroscope): the measure stays near 0
    assert np.degrees(np.abs(s1[after, ahf.S_ACC_ROT])).max() < 0.2
    # so the field raises the same recovery level and the heading comes back as fast
    assert s0[after, ahf.S_BOOST].max() > 0.15
    assert abs(s1[after, ahf.S_BOOST].max() - s0[after, ahf.S_BOOST].max()) < 0.01
    at3 = (t >= REST + 3.0) & (t < REST + 3.1)
    assert abs(hdg1[at3].mean() - hdg0[at3].mean()) < 0.1


def test_option_on_by_default_and_layout():
    assert AdaptiveHybridFilter(sample_rate=RATE, backend="python")._pp[ahf.P_RECOVERY_TILT] == 1.0
    assert AdaptiveHybridFilter(sample_rate=RATE, backend="python", recovery_tilt=False)._pp[ahf.P_RECOVERY_TILT] == 0.0
    # off in paper mode (a continuous-mode extension)
    f = AdaptiveHybridFilter(sample_rate=RATE, backend="python", continuous=False)
    assert f._pp[ahf.P_CONTINUOUS] == 0.0
    # the state fields' names and places
    names = [name for name, _ in ahf.STATE_FIELDS]
    for name, at in (("acc_tilt_north", ahf.S_ACC_ROT), ("acc_tilt_north_slow", ahf.S_ACC_ROT_SLOW)):
        assert sum(n for _, n in ahf.STATE_FIELDS[:names.index(name)]) == at
