"""AHF ``clip_recovery`` (continuous mode), both backends: after a clipped gyroscope the rotation the
clip lost is unknown, so the heading is taken from the fields read since (their running mean) and the
inclination's rate bound is lifted; a recording without clipping is not touched.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon import metrics
from tests.ahf_backends import BACKENDS
from tests.test_fusion_ahf_clipping import RATE, _err_deg, _flicks, _run


def _after_first_clip(v, t, seconds: float) -> int:
    """The sample ``seconds`` after the first flick's last clipped sample."""
    return int(np.flatnonzero(v["gyr_saturated"] & (t < 8.0))[-1]) + int(seconds * RATE)


@pytest.mark.parametrize("backend", BACKENDS)
def test_heading_after_a_clipped_flick_is_taken_from_the_fields_since(backend):
    """A clipped 90 deg turn about the vertical leaves a 16 deg heading step; with clip_recovery it is
    under 1 deg 0.2 s after the clip (measured: 0.7 against 15.0 deg without) and stays small."""
    gyr, acc, mag, q_ref, t = _flicks()
    q, v = _run(backend, gyr, acc, mag)
    q0, v0 = _run(backend, gyr, acc, mag, clip_recovery=False)
    assert np.array_equal(v["gyr_saturated"], v0["gyr_saturated"])  # the same clip is seen
    e, e0 = _err_deg(q, q_ref), _err_deg(q0, q_ref)
    j = _after_first_clip(v, t, 0.2)
    assert e0[j] > 10.0 and e[j] < 1.5
    after = (t > 6.0) & (t < 9.5)
    assert e[after].mean() < 0.2 * e0[after].mean()  # measured: 0.13 against 2.9 deg


@pytest.mark.parametrize("backend", BACKENDS)
def test_inclination_after_a_clipped_flick_is_not_held_to_the_rate_bound(backend):
    """A clipped 90 deg tilt leaves a 16 deg inclination step, which the eq. 20 rate bound removes
    over about a second; with clip_recovery the undisturbed accelerometer takes it out within 0.3 s
    (measured 0.3 s after the clip: 0.09 against 11.3 deg)."""
    gyr, acc, mag, q_ref, t = _flicks(axis=0)
    q, v = _run(backend, gyr, acc, mag)
    q0, _ = _run(backend, gyr, acc, mag, clip_recovery=False)
    j = _after_first_clip(v, t, 0.3)
    incl = np.degrees(metrics.inclination_error(q[j:j + 1], q_ref[j:j + 1]))[0]
    incl0 = np.degrees(metrics.inclination_error(q0[j:j + 1], q_ref[j:j + 1]))[0]
    assert incl0 > 8.0 and incl < 1.0
    late = t > 12.0  # both settle alike once the readings agree
    assert _err_deg(q, q_ref)[late].mean() < 0.5


@pytest.mark.parametrize("backend", BACKENDS)
def test_without_clipping_nothing_changes(backend):
    """The same flicks within the range (a 2000 deg/s gyroscope): no clip, and the output is the one
    without clip_recovery bit for bit."""
    for gyr, acc, mag, q_ref, t in (_flicks(full_scale_dps=2000.0), _flicks(axis=0, full_scale_dps=2000.0)):
        q, v = _run(backend, gyr, acc, mag)
        assert not v["gyr_saturated"].any()
        q0, _ = _run(backend, gyr, acc, mag, clip_recovery=False)
        assert np.array_equal(q, q0)
