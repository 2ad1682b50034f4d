"""The body as a BVH hierarchy, and its motion.

World: Y up, the subject facing +Z, X to the subject's left (:func:`hmcs_daemon.export.frames.bvh_from_enu`),
units metres (as the Rerun view; Blender's importer at scale 1 keeps them).

Hierarchy: one joint per segment, at the segment's proximal joint, named after the segment; the root
segment is the ``ROOT``. The rest pose (every channel zero) is our N-pose: a joint's ``OFFSET`` is
where it sits from its parent's joint in the N-pose (the parent's bone, or the segment's ``offset``),
and a leaf's ``End Site`` is its own bone's end. Channels: ``Zrotation Yrotation Xrotation`` on
every joint (intrinsic Z, then Y, then X, as BVH readers compose them), with ``Xposition Yposition
Zposition`` first on the root: the body's ``root_position``, fixed (we measure no translation).

Rotations: with ``C = q_VG q_N`` (the N-pose segment frame in BVH world), a segment's global BVH
rotation is its rotation since the N-pose, ``G = q_VG q_GB q_N^-1 q_VG^-1``; each joint's channels
hold ``L = G_parent^-1 G`` (the root's: ``G``), so composing the channels down the chain gives back
``q_GB = q_VG^-1 G q_VG q_N``. A segment without a node follows its parent (channels zero).

Frames: one per frame of the body (the pace node's samples) at ``Frame Time = 1 / rate``; a frame
the pace node lost (device time jumping by more than one period) is filled with the previous pose, so
frame ``k`` is always at ``k / rate`` seconds from the first. The frame count is written on close.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO, Mapping

import numpy as np

from hmcs_daemon.body.skeleton import Skeleton, npose_quaternion
from hmcs_daemon.export.frames import bvh_from_enu
from hmcs_daemon.fusion import quaternion as Q

ROTATION_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
#: width the frame count is padded to, so close() can write it in place
_COUNT_WIDTH = 12


def _fmt(v) -> str:
    return " ".join(f"{x + 0.0:.6f}" for x in v)  # + 0.0: no "-0.000000"


def hierarchy(skeleton: Skeleton, forward: str | float = "+x") -> str:
    """The ``HIERARCHY`` section (see the module docstring)."""
    C = Q.multiply(bvh_from_enu(forward), npose_quaternion(forward))
    children: dict[str, list] = {s.name: [] for s in skeleton.segments}
    for s in skeleton.segments:
        if s.parent:
            children[s.parent].append(s)
    lines = ["HIERARCHY"]

    def joint(s, depth: int) -> None:
        ind = "\t" * depth
        if not s.parent:
            lines.append(f"ROOT {s.name}")
            offset = np.zeros(3)
            chans = POSITION_CHANNELS + ROTATION_CHANNELS
        else:
            lines.append(f"{ind}JOINT {s.name}")
            parent = skeleton.segment(s.parent)
            offset = Q.rotate(C, parent.bone if s.offset is None else s.offset)
            chans = ROTATION_CHANNELS
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {_fmt(offset)}")
        lines.append(f"{ind}\tCHANNELS {len(chans)} {' '.join(chans)}")
        kids = children[s.name]
        for c in kids:
            joint(c, depth + 1)
        if not any(c.offset is None for c in kids):  # nothing hangs from the bone's end: draw it
            lines.append(f"{ind}\tEnd Site")
            lines.append(f"{ind}\t{{")
            lines.append(f"{ind}\t\tOFFSET {_fmt(Q.rotate(C, s.bone))}")
            lines.append(f"{ind}\t}}")
        lines.append(f"{ind}}}")

    joint(skeleton.segments[0], 0)
    return "\n".join(lines) + "\n"


def channel_values(skeleton: Skeleton, segments: Mapping[str, np.ndarray], forward: str | float = "+x"
                   ) -> np.ndarray:
    """Motion values (N, channels) in hierarchy order from ``segments``: segment -> (N, 4) ``q_GB``."""
    return _Motion(skeleton, forward).values(segments)


class _Motion:
    """The per-body constants of :func:`channel_values`, computed once per writer."""

    def __init__(self, skeleton: Skeleton, forward: str | float) -> None:
        self.skeleton, self.forward = skeleton, forward
        q_vg = bvh_from_enu(forward)
        self.left = q_vg  # G = q_VG q_GB (q_VG q_N)^-1
        self.right = Q.conjugate(Q.multiply(q_vg, npose_quaternion(forward)))
        self.root = Q.rotate(q_vg, skeleton.root_position)
        self.order = _hierarchy_order(skeleton)

    def values(self, segments: Mapping[str, np.ndarray]) -> np.ndarray:
        seg = {k: np.asarray(v, dtype=float).reshape(-1, 4) for k, v in segments.items()}
        n = len(next(iter(seg.values())))
        order = self.order
        driven = [s.name for s in order if s.name in seg]
        # every segment's global BVH rotation, all at once: row 0 is the world (the identity); a segment
        # without a node takes its parent's row (it follows its parent)
        G = np.empty((len(driven) + 1, n, 4))
        G[0] = (1.0, 0.0, 0.0, 0.0)
        if driven:
            G[1:] = Q.multiply(Q.multiply(self.left, np.stack([seg[k] for k in driven])), self.right)
        row: dict[str, int] = {}
        for s in order:
            row[s.name] = driven.index(s.name) + 1 if s.name in seg else (row[s.parent] if s.parent else 0)
        rows = np.array([row[s.name] for s in order])
        parents = np.array([row[s.parent] if s.parent else 0 for s in order])
        local = Q.multiply(Q.conjugate(G[parents]), G[rows])  # (segments, n, 4)
        local[rows == parents] = (1.0, 0.0, 0.0, 0.0)  # following the parent: exactly no rotation
        euler = Q.to_euler_deg(Q.normalize(local))  # roll, pitch, yaw with R = Rz(yaw) Ry(pitch) Rx(roll)
        rot = np.ascontiguousarray(euler[..., ::-1].transpose(1, 0, 2)).reshape(n, -1)  # Z, Y, X per joint
        return np.concatenate((np.broadcast_to(self.root, (n, 3)), rot), axis=-1)


def _hierarchy_order(skeleton: Skeleton) -> list:
    """Segments depth first, children in body order (the order :func:`hierarchy` writes them)."""
    children: dict[str, list] = {s.name: [] for s in skeleton.segments}
    for s in skeleton.segments:
        if s.parent:
            children[s.parent].append(s)
    out = []

    def visit(s) -> None:
        out.append(s)
        for c in children[s.name]:
            visit(c)

    visit(skeleton.segments[0])
    return out



class BvhWriter:
    """Streams a BVH file (module docstring); the frame count is filled in on :meth:`close`.

    :param path: the file. :param skeleton: the body. :param rate: frames per second.
    :param forward: the body's forward axis.
    """

    def __init__(self, path: str | os.PathLike, skeleton: Skeleton, rate: float, forward: str | float = "+x") -> None:
        if not rate > 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate!r}")
        self.path = Path(path)
        self.skeleton = skeleton
        self.rate = float(rate)
        self.forward = forward
        self.frames = 0
        self._motion = _Motion(skeleton, forward)
        self._t0: float | None = None
        self._last: str | None = None
        self._f: IO[str] | None = open(self.path, "w", encoding="ascii", newline="\n")
        self._f.write(hierarchy(skeleton, forward))
        self._f.write("MOTION\nFrames: ")
        self._count_at = self._f.tell()
        self._f.write(" " * _COUNT_WIDTH + f"\nFrame Time: {1.0 / self.rate:.8f}\n")

    def write(self, t: np.ndarray, segments: Mapping[str, np.ndarray]) -> None:
        """Frames at device times ``t`` (N,) s with ``segments``: segment -> (N, 4) ``q_GB``."""
        if self._f is None:
            raise ValueError(f"{self.path}: the writer is closed")
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if len(t) == 0:
            return
        values = self._motion.values(segments)
        if self._t0 is None:
            self._t0 = float(t[0])
        index = np.rint((t - self._t0) * self.rate).astype(np.int64)
        out = []
        for k, row in zip(index.tolist(), values):
            if k < self.frames:
                continue  # not later than the last frame written
            line = _fmt(row.tolist())
            if self._last is not None:
                out.extend([self._last] * (k - self.frames))  # frames the pace node lost: hold the pose
                self.frames = k
            out.append(line)
            self.frames += 1
            self._last = line
        if out:
            try:
                self._f.write("\n".join(out) + "\n")
            except OSError as err:
                raise OSError(err.errno, err.strerror, str(self.path)) from err  # name the file

    def close(self) -> None:
        if self._f is None:
            return
        f, self._f = self._f, None
        try:
            try:
                f.seek(self._count_at)
                f.write(str(self.frames).ljust(_COUNT_WIDTH))
            finally:
                f.close()
        except OSError as err:
            raise OSError(err.errno, err.strerror, str(self.path)) from err  # name the file
