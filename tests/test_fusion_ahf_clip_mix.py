"""AHF ``clip_heading_mix`` (continuous mode, with ``clip_recovery``), both backends: after a clipped
gyroscope the heading's step is the two hypotheses' steps mixed by the clip's heading weight (the
running mean of the fields since the clip, and the time constant's), so the field's norm blend of one
reading, which sets the time constant, no longer sets the recovery; without a clip nothing changes.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from hmcs_daemon.fusion import accel, ahf
from tests.ahf_backends import BACKENDS, run_states
from tests.test_fusion_ahf_clipping import RATE, _err_deg, _flicks, _run


def _clip_end(v, t) -> int:
    """The first flick's last clipped sample."""
    return int(np.flatnonzero(v["gyr_saturated"] & (t < 8.0))[-1])


@pytest.mark.parametrize("backend", BACKENDS)
def test_recovery_after_a_clip_does_not_follow_the_fields_norm(backend):
    """The clipped turn of ``_flicks``, once with the field read 1.2 % stronger from 0.2 s before the
    clip's end to 1 s after it (a field off its reference norm, its direction unchanged): the norm
    blend lengthens the heading time constant (mag_tau_clean -> mag_tau and beyond). With the
    hypotheses' steps mixed the recovery is the same (measured 0.5 s after the clip: 0.21 -> 0.22 deg);
    with the time constants mixed it slows (0.42 -> 1.22 deg), and it is slower even with the
    field at its norm (0.42 against 0.21 deg)."""
    gyr, acc, mag, q_ref, t = _flicks()
    changes = {}
    for mix in (True, False):
        q, v = _run(backend, gyr, acc, mag, clip_heading_mix=mix)
        j = _clip_end(v, t)
        strong = mag.copy()
        strong[j - 20:j + 100] *= 1.012
        q1, _ = _run(backend, gyr, acc, strong, clip_heading_mix=mix)
        e, e1 = _err_deg(q, q_ref), _err_deg(q1, q_ref)
        w = slice(j + 10, j + 51)  # 0.1-0.5 s after the clip
        changes[mix] = (np.abs(e1[w] - e[w]).max(), e[j + 50], e1[j + 50])
    assert changes[True][0] < 0.05
    assert changes[False][0] > 0.4
    assert changes[True][1] < changes[False][1] and changes[True][2] < 0.5 * changes[False][2]


@pytest.mark.parametrize("backend", BACKENDS)
def test_without_a_clip_the_option_changes_nothing(backend):
    """The flicks within the range (no clip), and the clipped flicks with clip_recovery off: the
    output with and without the option is the same bit for bit."""
    for gyr, acc, mag, _, _ in (_flicks(full_scale_dps=2000.0), _flicks(axis=0, full_scale_dps=2000.0)):
        q, v = _run(backend, gyr, acc, mag)
        assert not v["gyr_saturated"].any()
        assert np.array_equal(q, _run(backend, gyr, acc, mag, clip_heading_mix=False)[0])
    gyr, acc, mag, _, _ = _flicks()
    q, v = _run(backend, gyr, acc, mag, clip_recovery=False)
    assert v["gyr_saturated"].any()
    assert np.array_equal(q, _run(backend, gyr, acc, mag, clip_recovery=False, clip_heading_mix=False)[0])
    assert not np.array_equal(_run(backend, gyr, acc, mag)[0], _run(backend, gyr, acc, mag, clip_heading_mix=False)[0])


def test_the_step_is_the_mixture_of_the_two_steps():
    """``_clip_heading``: on, the share of the error taken (``boost dt / tau``, at most 1) is
    ``(1 - H)`` times the time constant's plus ``H`` times the running mean's; off, the time constant
    is ``tau - H (tau - boost T)`` (as before the option); a running mean slower than the time
    constant leaves it; the rate bound is lifted alike."""
    S = [0.0] * ahf.N_STATE
    x = SimpleNamespace(boost=4.0, dt=0.01)
    for mix in (1.0, 0.0):
        P = [0.0] * ahf.N_PARAMS
        P[ahf.P_CLIP_MIX] = mix
        for h, t_fields, tau in ((0.3, 0.002, 8.0), (0.9, 0.05, 20.0), (0.5, 0.0, 5.0), (1.0, 0.2, 3.0)):
            S[ahf.S_CLIP_H], S[ahf.S_CLIP_T] = h, t_fields
            m = x.boost * t_fields
            got, th = ahf._clip_heading(P, S, x, tau, 0.001, 0.2)
            assert th == pytest.approx(0.001 + h * (0.2 - 0.001))
            if mix:
                share = (1.0 - h) * min(1.0, x.boost * x.dt / tau) + h * min(1.0, x.boost * x.dt / m if m else 1.0)
                assert x.boost * x.dt / got == pytest.approx(share, rel=1e-12)
            else:
                assert got == tau - h * (tau - m)
        S[ahf.S_CLIP_H], S[ahf.S_CLIP_T] = 0.5, 3.0  # boost T = 12 s > tau: the time constant stays
        assert ahf._clip_heading(P, S, x, 5.0, 0.001, 0.0)[0] == 5.0


@pytest.mark.skipif(not accel.available(), reason="_ahf_accel not built")
@pytest.mark.parametrize("mix", [True, False])
def test_backends_bit_identical_through_a_clip(mix):
    """Every state value after every sample is the same double in both backends, through the clipped
    turn and tilt flicks, with the option on and off."""
    for kw in (dict(), dict(axis=0), dict(seed=3, peak_dps=1200.0)):
        gyr, acc, mag, _, _ = _flicks(**kw)
        out = []
        for backend in ("python", "c"):
            out.append(run_states(backend, gyr, acc, mag, sample_rate=RATE, clip_heading_mix=mix,
                                  gyr_range=math.radians(500.0)))
        assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])


def test_option_on_by_default_and_layout():
    assert ahf.AdaptiveHybridFilter(sample_rate=100.0, backend="python")._pp[ahf.P_CLIP_MIX] == 1.0
    off = ahf.AdaptiveHybridFilter(sample_rate=100.0, backend="python", clip_heading_mix=False)
    assert off._pp[ahf.P_CLIP_MIX] == 0.0
    assert ahf.P_CLIP_MIX == 73 < ahf.N_PARAMS and accel.LAYOUT_VERSION == 31
