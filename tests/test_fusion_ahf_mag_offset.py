"""The body-fixed field offset's online estimate (``mag_offset_track``).

A magnet fixed to the node adds an offset ``o`` in the body frame, so between two readings ``j``, ``k``
``m_k - R_rel^T m_j = (I - R_rel^T) o`` with ``R_rel`` the gyroscope's rotation between them. The
stage fits ``o`` to such pairs (a recursive least squares forgotten over ``mag_offset_tau``) and takes
the part the data determine off the reading before the field's stages. Shown here: the estimate finds
a magnet fixed to the node during hand-held motion (the simulator's ``attached_magnet_2cm``); turning
about one axis leaves the offset along it unobservable, and the estimate does not move there; the
estimate is not applied while it is within the noise (the orientation is the filter's without the
option, bit for bit, until the magnet comes); on BROAD trial 32 (a magnet fixed 1 cm from the sensor
during the motion) the total RMSE falls. On by default; off, none of its state is written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter
from tests.ahf_backends import (BACKENDS, assert_backends_agree, assert_default_is, run_states, run_trace,
                                 simulated_trace)

scenarios = pytest.importorskip("hmcs_daemon.simulator.scenarios")

_BROAD = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "broad"
_BROAD_ALT = Path("/work/shared/datasets/broad")


def _offset(states: np.ndarray) -> np.ndarray:
    return states[:, ahf.S_OFS_O:ahf.S_OFS_O + 3]


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_estimate_finds_a_magnet_fixed_to_the_node(backend):
    res = scenarios.simulate("attached_magnet_2cm", duration=60.0, seed=3)
    trace = next(iter(res.nodes.values()))
    true = np.asarray(res.extra["magnet_offset_ut"])
    assert np.linalg.norm(true[-1]) > 30.0  # uT: the magnet's offset, fixed from 21.5 s
    q0, _ = run_trace(backend, trace, mag_offset_track=False)
    q1, s1 = run_trace(backend, trace)
    est = _offset(s1)
    # before the magnet the estimate stays within the noise and is not applied: the orientation is
    # the filter's without the option, bit for bit
    before = trace.t < 20.0
    assert np.abs(est[before]).max() < 1.5
    assert q0[before].tobytes() == q1[before].tobytes()
    # within 10 s of the attachment it is found to within a fifth, then to within 2.5 uT
    # (measured: 5.3 uT at 31.5 s, 2.3 uT at 40 s, 1.4 uT at the end, of 41 uT)
    at = trace.t.searchsorted([31.5, 40.0, 59.9])
    err = np.linalg.norm(est[at] - true[at], axis=1)
    assert err[0] < 8.0 and err[1] < 3.5 and err[2] < 2.5
    # the reading less the applied estimate is back at the reference's norm
    m = trace.mag[-300:]
    keep = ~np.isnan(m).any(axis=1)
    raw = np.linalg.norm(m[keep], axis=1)
    fixed = np.linalg.norm(m[keep] - est[-300:][keep], axis=1)
    ref = s1[-1, ahf.S_REF_NORM]
    assert np.abs(raw / ref - 1.0).mean() > 0.15 and np.abs(fixed / ref - 1.0).max() < 0.03


def _turn_about_z(offset, seconds: float = 60.0, rate: float = 100.0, seed: int = 0):
    """A flat node turning about the vertical at 1 rad/s after a 5 s rest, a field of 20 uT north
    and 45 uT down, ``offset`` (uT, body frame) fixed to it from the start; the readings' noise 0.3 uT."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    w = np.where(t >= 5.0, 1.0, 0.0)
    angle = np.cumsum(w) / rate
    q = np.stack([np.cos(angle / 2), 0 * angle, 0 * angle, np.sin(angle / 2)], axis=1)
    gyr = np.stack([0 * t, 0 * t, w], axis=1) + rng.normal(0.0, 0.002, (t.size, 3))
    acc = np.tile([0.0, 0.0, 9.81], (t.size, 1)) + rng.normal(0.0, 0.02, (t.size, 3))
    b = np.array([0.0, 20.0, -45.0])
    mag = quat.rotate(quat.conjugate(q), np.broadcast_to(b, (t.size, 3))) + np.asarray(offset)
    mag = mag + rng.normal(0.0, 0.3, (t.size, 3))
    return gyr, acc, mag


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_axis_not_turned_about_is_not_estimated(backend):
    gyr, acc, mag = _turn_about_z([4.0, -3.0, 5.0])
    _, s = run_states(backend, gyr, acc, mag, mag_offset_track=True)
    est = _offset(s)
    info = s[:, ahf.S_OFS_I:ahf.S_OFS_I + 6]
    # at rest nothing is learned
    assert np.abs(est[:450]).max() < 0.5 and np.abs(info[:450]).max() < 1e-3
    # turning about z: x and y are found, z (along the axis) is not observable and stays put
    assert np.abs(est[-1, :2] - [4.0, -3.0]).max() < 0.3
    assert abs(est[-1, 2]) < 0.5
    assert info[-1, 5] < 1e-3 * min(info[-1, 0], info[-1, 3])


def _tumble(offset, onset: float, seconds: float = 60.0, rate: float = 100.0, seed: int = 0, lag: float = 0.0,
            speed: float = 1.0):
    """A node at rest for 5 s, then turning about all three axes (about 1 rad/s), in a field of 20 uT
    north and 45 uT down, ``offset`` (uT, body frame) fixed to it from ``onset`` s on (0: from the
    start, the reference learned with it); the readings' noise 0.3 uT, each taken ``lag`` s early; the
    rates ``speed`` times those."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    on = (t >= 5.0)[:, None]
    w = speed * on * np.stack([0.6 * np.sin(0.3 * t), 0.8 * np.cos(0.2 * t), 0.7 + 0.3 * np.sin(0.1 * t)], axis=1)
    q = np.empty((t.size, 4))
    q[0] = [1.0, 0.0, 0.0, 0.0]
    for i in range(1, t.size):
        q[i] = quat.normalize(quat.multiply(q[i - 1], quat.from_rotation_vector(w[i] / rate)))
    gyr = w + rng.normal(0.0, 0.002, (t.size, 3))
    acc = quat.rotate_inverse(q, np.broadcast_to([0.0, 0.0, 9.81], (t.size, 3))) + rng.normal(0.0, 0.02, (t.size, 3))
    qm = quat.multiply(q, quat.from_rotation_vector(-w * lag)) if lag else q
    mag = quat.rotate_inverse(qm, np.broadcast_to([0.0, 20.0, -45.0], (t.size, 3)))
    mag = mag + np.where((t >= onset)[:, None], np.asarray(offset, dtype=float), 0.0)
    return gyr, acc, mag + rng.normal(0.0, 0.3, (t.size, 3))


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_offset_there_when_the_reference_was_learned_is_left_to_it(backend):
    # the same offset from the start (the reference learned with it) and from 30 s on (after it):
    # the estimate finds both, the evidence says which, and only the second is taken off
    offset = [4.0, -3.0, 5.0]
    runs = {}
    for onset in (0.0, 30.0):
        gyr, acc, mag = _tumble(offset, onset)
        q0, _ = run_states(backend, gyr, acc, mag, mag_offset_track=False)
        q1, s1 = run_states(backend, gyr, acc, mag)
        runs[onset] = q0, q1, s1
    q0, q1, s1 = runs[0.0]
    assert np.abs(_offset(s1)[-1] - offset).max() < 0.5
    assert s1[-1, ahf.S_OFS_LLR] == 36.0  # (the evidence's bound: there when it was learned)
    assert np.degrees(quat.angle_between(q0, q1)).max() < 0.5
    q0, q1, s1 = runs[30.0]
    assert np.abs(_offset(s1)[-1] - offset).max() < 1.5
    assert s1[-1, ahf.S_OFS_LLR] == -36.0  # (came after it)
    assert np.degrees(quat.angle_between(q0[-500:], q1[-500:])).max() > 1.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_late_readings_are_not_read_as_an_offset(backend):
    # no offset, every reading 8 ms late while turning at 1 rad/s: the pairs' residual lies along
    # the rotation's w x m, which their covariance gives to the readings' timing
    gyr, acc, mag = _tumble([0.0, 0.0, 0.0], 0.0, lag=0.008)
    _, s = run_states(backend, gyr, acc, mag, mag_offset_track=True)
    assert np.linalg.norm(_offset(s)[1000:], axis=1).max() < 0.6


@pytest.mark.parametrize("backend", BACKENDS)
def test_on_by_default_and_off_leaves_its_state_unused(backend):
    """On by default; off, none of its state is ever written (the offset estimate, its pairs and its
    reference stay 0) and the magnet is not taken off, and flags mode and the paper's filter never read
    it: on changes nothing there."""
    trace = simulated_trace("attached_magnet_3cm", 40.0, 1)
    q0, s0 = assert_default_is(backend, trace, "mag_offset_track", True, False)
    q2, s2 = run_trace(backend, trace, mag_offset_track=False)
    assert q2.tobytes() != q0.tobytes()
    assert not s2[:, ahf.S_OFS_M:ahf.S_OFS_O + 3].any() and not s2[:, ahf.S_OFS_MREF:ahf.S_OFS_MD + 3].any()
    assert np.abs(s0[:, ahf.S_OFS_O:ahf.S_OFS_O + 3]).max() > 5.0  # (on: the magnet's 12-24 uT found)


def test_backends_agree_with_it_on():
    if not accel.available():
        pytest.skip("_ahf_accel not built")
    for name, seed in (("attached_magnet_3cm", 2), ("arm_swing", 0), ("gyro_clipping", 1)):
        trace = simulated_trace(name, 40.0, seed)
        assert_backends_agree(trace, name, mag_offset_track=True)


def _broad_dir() -> Path | None:
    for p in (_BROAD, _BROAD_ALT):
        if p.is_dir():
            return p
    return None


@pytest.mark.skipif(_broad_dir() is None, reason="../shared/datasets/broad not present")
def test_broad_attached_magnet_trial():
    from hmcs_daemon.simulator import accuracy, tuning

    ds = next(d for d in accuracy.broad_datasets(_broad_dir()) if d.name.startswith("32_"))
    rec = ds.recordings[0]
    rms = lambda params: float(np.sqrt(np.mean(tuning.squared_errors(tuning.run_ahf(params, rec), rec))))
    # measured: 2.46 -> 1.19 deg total RMSE
    assert rms({}) < rms(dict(mag_offset_track=False)) - 0.8


def test_option_on_by_default_and_layout():
    f = AdaptiveHybridFilter(sample_rate=100.0, backend="python", mag_offset_track=False)
    assert f._pp[ahf.P_OFS_TAU] == 0.0
    assert AdaptiveHybridFilter(sample_rate=100.0, backend="python", continuous=False)._pp[ahf.P_OFS_TAU] == 0.0
    on = AdaptiveHybridFilter(sample_rate=200.0, backend="python")
    assert on._pp[ahf.P_OFS_TAU] == 5.0
    assert on._pp[ahf.P_OFS_PAIR] == 0.25 * 200.0 - 0.5
    assert on._pp[ahf.P_OFS_NOISE2] == pytest.approx(2.0 * 0.7 ** 2)
    assert ahf.P_OFS_NOISE2 == 79 and ahf.S_OFS_O + 3 == 92 == ahf.S_GYR_MEAN
    assert ahf.S_OFS_MREF == 96 and ahf.S_OFS_LLR == 99 and ahf.S_OFS_MD == 100 < ahf.N_STATE
    assert accel.LAYOUT_VERSION >= 36
    with pytest.raises(ValueError, match="mag_offset_tau"):
        AdaptiveHybridFilter(sample_rate=100.0, mag_offset_track=True, mag_offset_tau=0.0)
    with pytest.raises(ValueError, match="mag_offset_track"):
        AdaptiveHybridFilter(sample_rate=100.0, mag_offset_track="sometimes")



def _misaligned(mag: np.ndarray, angle_deg: float, scale: float) -> np.ndarray:
    """``mag`` (N, 3) as read by a magnetometer whose axes are turned by ``angle_deg`` about (1, 1, 0) /
    sqrt(2) against the gyroscope's and whose first axis reads ``scale`` too much (a calibration's
    residual, a frame error of the field against the gyroscope's rotation)."""
    a = np.radians(angle_deg) / np.sqrt(2.0)
    turn = np.broadcast_to(quat.from_rotation_vector(np.array([a, a, 0.0])), (mag.shape[0], 4))
    out = quat.rotate_inverse(turn, mag)
    out[:, 0] *= 1.0 + scale
    return out


def _significance(states: np.ndarray) -> np.ndarray:
    """The offset estimate's squared size in its standard deviations, ``o^T I o``, after each sample."""
    a, b, c, d, e, f = (states[:, ahf.S_OFS_I + k] for k in range(6))
    o0, o1, o2 = (states[:, ahf.S_OFS_O + k] for k in range(3))
    return (a * o0 * o0 + d * o1 * o1 + f * o2 * o2 + 2.0 * (b * o0 * o1 + c * o0 * o2 + e * o1 * o2))


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_frame_error_counted_is_less_significant_as_an_offset(backend):
    """No magnet; a magnetometer turned 2 deg against the gyroscope with a 2 % scale error on one axis
    (BROAD's sensor has a frame error of 1-3 %), turned fast (2-4 rad/s, a pair's rotation 0.5-1 rad):
    the pairs' residual grows with their rotation, and without the frame error in their covariance
    the estimate reads it as an offset of 0.9 uT whose squared significance ``o^T I o`` is 11.4 on
    average over the last 40 s (peak 16.5); with ``mag_offset_frame_error`` 0.02 (the MPU6050's
    cross-axis sensitivity) counted, 9.6 (peak 12.5; 7.3 at 0.035). Its default, 0, is the filter
    without the term bit for bit."""
    gyr, acc, mag = _tumble([0.0, 0.0, 0.0], 0.0, speed=4.0)
    mag = _misaligned(mag, 2.0, 0.02)
    q0, s0 = run_states(backend, gyr, acc, mag)
    q1, s1 = run_states(backend, gyr, acc, mag, mag_offset_frame_error=0.0)
    assert q0.tobytes() == q1.tobytes() and s0.tobytes() == s1.tobytes()
    _, s2 = run_states(backend, gyr, acc, mag, mag_offset_frame_error=0.02)
    late = slice(2000, None)
    c0, c2 = _significance(s0)[late], _significance(s2)[late]
    assert c0.mean() > 9.0 and c2.mean() < 0.9 * c0.mean() and c2.max() < 0.8 * c0.max()
    assert np.linalg.norm(_offset(s2)[late], axis=1).mean() < 1.2


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_frame_error_is_off_by_default(backend):
    trace = simulated_trace("attached_magnet_3cm", 40.0, 1)
    q0, _ = assert_default_is(backend, trace, "mag_offset_frame_error", 0.0, 0.02)
    q2, _ = run_trace(backend, trace, mag_offset_frame_error=0.02)
    assert q2.tobytes() != q0.tobytes()
    f = AdaptiveHybridFilter(sample_rate=100.0, backend="python", mag_offset_frame_error=0.03)
    assert f._pp[ahf.P_OFS_FRAME2] == pytest.approx(0.03 ** 2)
    assert ahf.P_OFS_FRAME2 == 82 < ahf.N_PARAMS and accel.LAYOUT_VERSION >= 40
    with pytest.raises(ValueError, match="mag_offset_frame_error"):
        AdaptiveHybridFilter(sample_rate=100.0, mag_offset_frame_error=-0.01)


def test_backends_agree_with_the_frame_error_on():
    if not accel.available():
        pytest.skip("_ahf_accel not built")
    for name, seed in (("attached_magnet_3cm", 2), ("attached_magnet_5cm", 0)):
        trace = simulated_trace(name, 40.0, seed)
        assert_backends_agree(trace, name, mag_offset_frame_error=0.02)
