"""Joint angles from segment orientations, in degrees.

All segment frames follow :mod:`hmcs_daemon.body.skeleton` (X forward, Y proximal, Z right in the
N-pose). A joint's relative rotation is ``q_rel = q_parent^-1 * q_child`` (the child segment in the
parent's frame); all angles are 0 in the N-pose. Left-side joints are mirrored through the sagittal
plane (Z -> -Z) first, so every angle has the same anatomical meaning on both sides.

Elbow (ISB, Wu et al. 2005, forearm relative to humerus, Z-X-Y sequence ``R = Rz(a) Rx(b) Ry(c)``):

- ``flexion`` = a: positive = flexion (the forearm's distal end moves forward), 0 = straight;
- ``carrying`` = -b: positive = the distal end moves laterally (abduction/valgus);
- ``pronation`` = c: positive = pronation, negative = supination (0 = palm facing the thigh);
- ``flexion_axis``: unsigned angle between the two long axes, ``acos(y_upper . y_fore)``: robust,
  independent of the mounting error about the long axis.

Shoulder (humerus relative to the trunk, or to the upright frame facing forward for a root segment):

- Z-X-Y (as Xsens MVN exports): ``flexion`` (forward positive), ``abduction`` (lateral positive),
  ``rotation`` (internal positive); gimbal lock at 90 degrees abduction;
- Y-X-Y (ISB shoulder recommendation): ``plane`` of elevation (0 = frontal plane/abduction, 90 = forward),
  ``elevation`` (>= 0, angle of the arm from hanging) and ``axial`` rotation; plane and axial are
  undefined at elevation 0 and reported as NaN below 5 degrees of elevation.

Generic (hip, knee, ankle, spine, ...): Z-X-Y ``flexion`` (times the segment's ``flexion_sign``),
``abduction``, ``rotation`` as for the shoulder.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from hmcs_daemon.body.skeleton import Skeleton, npose_quaternion
from hmcs_daemon.fusion import quaternion as Q

_MIRROR = np.diag([1.0, 1.0, -1.0])
#: below this elevation the Y-X-Y plane and axial angles are reported as NaN (degrees)
MIN_ELEVATION_DEG = 5.0


def relative(q_parent, q_child) -> np.ndarray:
    """``q_parent^-1 * q_child`` (..., 4): the child's orientation in the parent's frame."""
    return Q.multiply(Q.conjugate(q_parent), q_child)


def _matrix(q_rel, side: str) -> np.ndarray:
    R = Q.to_matrix(q_rel)
    if side == "left":
        R = _MIRROR @ R @ _MIRROR
    return R


def euler_zxy(R: np.ndarray) -> np.ndarray:
    """Angles ``[a, b, c]`` (radians, (..., 3)) with ``R = Rz(a) Rx(b) Ry(c)``; b in [-pi/2, pi/2]."""
    b = np.arcsin(np.clip(R[..., 2, 1], -1.0, 1.0))
    a = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
    c = np.arctan2(-R[..., 2, 0], R[..., 2, 2])
    return np.stack((a, b, c), axis=-1)


def euler_yxy(R: np.ndarray) -> np.ndarray:
    """Angles ``[a, b, c]`` (radians) with ``R = Ry(a) Rx(b) Ry(c)`` and b in [-pi, 0] (so that, for a
    right arm, a = plane of elevation with 0 = abduction and -b = elevation)."""
    b = -np.arccos(np.clip(R[..., 1, 1], -1.0, 1.0))
    a = np.arctan2(-R[..., 0, 1], -R[..., 2, 1])
    c = np.arctan2(-R[..., 1, 0], R[..., 1, 2])
    return np.stack((a, b, c), axis=-1)


def long_axis_angle(q_a, q_b) -> np.ndarray:
    """Angle (degrees) between the Y (long) axes of two segments."""
    ya = Q.rotate(q_a, np.array([0.0, 1.0, 0.0]))
    yb = Q.rotate(q_b, np.array([0.0, 1.0, 0.0]))
    return np.degrees(np.arccos(np.clip(np.sum(ya * yb, axis=-1), -1.0, 1.0)))


def elbow_angles(q_upper, q_fore, side: str = "right") -> dict[str, np.ndarray]:
    """Elbow angles in degrees (see the module docstring) from segment-to-ENU quaternions (..., 4)."""
    a, b, c = np.moveaxis(np.degrees(euler_zxy(_matrix(relative(q_upper, q_fore), side))), -1, 0)
    return {"flexion": a, "carrying": -b, "pronation": c, "flexion_axis": long_axis_angle(q_upper, q_fore)}


def shoulder_angles(q_trunk, q_upper, side: str = "right") -> dict[str, np.ndarray]:
    """Shoulder angles in degrees (module docstring); ``q_trunk`` may be the upright N-pose frame."""
    R = _matrix(relative(q_trunk, q_upper), side)
    fz, bz, rz = np.moveaxis(np.degrees(euler_zxy(R)), -1, 0)
    pa, pb, pc = np.moveaxis(np.degrees(euler_yxy(R)), -1, 0)
    elevation = -pb
    low = elevation < MIN_ELEVATION_DEG
    return {"flexion": fz, "abduction": -bz, "rotation": rz, "elevation": elevation,
            "plane": np.where(low, np.nan, pa), "axial": np.where(low, np.nan, pc)}


def generic_angles(q_parent, q_child, side: str = "center", flexion_sign: float = 1.0) -> dict[str, np.ndarray]:
    """Z-X-Y ``flexion`` (times ``flexion_sign``), ``abduction``, ``rotation`` in degrees."""
    a, b, c = np.moveaxis(np.degrees(euler_zxy(_matrix(relative(q_parent, q_child), side))), -1, 0)
    return {"flexion": flexion_sign * a, "abduction": -b, "rotation": c}


def body_angles(skeleton: Skeleton, q_segments: Mapping[str, np.ndarray],
                forward: str | float = "+x") -> dict[str, float]:
    """Every joint angle of a body as ``"<joint_name>.<angle>" -> degrees``.

    Only joints whose child segment is in ``q_segments`` are reported (a segment without a node follows
    its parent and has no angles of its own). A root segment is measured against the upright frame facing
    ``forward``. For a two-node arm this gives ``shoulder.flexion`` ... and ``elbow.flexion``,
    ``elbow.pronation``, ...
    """
    qs = skeleton.resolve(q_segments, forward)
    ref = npose_quaternion(forward)
    out: dict[str, float] = {}
    for s in skeleton.segments:
        if s.joint == "none" or s.name not in q_segments:
            continue
        parent = qs[s.parent] if s.parent else ref
        if s.joint == "elbow":
            ang = elbow_angles(parent, qs[s.name], s.side)
            ang["flexion"] = s.flexion_sign * ang["flexion"]
        elif s.joint == "shoulder":
            ang = shoulder_angles(parent, qs[s.name], s.side)
            ang["flexion"] = s.flexion_sign * ang["flexion"]
        else:
            ang = generic_angles(parent, qs[s.name], s.side, s.flexion_sign)
        for k, v in ang.items():
            out[f"{s.joint_name}.{k}"] = float(v)
    return out


def wrap_deg(a) -> np.ndarray:
    """Angles wrapped to (-180, 180] degrees."""
    a = np.asarray(a, dtype=float)
    return 180.0 - np.mod(180.0 - a, 360.0)


__all__ = ["relative", "euler_zxy", "euler_yxy", "long_axis_angle", "elbow_angles", "shoulder_angles",
           "generic_angles", "body_angles", "wrap_deg"]
