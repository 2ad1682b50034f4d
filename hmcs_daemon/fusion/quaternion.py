"""Quaternion helpers shared by every filter, the simulator and the body model.

Conventions (the whole project): Hamilton product, scalar first ``[w, x, y, z]``, and a quaternion
``q`` maps body to earth: ``v_earth = q * v_body * q^-1``. The earth frame is ENU (x East, y North,
z Up). Every function broadcasts over leading axes: quaternions are ``(..., 4)``, vectors ``(..., 3)``.
Euler angles are intrinsic Z-Y'-X'' (yaw about Up, then pitch, then roll), in radians unless a name
says degrees; yaw is measured counter-clockwise from East (ENU convention).
"""

from __future__ import annotations

import math

import numpy as np

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p * q``; shapes (..., 4)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ),
        axis=-1,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate ``[w, -x, -y, -z]`` (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) along the last axis."""
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def canonical(q: np.ndarray) -> np.ndarray:
    """The same rotation with ``w >= 0`` (q and -q are one rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0.0, -q, q)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate body vector(s) ``v`` (..., 3) into the earth frame: ``q * v * q^-1``."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate earth vector(s) ``v`` into the body frame: ``q^-1 * v * q``."""
    return rotate(conjugate(q), v)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) with ``v_earth = R @ v_body``."""
    w, x, y, z = np.moveaxis(normalize(q), -1, 0)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), axis=-1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), axis=-1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), axis=-1),
        ),
        axis=-2,
    )


def from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) with ``w >= 0`` from rotation matrices (..., 3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    out = np.empty((R.shape[0], 4))
    tr = np.trace(R, axis1=1, axis2=2)
    for i, (m, t) in enumerate(zip(R, tr)):
        if t > 0:
            s = 2.0 * np.sqrt(1.0 + t)
            out[i] = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            out[i] = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            out[i] = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            out[i] = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    return canonical(normalize(out)).reshape(shape + (4,))


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternion(s) for a rotation of ``angle`` radians about unit ``axis`` (..., 3)."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=float)[..., None]
    return np.concatenate((np.cos(half), np.sin(half) * axis), axis=-1)


def from_rotation_vector(rv: np.ndarray) -> np.ndarray:
    """Quaternion(s) from rotation vectors (..., 3) in radians (axis times angle); exact for small angles."""
    rv = np.asarray(rv, dtype=float)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle -> 0.5 as angle -> 0
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5 - angle**2 / 48.0)
    return np.concatenate((np.cos(half), k * rv), axis=-1)


def to_rotation_vector(q: np.ndarray) -> np.ndarray:
    """Rotation vector(s) (..., 3) in radians of the shortest rotation equal to ``q``."""
    q = canonical(normalize(q))
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return k * q[..., 1:]


def from_euler(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Quaternion from intrinsic Z-Y'-X'' angles in radians: ``q = Rz(yaw) * Ry(pitch) * Rx(roll)``."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack(
        (
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ),
        axis=-1,
    )


def to_euler(q: np.ndarray) -> np.ndarray:
    """Intrinsic Z-Y'-X'' angles ``(..., 3)`` as ``[roll, pitch, yaw]`` in radians; pitch in [-pi/2, pi/2]."""
    w, x, y, z = np.moveaxis(normalize(q), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack((roll, pitch, yaw), axis=-1)


def to_euler_deg(q: np.ndarray) -> np.ndarray:
    """:func:`to_euler` in degrees."""
    return np.degrees(to_euler(q))


def euler_deg_one(q) -> np.ndarray:
    """:func:`to_euler_deg` of one quaternion (4,) with scalar maths: the same formulas, about ten
    times faster for a single sample (tests check both agree); :func:`euler_deg_rows` is its twin."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array((math.degrees(roll), math.degrees(pitch), math.degrees(yaw)))


def euler_deg_rows(q: np.ndarray) -> np.ndarray:
    """:func:`euler_deg_one` of every row of ``q`` (N, 4) at once, (N, 3) degrees: the same operations
    in the same order on arrays (numpy's ``arctan2``/``arcsin`` are the C library's where numpy has no
    SIMD version of them, as on x86-64 without AVX-512, and then every value is the same to the bit)."""
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    out = np.empty((len(q), 3))
    out[:, 0] = np.degrees(np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    s = 2 * (w * y - z * x)
    s = np.where(s < 1.0, s, 1.0)  # Python's min(1.0, s) and max(-1.0, s): NaN clips to 1 as there
    s = np.where(s > -1.0, s, -1.0)
    out[:, 1] = np.degrees(np.arcsin(s))
    out[:, 2] = np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return out


def angle_between(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rotation angle (radians, 0..pi) of ``p * q^-1``: the smallest angle between two orientations."""
    d = np.abs(np.sum(normalize(p) * normalize(q), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def from_acc_mag(acc: np.ndarray, mag: np.ndarray | None = None) -> np.ndarray:
    """Orientation (body to ENU) from one specific-force and optionally one magnetometer vector.

    :param acc: accelerometer, (3,), any unit; points Up at rest.
    :param mag: magnetometer, (3,), any unit, or ``None`` (or parallel to ``acc``) for a 6-axis
        start: then the smallest rotation that levels the body, with an arbitrary heading.
    :returns: unit quaternion (4,) with ``w >= 0``.
    """
    up = np.asarray(acc, dtype=float)
    up = up / np.linalg.norm(up)
    if mag is not None:
        east = np.cross(np.asarray(mag, dtype=float), up)
        n = np.linalg.norm(east)
        if n > 1e-9:
            east = east / n
            north = np.cross(up, east)
            # rows are the earth axes expressed in body coordinates: R^T
            return from_matrix(np.stack((east, north, up)))
    # no usable magnetometer: smallest rotation taking body "up" to earth Up
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s = np.linalg.norm(axis)
    c = float(np.dot(up, z))
    if s < 1e-12:
        return IDENTITY.copy() if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    return from_axis_angle(axis / s, np.arctan2(s, c))


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder scalar-first ``[w, x, y, z]`` to scalar-last ``[x, y, z, w]`` (Rerun's order), (..., 4).

    :raises ValueError: when the last axis is not 4 long.
    """
    q = np.asarray(q)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions must have a last axis of 4, got shape {q.shape}")
    return q[..., [1, 2, 3, 0]]


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`wxyz_to_xyzw`: ``[x, y, z, w]`` to ``[w, x, y, z]``, (..., 4)."""
    q = np.asarray(q)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions must have a last axis of 4, got shape {q.shape}")
    return q[..., [3, 0, 1, 2]]
