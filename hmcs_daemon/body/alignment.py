"""Sensor-to-segment alignment from an N-pose (or T-pose), a heading reset, and the alignment file.

Notation: ``q_GS(t)`` sensor to ENU (filter output), ``q_GB(t)`` segment (bone) to ENU, ``q_SB`` the
constant mounting rotation of the segment frame in the sensor frame, ``q_h`` a yaw-only rotation about Up.
At run time ``q_GB(t) = q_h * q_GS(t) * q_SB`` (:meth:`NodeAlignment.apply`).

Calibration (:func:`calibrate_pose`, the recipe of OpenSense's IMUPlacer and Xsens MVN): the subject holds a
known pose for about 2 s; each node's still window of ``q_GS`` is averaged (:func:`mean_quaternion`); the
segment's orientation in that pose ``q_GB_cal`` is known from the body model (:meth:`Skeleton.calibration_pose`,
segment frames X forward, Y up, Z right in the N-pose), so ``q_SB = (q_h * q_GS_cal)^-1 * q_GB_cal``.

Heading: the subject's actual facing direction is taken from one sensor axis declared to point forward in
the pose (like OpenSense's ``base_heading_axis``), projected onto the horizontal; ``q_h`` turns it onto the
chosen ``forward`` world axis. Modes:

- ``"shared"`` (9-axis fusion: all nodes share magnetic North): one ``q_h`` from the ``reference`` node;
  every other node's mounting, including its yaw, is then solved exactly.
- ``"per_node"`` (6-axis fusion: each node's yaw is arbitrary): each node gets its own ``q_h`` from its
  own declared forward axis, assuming every segment faces forward in the pose (as SlimeVR's full reset).
- ``subject_yaw_deg`` given: the subject's facing direction is known (degrees counter-clockwise from East)
  and no sensor axis is needed (all nodes share q_h, as "shared").
"""

from __future__ import annotations

import math
import os
from hmcs_daemon.compat import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from hmcs_daemon.body.skeleton import Skeleton, forward_vector
from hmcs_daemon.calibration.files import dumps_toml, now_iso
from hmcs_daemon.errors import CalibrationError
from hmcs_daemon.fusion import quaternion as Q

SCHEMA_VERSION = 1
SENSOR_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
#: largest spread (degrees from the mean) of a node's orientation during the pose
MAX_POSE_SPREAD_DEG = 3.0
#: a declared forward axis must be at least this far from vertical (degrees) to give a heading
MIN_AXIS_TILT_DEG = 20.0


def mean_quaternion(qs) -> tuple[np.ndarray, float]:
    """Mean of unit quaternions (N, 4) with the sign made consistent, and the largest angle (degrees)
    of any sample from it. Good for small spreads (a held pose)."""
    qs = Q.normalize(np.asarray(qs, dtype=float).reshape(-1, 4))
    if len(qs) == 0:
        raise ValueError("no quaternions to average")
    ref = qs[0]
    signed = np.where((qs @ ref)[:, None] < 0, -qs, qs)
    m = Q.canonical(Q.normalize(signed.mean(axis=0)))
    spread = float(np.degrees(np.max(Q.angle_between(qs, m))))
    return m, spread


def yaw_quaternion(yaw: float) -> np.ndarray:
    """Rotation (4,) by ``yaw`` radians about ENU Up."""
    return Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)


def heading_of_axis(q_gs, axis: str) -> float:
    """Yaw (radians, counter-clockwise from East) of sensor ``axis`` ("+x".."-z") projected horizontally.

    :raises CalibrationError: the axis points within ``MIN_AXIS_TILT_DEG`` of vertical.
    """
    if axis not in SENSOR_AXES:
        raise ValueError(f"sensor axis must be one of {', '.join(SENSOR_AXES)}, got {axis!r}")
    v = Q.rotate(q_gs, np.array(SENSOR_AXES[axis], dtype=float))
    if math.hypot(v[0], v[1]) < math.sin(math.radians(MIN_AXIS_TILT_DEG)):
        raise CalibrationError(
            f"the sensor's {axis} axis points almost vertically in the pose, so it cannot give the heading; "
            "declare a horizontal forward axis for that node")
    return math.atan2(v[1], v[0])


@dataclass(frozen=True, slots=True)
class NodeAlignment:
    """One node's alignment: the segment it drives, ``q_h`` (yaw only) and ``q_SB`` (both (4,))."""

    segment: str
    q_h: np.ndarray
    q_sb: np.ndarray
    spread_deg: float = float("nan")

    def apply(self, q_gs) -> np.ndarray:
        """Segment orientation ``q_GB = q_h * q_GS * q_SB`` for (..., 4) sensor orientations."""
        return Q.multiply(Q.multiply(self.q_h, q_gs), self.q_sb)


@dataclass(frozen=True, slots=True)
class Alignment:
    """All nodes' alignments from one calibration pose (a per-session file)."""

    nodes: dict[str, NodeAlignment]
    pose: str = "npose"
    forward: str | float = "+x"
    heading: str = "shared"
    body: str = ""
    date: str = ""
    extra: dict = field(default_factory=dict)

    def apply(self, node: str, q_gs) -> np.ndarray:
        """``q_GB`` of ``node``'s segment; the identity alignment for an unknown node is not assumed."""
        try:
            return self.nodes[node].apply(q_gs)
        except KeyError:
            raise KeyError(f"no alignment for node {node!r}; aligned nodes: {', '.join(self.nodes)}") from None

    def heading_reset(self, yaw_offset_deg: float) -> "Alignment":
        """A copy with every ``q_h`` turned by a further ``yaw_offset_deg`` about Up (a yaw-only reset)."""
        dq = yaw_quaternion(math.radians(yaw_offset_deg))
        nodes = {n: NodeAlignment(a.segment, Q.multiply(dq, a.q_h), a.q_sb, a.spread_deg) for n, a in self.nodes.items()}
        return Alignment(nodes, self.pose, self.forward, self.heading, self.body, self.date, dict(self.extra))


def calibrate_pose(windows: Mapping[str, np.ndarray], segments: Mapping[str, str], skeleton: Skeleton, *,
                   pose: str = "npose", forward: str | float = "+x", heading: str = "shared",
                   reference: str | None = None, forward_axes: Mapping[str, str] | None = None,
                   subject_yaw_deg: float | None = None, pose_offsets: Mapping[str, np.ndarray] | None = None,
                   max_spread_deg: float = MAX_POSE_SPREAD_DEG) -> Alignment:
    """Solve every node's mounting rotation from a held pose.

    :param windows: node -> (N, 4) sensor orientations ``q_GS`` recorded while the pose was held.
    :param segments: node -> segment name in ``skeleton``.
    :param pose: "npose" or "tpose". :param forward: the world axis ("+x", "-x", "+y", "-y") or yaw (deg)
        the subject should face after the heading reset.
    :param heading: "shared" or "per_node" (module docstring).
    :param reference: the node whose declared forward axis gives the shared heading (default: the first).
    :param forward_axes: node -> the sensor axis ("+x".."-z") pointing forward in the pose (default "+x").
    :param subject_yaw_deg: the subject's actual facing direction, if known (overrides the axis method).
    :param pose_offsets: segment -> orientation (4,) relative to the N-pose, in the segment frame, for a
        calibration pose other than the N-/T-pose (e.g. elbow bent 90 degrees: ``Rz(90)`` for the forearm);
        overrides ``pose`` for the segments it names.
    :raises CalibrationError: a node moved during the pose, an unknown segment, or no usable heading axis.
    """
    if heading not in ("shared", "per_node"):
        raise ValueError(f"heading must be 'shared' or 'per_node', got {heading!r}")
    if not windows:
        raise ValueError("no nodes to align")
    forward_axes = dict(forward_axes or {})
    yaw_target = math.atan2(*forward_vector(forward)[1::-1])
    means: dict[str, tuple[np.ndarray, float]] = {}
    for node, qs in windows.items():
        if node not in segments:
            raise CalibrationError(f"node {node!r} has no segment assigned")
        try:
            skeleton.segment(segments[node])
        except KeyError as err:
            raise CalibrationError(str(err.args[0])) from None
        m, spread = mean_quaternion(qs)
        if spread > max_spread_deg:
            raise CalibrationError(
                f"node {node!r} moved during the {pose} ({spread:.1f} deg from its mean, limit {max_spread_deg}); "
                "hold the pose still and repeat")
        means[node] = (m, spread)

    def node_heading(node: str) -> float:
        axis = forward_axes.get(node, "+x")
        try:
            return heading_of_axis(means[node][0], axis)
        except CalibrationError:
            level = math.sin(math.radians(MIN_AXIS_TILT_DEG))
            horizontal = [a for a, v in SENSOR_AXES.items()
                          if math.hypot(*Q.rotate(means[node][0], np.array(v, dtype=float))[:2]) >= level]
            raise CalibrationError(
                f"node {node!r}: its sensor {axis} axis points almost vertically in the {pose}, so it cannot give "
                f"the heading; name the sensor axis that points forward with --forward-axis {node}=AXIS "
                f"(horizontal in this pose: {', '.join(horizontal) or 'none'}), or give the subject's facing "
                f"direction with --subject-yaw DEG") from None

    shared_qh = None
    if subject_yaw_deg is not None:
        shared_qh = yaw_quaternion(yaw_target - math.radians(subject_yaw_deg))
    elif heading == "shared":
        ref = reference if reference is not None else next(iter(windows))
        if ref not in means:
            raise CalibrationError(f"reference node {ref!r} is not among the recorded nodes")
        shared_qh = yaw_quaternion(yaw_target - node_heading(ref))
    nodes: dict[str, NodeAlignment] = {}
    for node, (m, spread) in means.items():
        q_h = shared_qh if shared_qh is not None else yaw_quaternion(yaw_target - node_heading(node))
        seg = segments[node]
        if pose_offsets is not None and seg in pose_offsets:
            q_gb = Q.multiply(skeleton.calibration_pose(seg, "npose", forward), np.asarray(pose_offsets[seg], float))
        else:
            q_gb = skeleton.calibration_pose(seg, pose, forward)
        q_sb = Q.canonical(Q.normalize(Q.multiply(Q.conjugate(Q.multiply(q_h, m)), q_gb)))
        nodes[node] = NodeAlignment(segments[node], Q.canonical(q_h), q_sb, spread)
    return Alignment(nodes, pose=pose, forward=forward,
                     heading="subject_yaw" if subject_yaw_deg is not None else heading,
                     body=skeleton.name, date=now_iso())


# ---------------------------------------------------------------- file

def save_alignment(al: Alignment, path: str | os.PathLike) -> Path:
    """Write the per-session alignment file (TOML)."""
    path = Path(path)
    d = {"schema_version": SCHEMA_VERSION, "date": al.date or now_iso(), "body": al.body, "pose": al.pose,
         "forward": al.forward, "heading": al.heading, "nodes": {}}
    for n, a in al.nodes.items():
        d["nodes"][n] = {"segment": a.segment, "q_h": a.q_h.tolist(), "q_sb": a.q_sb.tolist(),
                         "spread_deg": a.spread_deg}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dumps_toml(d, header="HMCS sensor-to-segment alignment; q = [w, x, y, z]; "
                                        "q_GB = q_h * q_GS * q_SB"), encoding="utf-8")
    os.replace(tmp, path)
    return path


def load_alignment(path: str | os.PathLike) -> Alignment:
    """Read an alignment file; :class:`CalibrationError` names the file and the key on any problem."""
    path = Path(path)
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise CalibrationError(f"alignment file {path}: cannot read ({err.strerror or err})") from err
    except tomllib.TOMLDecodeError as err:
        raise CalibrationError(f"alignment file {path}: invalid TOML: {err}") from err
    if d.get("schema_version") != SCHEMA_VERSION:
        raise CalibrationError(f"alignment file {path}: schema_version must be {SCHEMA_VERSION}")
    nodes = {}
    for n, a in (d.get("nodes") or {}).items():
        try:
            q_h = Q.normalize(np.array(a["q_h"], dtype=float).reshape(4))
            q_sb = Q.normalize(np.array(a["q_sb"], dtype=float).reshape(4))
            seg = str(a["segment"])
        except (KeyError, ValueError, TypeError) as err:
            raise CalibrationError(f"alignment file {path}: nodes.{n}: invalid or missing {err}") from None
        nodes[n] = NodeAlignment(seg, q_h, q_sb, float(a.get("spread_deg", math.nan)))
    if not nodes:
        raise CalibrationError(f"alignment file {path}: no [nodes.<name>] tables")
    return Alignment(nodes, pose=str(d.get("pose", "npose")), forward=d.get("forward", "+x"),
                     heading=str(d.get("heading", "shared")), body=str(d.get("body", "")), date=str(d.get("date", "")))
