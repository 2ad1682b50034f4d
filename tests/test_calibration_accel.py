"""Six-position accelerometer calibration."""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.calibration.accel import STANDARD_GRAVITY as G, classify_pose, fit_six_position, still_segments
from hmcs_daemon.errors import CalibrationError
from hmcs_daemon.fusion import quaternion as Q

OFFSET = np.array([0.25, -0.4, 0.6])
SCALE = np.array([1.03, 0.97, 1.015])  # raw = true * SCALE + OFFSET


def pose_windows(rng, tilt_deg=0.0, poses=("+x", "-x", "+y", "-y", "+z", "-z"), n=200, noise=0.03):
    axes = {"+x": [1, 0, 0], "-x": [-1, 0, 0], "+y": [0, 1, 0], "-y": [0, -1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1]}
    out = []
    for p in poses:
        up = np.array(axes[p], dtype=float)
        # tilt the pose a little off the axis, as a hand-held pose would be
        tilt = Q.from_rotation_vector(np.radians(tilt_deg) * Q.normalize(np.append(0, rng.normal(size=3)))[1:])
        g_body = Q.rotate(tilt, G * up)
        out.append(g_body * SCALE + OFFSET + rng.normal(scale=noise, size=(n, 3)))
    return out


def test_recovers_offsets_and_scales_exact_poses():
    fit = fit_six_position(pose_windows(np.random.default_rng(1)))
    assert np.allclose(fit.offset, OFFSET, atol=0.01)
    assert np.allclose(np.diag(fit.matrix), 1 / SCALE, atol=1e-3)
    assert fit.model == "per-axis" and fit.rms_residual < 0.01


def test_recovers_with_poses_off_axis():
    fit = fit_six_position(pose_windows(np.random.default_rng(2), tilt_deg=12.0))
    assert np.allclose(fit.offset, OFFSET, atol=0.03)
    assert np.allclose(np.diag(fit.matrix), 1 / SCALE, atol=3e-3)
    corrected = fit.apply(np.array([w.mean(axis=0) for w in pose_windows(np.random.default_rng(3), 20.0)]))
    assert np.allclose(np.linalg.norm(corrected, axis=1), G, atol=0.03)


def test_full_model_with_misalignment():
    rng = np.random.default_rng(4)
    M_true = np.array([[1.02, 0.01, -0.015], [0.01, 0.98, 0.02], [-0.015, 0.02, 1.01]])  # raw = M_true g + b
    wins = []
    for k in range(14):
        up = Q.normalize(rng.normal(size=3)) if k >= 6 else np.eye(3)[k // 2] * (1 if k % 2 == 0 else -1)
        wins.append(G * up @ M_true.T + OFFSET + rng.normal(scale=0.02, size=(200, 3)))
    fit = fit_six_position(wins, fit_misalignment=True)
    assert fit.model == "full"
    assert np.allclose(fit.offset, OFFSET, atol=0.02)
    assert np.allclose(fit.matrix @ M_true, np.eye(3), atol=3e-3)


def test_refuses_missing_pose():
    with pytest.raises(CalibrationError, match=r"missing poses -y"):
        fit_six_position(pose_windows(np.random.default_rng(5), poses=("+x", "-x", "+y", "+z", "-z")))


def test_refuses_pose_not_still():
    wins = pose_windows(np.random.default_rng(6))
    wins[2] = wins[2] + np.random.default_rng(7).normal(scale=0.5, size=wins[2].shape)
    with pytest.raises(CalibrationError, match="not still"):
        fit_six_position(wins)


def test_refuses_wrong_range_scale():
    wins = [w * 2.0 for w in pose_windows(np.random.default_rng(8))]  # data decoded with the wrong range
    with pytest.raises(CalibrationError, match="full-scale"):
        fit_six_position(wins)


def test_still_segments_split_a_recording():
    rng = np.random.default_rng(9)
    parts = []
    for w in pose_windows(rng, n=300):
        parts.append(w)
        parts.append(rng.normal(scale=3.0, size=(80, 3)) + w.mean(axis=0))  # handling between poses
    segs = still_segments(np.concatenate(parts), None, 100.0)
    assert [classify_pose(s.mean(axis=0)) for s in segs] == ["+x", "-x", "+y", "-y", "+z", "-z"]
    fit = fit_six_position(segs)
    assert np.allclose(fit.offset, OFFSET, atol=0.02)
