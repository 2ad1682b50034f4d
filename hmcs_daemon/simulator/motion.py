"""Rigid-body motion with exact orientation and angular rate.

An orientation is a chain of elementary rotations ``q(t) = E1 * E2 * ... * En`` where each element is
either a constant quaternion or a rotation about a fixed axis by a smooth angle signal (see
:mod:`hmcs_daemon.simulator.signals`). For such a chain the body angular rate is exact:

    omega_body(t) = sum_i  R_i^-1 (axis_i * angle_i'(t)) R_i,   R_i = E_{i+1} * ... * En

so integrating the noiseless rate reproduces the orientation (up to the integrator's own error).
Positions are arbitrary smooth functions of time; the linear acceleration is their second derivative,
taken by a central difference with a 1 ms step (error far below any accelerometer noise).
Quaternions are ``[w, x, y, z]``, body to ENU earth; angles in radians; time in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence, Union

import numpy as np

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator.signals import Signal

#: one chain element: a constant quaternion (4,) or ``(axis (3,), angle signal)``
Element = Union[np.ndarray, tuple[Sequence[float], Signal]]


class RotationChain:
    """``q(t) = E1 * E2 * ... * En``; see the module docstring."""

    def __init__(self, elements: Sequence[Element]) -> None:
        self._elements: list[tuple[str, object, object]] = []
        for el in elements:
            if isinstance(el, tuple):
                axis, sig = el
                axis = np.asarray(axis, dtype=float)
                n = np.linalg.norm(axis)
                if axis.shape != (3,) or n == 0 or not isinstance(sig, Signal):
                    raise ValueError("a rotating chain element is (unit axis (3,), Signal)")
                self._elements.append(("rot", axis / n, sig))
            else:
                q = np.asarray(el, dtype=float)
                if q.shape != (4,):
                    raise ValueError(f"a constant chain element is a quaternion (4,), got shape {q.shape}")
                self._elements.append(("const", quat.normalize(q), None))

    def then(self, *elements: Element) -> "RotationChain":
        """A new chain: this one followed by more elements (a child segment, a sensor mounting)."""
        return RotationChain([_as_element(e) for e in self._elements] + list(elements))

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Orientation ``(N, 4)`` and body angular rate ``(N, 3)`` rad/s at times ``t`` (N,)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        n = t.shape[0]
        mats = []
        rates = []
        for kind, a, sig in self._elements:
            if kind == "const":
                mats.append(np.broadcast_to(a, (n, 4)))
                rates.append(None)
            else:
                ang, dang, _ = sig(t)
                mats.append(quat.from_axis_angle(a, ang))
                rates.append(a[None, :] * dang[:, None])
        # suffix products R_i = E_{i+1} ... En, built from the right
        q_right = np.broadcast_to(quat.IDENTITY, (n, 4)).copy()
        omega = np.zeros((n, 3))
        for m, r in zip(reversed(mats), reversed(rates)):
            if r is not None:
                omega += quat.rotate_inverse(q_right, r)
            q_right = quat.multiply(m, q_right)
        return quat.normalize(q_right), omega


def _as_element(e: tuple[str, object, object]) -> Element:
    kind, a, sig = e
    return a if kind == "const" else (a, sig)


PositionFn = Callable[[np.ndarray], np.ndarray]


def still_position(t: np.ndarray) -> np.ndarray:
    """A fixed point at the origin, (N, 3) metres."""
    return np.zeros((np.atleast_1d(t).shape[0], 3))


def signal_position(x: Signal | None = None, y: Signal | None = None, z: Signal | None = None) -> PositionFn:
    """A position (metres, ENU) whose coordinates are signals (``None`` means 0)."""

    def pos(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        cols = [np.zeros_like(t) if s is None else s.value(t) for s in (x, y, z)]
        return np.stack(cols, axis=-1)

    return pos


def attached_position(origin: PositionFn, chain: RotationChain, offset_body: Sequence[float]) -> PositionFn:
    """The position of a point fixed at ``offset_body`` (metres, in the chain's frame) on a segment
    whose frame ``chain`` turns about ``origin``."""
    r = np.asarray(offset_body, dtype=float)

    def pos(t: np.ndarray) -> np.ndarray:
        q, _ = chain(t)
        return origin(t) + quat.rotate(q, np.broadcast_to(r, (q.shape[0], 3)))

    return pos


@dataclass
class NodeMotion:
    """The motion of one sensor: its frame's orientation chain and its position.

    ``segment`` (optional) is the chain of the body segment the sensor is strapped to, exposed as
    ground truth for the body model; ``orientation`` is the sensor's own frame.
    """

    orientation: RotationChain
    position: PositionFn = still_position
    segment: RotationChain | None = None
    extra: dict = field(default_factory=dict)

    def acceleration(self, t: np.ndarray, h: float = 1e-3) -> np.ndarray:
        """Linear acceleration of the sensor, ENU, m/s^2, (N, 3) (central second difference)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return (self.position(t + h) - 2.0 * self.position(t) + self.position(t - h)) / (h * h)
