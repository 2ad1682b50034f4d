"""Fixed rotations between our world (ENU, right-handed, Z up) and each export's world.

Our segment frames (:mod:`hmcs_daemon.body.skeleton`): X forward, Y up (along the limb, proximally),
Z to the subject's right, all equal to the upright N-pose frame ``q_N = npose_quaternion(forward)``
when the subject stands in the N-pose facing ``forward``. A segment orientation ``q_GB`` maps segment
to ENU.

- **OpenSim ground** (Y up): X = the subject's forward, Y = Up, Z = the subject's right. This is the
  frame OpenSim's models stand in (facing +X, Y up) and the same axes as our segment frames, so the
  rotation from ENU to the ground is ``q_OG = q_N^-1`` and a segment in the N-pose has the identity
  orientation in the ground. For a subject facing East (``forward = "+x"``) this is -90 degrees about
  X (ENU North becomes ground -Z), which OpenSense users know as ``sensor_to_opensim_rotations =
  (-pi/2, 0, 0)``; we apply it in the file, so the setup files carry ``0 0 0``.
- **BVH world** (Y up, right-handed, the subject faces +Z as in the CMU database): X = the subject's
  left, Y = Up, Z = forward.
- **Unity world** (Y up, *left-handed*): X = the subject's right, Y = Up, Z = forward. The map from ENU
  coordinates to Unity coordinates is a reflection (determinant -1), so it cannot be a quaternion: a
  rotation ``R`` (ENU) becomes ``M R M^T`` in Unity coordinates (:func:`to_unity`), whose quaternion is
  the one Unity's ``Quaternion`` uses (the same formulas applied to left-handed coordinates).
"""

from __future__ import annotations

import numpy as np

from hmcs_daemon.body.skeleton import forward_vector, npose_quaternion
from hmcs_daemon.fusion import quaternion as Q

UP = np.array([0.0, 0.0, 1.0])


def opensim_from_enu(forward: str | float = "+x") -> np.ndarray:
    """``q_OG`` (4,): rotation taking ENU coordinates to OpenSim ground coordinates."""
    return Q.conjugate(npose_quaternion(forward))


def bvh_from_enu(forward: str | float = "+x") -> np.ndarray:
    """``q_VG`` (4,): rotation taking ENU coordinates to BVH world coordinates (X left, Y up, Z forward)."""
    f = forward_vector(forward)
    left = np.cross(UP, f)
    return Q.from_matrix(np.vstack((left, UP, f)))


def unity_matrix(forward: str | float = "+x") -> np.ndarray:
    """``M`` (3, 3), determinant -1: Unity coordinates (X right, Y up, Z forward) of an ENU vector, ``u = M e``."""
    f = forward_vector(forward)
    right = np.cross(f, UP)
    return np.vstack((right, UP, f))


def to_unity(q_enu, M: np.ndarray) -> np.ndarray:
    """A rotation (..., 4) in ENU as the Unity quaternion (..., 4) ``[w, x, y, z]`` of ``M R M^T``.

    A reflection keeps a rotation's axis (mapped by ``M``) and reverses its sense, so for
    ``q = [cos(a/2), sin(a/2) n]`` the result is ``[cos(a/2), -sin(a/2) M n]`` (the tests check this
    against ``M R M^T`` formed as matrices)."""
    q = np.asarray(q_enu, dtype=float)
    return np.concatenate((q[..., :1], -(q[..., 1:] @ M.T)), axis=-1)


def from_unity(q_unity, M: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_unity`: a Unity rotation (..., 4) ``[w, x, y, z]`` back in ENU."""
    q = np.asarray(q_unity, dtype=float)
    return np.concatenate((q[..., :1], -(q[..., 1:] @ M)), axis=-1)
