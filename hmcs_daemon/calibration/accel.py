"""Accelerometer offset and scale from static positions (the six-position method).

Model (x-io Fusion's form): ``a_c = M @ (a_u - b)`` with offset ``b`` (3,) m/s^2 and matrix ``M`` (3, 3).
The per-axis model has a diagonal ``M`` (scale correction per axis); the full model also fits
cross-axis misalignment (symmetric ``M``).

Procedure (as ArduPilot's: level, right side, left side, nose down, nose up, on its back): put each
axis up and down in turn and hold still a few seconds. Stillness matters far more than exact angles;
the per-axis fit minimises the error of ``|a_c| - g`` over the poses (Gauss-Newton, as older ArduPilot
``_calibrate_accel``), so poses within about 20 degrees of the axes are fine. The full model needs at
least nine still poses in varied orientations and uses the ellipsoid fit of
:mod:`hmcs_daemon.calibration.magnetometer` with target norm g.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hmcs_daemon.errors import CalibrationError

log = logging.getLogger(__name__)

STANDARD_GRAVITY = 9.80665  # m/s^2

#: pose names in order: the axis that points up
POSES = ("+x", "-x", "+y", "-y", "+z", "-z")
#: a scale correction further than this from 1 means a bad pose or a wrong full-scale setting (ArduPilot: 0.1)
MAX_SCALE_ERROR = 0.1
#: largest plausible offset, m/s^2 (MPU6050 zero-g output: +-50 mg X/Y, +-80 mg Z; 2 m/s^2 leaves margin)
MAX_OFFSET = 2.0


@dataclass(frozen=True, slots=True)
class AccelFit:
    """Result: ``offset`` (3,) m/s^2, ``matrix`` (3, 3), ``model`` ("per-axis" or "full"),
    ``rms_residual`` of ``|a_c| - g`` over the poses in m/s^2, and the pose means used (K, 3)."""

    offset: np.ndarray
    matrix: np.ndarray
    model: str
    rms_residual: float
    pose_means: np.ndarray

    def apply(self, acc) -> np.ndarray:
        """Corrected specific force, (..., 3) m/s^2."""
        return (np.asarray(acc, dtype=float) - self.offset) @ self.matrix.T


def still_segments(acc, gyr, sample_rate: float, *, window_s: float = 0.5, min_still_s: float = 1.5,
                   acc_std_max: float = 0.08, gyro_std_max: float = 0.02) -> list[np.ndarray]:
    """Split a recording into still segments and return each segment's accelerometer samples.

    A window of ``window_s`` is still when every axis' std is below ``acc_std_max`` (m/s^2) and
    ``gyro_std_max`` (rad/s); runs of consecutive still windows whose mean direction stays within 5 degrees
    form a segment; segments shorter than ``min_still_s`` are dropped.

    :param acc: (N, 3) m/s^2; :param gyr: (N, 3) rad/s or None; :returns: list of (n_k, 3) arrays.
    """
    acc = np.asarray(acc, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != 3:
        raise ValueError(f"acc must be (N, 3), got {acc.shape}")
    gyr = None if gyr is None else np.asarray(gyr, dtype=float)
    w = max(4, int(round(window_s * sample_rate)))
    segments: list[np.ndarray] = []
    current: list[np.ndarray] = []

    def close() -> None:
        if current and sum(len(c) for c in current) >= min_still_s * sample_rate:
            segments.append(np.concatenate(current))
        current.clear()

    for s in range(0, len(acc) - w + 1, w):
        a = acc[s:s + w]
        still = bool(np.all(a.std(axis=0) < acc_std_max))
        if still and gyr is not None:
            still = bool(np.all(gyr[s:s + w].std(axis=0) < gyro_std_max))
        if not still:
            close()
            continue
        if current:
            ref = current[0].mean(axis=0)
            m = a.mean(axis=0)
            if np.dot(ref, m) / (np.linalg.norm(ref) * np.linalg.norm(m)) < np.cos(np.radians(5.0)):
                close()
        current.append(a)
    close()
    return segments


def classify_pose(mean) -> str:
    """The pose name ("+x" ... "-z") of a still mean: the axis closest to up."""
    mean = np.asarray(mean, dtype=float)
    i = int(np.argmax(np.abs(mean)))
    return ("+" if mean[i] > 0 else "-") + "xyz"[i]


def _pose_means(windows, acc_std_max: float) -> np.ndarray:
    means = []
    for k, w in enumerate(windows):
        w = np.asarray(w, dtype=float).reshape(-1, 3)
        if len(w) < 10:
            raise CalibrationError(f"accel: pose {k + 1} has only {len(w)} samples; hold each pose for 2 s")
        std = w.std(axis=0)
        if np.any(std > acc_std_max):
            raise CalibrationError(
                f"accel: pose {k + 1} ({classify_pose(w.mean(axis=0))} up) was not still "
                f"(std {std.max():.3f} m/s^2 > {acc_std_max} m/s^2); hold the node still, e.g. against a box")
        means.append(w.mean(axis=0))
    return np.array(means)


def fit_six_position(windows, *, gravity: float = STANDARD_GRAVITY, fit_misalignment: bool = False,
                     acc_std_max: float = 0.08) -> AccelFit:
    """Fit offset and scale (and optionally misalignment) from still windows.

    :param windows: a sequence of (n_k, 3) arrays of accelerometer samples, m/s^2, one per still pose
        (e.g. from :func:`still_segments`); the poses must include every axis up and down ("+x" ... "-z").
    :param gravity: local gravity magnitude, m/s^2.
    :param fit_misalignment: fit the full symmetric matrix; needs at least 9 poses.
    :raises CalibrationError: a pose is missing, a pose was not still, or the fit is implausible.
    """
    if not gravity > 0:
        raise ValueError(f"gravity must be positive, got {gravity!r}")
    means = _pose_means(windows, acc_std_max)
    found = {classify_pose(m) for m in means}
    missing = [p for p in POSES if p not in found]
    if missing:
        raise CalibrationError(
            f"accel: missing poses {', '.join(missing)} (axis pointing up); found {', '.join(sorted(found)) or 'none'}. "
            "Hold the node still with each axis up and then down (six positions)")
    if fit_misalignment:
        from hmcs_daemon.calibration.magnetometer import fit_ellipsoid

        if len(means) < 9:
            raise CalibrationError(
                f"accel: the misalignment fit needs at least 9 still poses in varied orientations, got {len(means)}")
        offset, matrix, _ = fit_ellipsoid(means, field_norm=gravity)
        model = "full"
    else:
        offset, scale = _fit_per_axis(means, gravity)
        matrix = np.diag(scale)
        model = "per-axis"
    fit = AccelFit(offset=offset, matrix=matrix, model=model, rms_residual=0.0, pose_means=means)
    resid = np.linalg.norm(fit.apply(means), axis=1) - gravity
    fit = AccelFit(offset=offset, matrix=matrix, model=model,
                   rms_residual=float(np.sqrt(np.mean(resid**2))), pose_means=means)
    scale_err = np.abs(np.linalg.eigvalsh(0.5 * (matrix + matrix.T)) - 1.0)
    if np.any(scale_err > MAX_SCALE_ERROR):
        raise CalibrationError(
            f"accel: scale correction {1 + scale_err.max():.3f} is more than {MAX_SCALE_ERROR:.0%} from 1; "
            "a pose was held wrongly or the accelerometer full-scale setting does not match the data")
    if np.any(np.abs(offset) > MAX_OFFSET):
        raise CalibrationError(
            f"accel: offset {np.round(offset, 3).tolist()} m/s^2 exceeds {MAX_OFFSET} m/s^2; check the poses")
    log.info("accel fit (%s): offset %s m/s^2, rms %.4f m/s^2", model, np.round(offset, 4), fit.rms_residual)
    return fit


def _fit_per_axis(means: np.ndarray, g: float) -> tuple[np.ndarray, np.ndarray]:
    """Offsets b and scales s minimising sum((|s * (a - b)| - g)^2); start from the min/max formula."""
    b = np.zeros(3)
    s = np.ones(3)
    for i, axis in enumerate("xyz"):
        up = means[[classify_pose(m) == "+" + axis for m in means]][:, i].mean()
        down = means[[classify_pose(m) == "-" + axis for m in means]][:, i].mean()
        b[i] = 0.5 * (up + down)
        s[i] = 2.0 * g / (up - down)
    p = np.concatenate((b, s))
    for _ in range(20):  # Gauss-Newton on r_k = |s*(a_k - b)| - g
        b, s = p[:3], p[3:]
        d = means - b
        c = s * d
        n = np.linalg.norm(c, axis=1)
        r = n - g
        # dn/db_i = -s_i * c_i / n ; dn/ds_i = d_i * c_i / n
        J = np.hstack((-(s * c) / n[:, None], d * c / n[:, None]))
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        p = p + step
        if np.max(np.abs(step)) < 1e-12:
            break
    return p[:3], p[3:]
