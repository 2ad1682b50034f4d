"""Orientation error metrics, as used by the BROAD benchmark and by the paper's Table 1.

Error quaternion in the earth frame, per sample: ``e = q_est * conj(q_ref)`` (both body to ENU).
From it (all in radians):

- total error        ``2 * acos(|e_w|)``
- heading error      ``2 * atan(e_z / e_w)`` (signed; its magnitude is the BROAD heading error)
- inclination error  ``2 * acos(sqrt(e_w^2 + e_z^2))``

The heading/inclination split is exact: ``e`` factors into a rotation about earth Up times a rotation
about a horizontal axis. The paper instead compares Euler angles (roll, pitch, heading) and reports the
mean and maximum absolute difference; :func:`euler_errors` does that with angle wrap-around.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hmcs_daemon.fusion import quaternion as quat


def _pair(q_est, q_ref) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(q_est, dtype=float)
    b = np.asarray(q_ref, dtype=float)
    if a.shape != b.shape or a.shape[-1:] != (4,):
        raise ValueError(f"q_est and q_ref must both be (..., 4) of one shape, got {a.shape} and {b.shape}")
    return a, b


def error_quaternion(q_est, q_ref) -> np.ndarray:
    """``q_est * conj(q_ref)`` (..., 4), normalised; NaN rows stay NaN."""
    a, b = _pair(q_est, q_ref)
    return quat.normalize(quat.multiply(a, quat.conjugate(b)))


def total_error(q_est, q_ref) -> np.ndarray:
    """Total rotation between estimate and reference, radians (...,)."""
    e = error_quaternion(q_est, q_ref)
    return 2.0 * np.arccos(np.clip(np.abs(e[..., 0]), 0.0, 1.0))


def heading_error(q_est, q_ref) -> np.ndarray:
    """Signed heading error (rotation about earth Up), radians in (-pi, pi] (...,)."""
    e = error_quaternion(q_est, q_ref)
    w = e[..., 0]
    z = e[..., 3]
    # atan(z/w) with w may be 0: use the sign-fixed atan2 (q and -q are one rotation)
    s = np.where(w < 0, -1.0, 1.0)
    return 2.0 * np.arctan2(s * z, s * w)


def inclination_error(q_est, q_ref) -> np.ndarray:
    """Tilt error (rotation about a horizontal axis), radians in [0, pi] (...,)."""
    e = error_quaternion(q_est, q_ref)
    c = np.sqrt(e[..., 0] ** 2 + e[..., 3] ** 2)
    return 2.0 * np.arccos(np.clip(c, 0.0, 1.0))


def wrap_angle(a) -> np.ndarray:
    """Angles (radians) wrapped to [-pi, pi)."""
    a = np.asarray(a, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def euler_errors(q_est, q_ref) -> np.ndarray:
    """Absolute differences of roll, pitch and heading (yaw) Euler angles, radians (..., 3), wrapped."""
    a, b = _pair(q_est, q_ref)
    return np.abs(wrap_angle(quat.to_euler(a) - quat.to_euler(b)))


def rmse(x, mask=None) -> float:
    """Root mean square of ``x`` over ``mask`` (bool, same shape; ``None`` = all), skipping NaN.

    Returns NaN when nothing is left.
    """
    x = np.asarray(x, dtype=float)
    sel = np.isfinite(x)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != x.shape:
            raise ValueError(f"mask shape {mask.shape} does not match {x.shape}")
        sel &= mask
    if not np.any(sel):
        return float("nan")
    return float(np.sqrt(np.mean(x[sel] ** 2)))


def _mean_max(x: np.ndarray, sel: np.ndarray) -> tuple[float, float]:
    v = x[sel & np.isfinite(x)]
    if v.size == 0:
        return float("nan"), float("nan")
    return float(np.mean(v)), float(np.max(v))


@dataclass(frozen=True)
class ErrorSummary:
    """Error statistics in degrees over the selected samples."""

    roll_mean: float
    roll_max: float
    pitch_mean: float
    pitch_max: float
    heading_mean: float
    heading_max: float
    inclination_rmse: float
    heading_rmse: float
    total_rmse: float
    samples: int


def summarize(q_est, q_ref, mask=None) -> ErrorSummary:
    """Table-1 statistics (Euler mean/max absolute error) and BROAD RMSEs, degrees.

    :param q_est: estimates (N, 4); NaN rows (no estimate) are skipped.
    :param q_ref: reference (N, 4); NaN rows (no reference) are skipped.
    :param mask: (N,) bool of samples that count, or ``None`` for all.
    """
    a, b = _pair(q_est, q_ref)
    if a.ndim != 2:
        raise ValueError(f"summarize needs (N, 4) arrays, got {a.shape}")
    n = a.shape[0]
    sel = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if sel.shape != (n,):
        raise ValueError(f"mask must be ({n},), got {sel.shape}")
    sel = sel & np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    eul = np.degrees(euler_errors(a, b))
    rm, rx = _mean_max(eul[:, 0], sel)
    pm, px = _mean_max(eul[:, 1], sel)
    hm, hx = _mean_max(eul[:, 2], sel)
    return ErrorSummary(
        roll_mean=rm, roll_max=rx, pitch_mean=pm, pitch_max=px, heading_mean=hm, heading_max=hx,
        inclination_rmse=float(np.degrees(rmse(inclination_error(a, b), sel))),
        heading_rmse=float(np.degrees(rmse(heading_error(a, b), sel))),
        total_rmse=float(np.degrees(rmse(total_error(a, b), sel))),
        samples=int(np.count_nonzero(sel)),
    )
