"""The body model: segments in a parent chain, loaded from TOML, and forward kinematics.

Segment frames (ISB-like, one convention for every segment): in the reference N-pose (standing upright,
arms hanging, palms facing the thighs, facing *forward*) every segment frame has X pointing forward
(anterior), Y up (along the limb, pointing proximally) and Z to the subject's right. In ENU world with
the subject facing the world axis ``f`` (horizontal), the N-pose segment frame is
``R = [f, up, f x up]`` (columns): see :func:`npose_quaternion`.

A body file (``config/bodies/*.toml``)::

    name = "arm"
    root_position = [0.0, 0.0, 1.4]   # m, ENU: where the root segment's proximal joint is drawn

    [[segments]]
    name = "upper_arm"
    parent = ""                        # "" = root (its parent frame is the upright trunk facing forward)
    length = 0.30                      # m
    direction = [0.0, -1.0, 0.0]       # bone from proximal joint to distal end, segment frame (default -Y)
    offset = [0.0, 0.0, 0.0]           # optional: proximal joint relative to the parent's *proximal*
                                       # joint, m, parent frame; omitted = attached at the parent's distal end
    joint = "shoulder"                 # angles of this segment relative to its parent: shoulder | elbow |
                                       # generic | none (default generic)
    joint_name = "shoulder"          # name of those angles (default: the segment name)
    side = "right"                     # right | left | center: left joints are mirrored to read like right
    flexion_sign = 1                   # -1 turns the Z angle around (e.g. knee flexion positive)
    tpose_rotation_deg = [-90, 0, 0]   # rotation vector (deg, segment frame) from the N-pose to the T-pose

Segments without a node follow their parent rigidly (their orientation is the parent's).
"""

from __future__ import annotations

import math
import os
from hmcs_daemon.compat import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hmcs_daemon.errors import ConfigError
from hmcs_daemon.fusion import quaternion as Q

JOINT_KINDS = ("shoulder", "elbow", "generic", "none")
SIDES = ("right", "left", "center")
#: world axis names accepted as the subject's forward direction
FORWARD_AXES = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0)}


def forward_vector(forward: str | float) -> np.ndarray:
    """Horizontal unit vector (3,) for a forward axis name ("+x", "-x", "+y", "-y") or a yaw in degrees
    counter-clockwise from East."""
    if isinstance(forward, str):
        if forward not in FORWARD_AXES:
            raise ValueError(f"forward must be one of {', '.join(FORWARD_AXES)} or a yaw in degrees, got {forward!r}")
        return np.array(FORWARD_AXES[forward])
    yaw = math.radians(float(forward))
    return np.array([math.cos(yaw), math.sin(yaw), 0.0])


def npose_quaternion(forward: str | float = "+x") -> np.ndarray:
    """Segment-to-ENU orientation (4,) of every segment in the N-pose when the subject faces ``forward``."""
    f = forward_vector(forward)
    up = np.array([0.0, 0.0, 1.0])
    return Q.from_matrix(np.column_stack((f, up, np.cross(f, up))))


@dataclass(frozen=True, slots=True)
class Segment:
    """One rigid segment; see the module docstring for the meaning of each field."""

    name: str
    parent: str
    length: float
    direction: np.ndarray
    offset: np.ndarray | None = None
    joint: str = "generic"
    joint_name: str = ""
    side: str = "center"
    flexion_sign: float = 1.0
    tpose_rotation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rotation vector, rad

    @property
    def bone(self) -> np.ndarray:
        """Proximal joint to distal end, m, segment frame (3,)."""
        return self.length * self.direction


@dataclass(frozen=True, slots=True)
class Skeleton:
    """Segments in topological order (every parent before its children)."""

    name: str
    segments: tuple[Segment, ...]
    root_position: np.ndarray

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for s in self.segments:
            if s.name in seen:
                raise ValueError(f"segment {s.name!r} appears twice")
            if s.parent and s.parent not in seen:
                raise ValueError(f"segment {s.name!r}: parent {s.parent!r} must be listed before it")
            seen.add(s.name)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.segments]

    def segment(self, name: str) -> Segment:
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(f"no segment {name!r} in body {self.name!r}; segments: {', '.join(self.names)}")

    def calibration_pose(self, name: str, pose: str = "npose", forward: str | float = "+x") -> np.ndarray:
        """Segment-to-ENU orientation (4,) of segment ``name`` in ``pose`` ("npose" or "tpose")."""
        if pose not in ("npose", "tpose"):
            raise ValueError(f"pose must be 'npose' or 'tpose', got {pose!r}")
        q = npose_quaternion(forward)
        if pose == "tpose":
            q = Q.multiply(q, Q.from_rotation_vector(self.segment(name).tpose_rotation))
        return q

    def resolve(self, q_segments: Mapping[str, np.ndarray], forward: str | float = "+x") -> dict[str, np.ndarray]:
        """Orientation (4,) of every segment: given ones as they are, the others their parent's (the root's
        parent is the upright N-pose frame facing ``forward``)."""
        out: dict[str, np.ndarray] = {}
        ref = npose_quaternion(forward)
        for s in self.segments:
            q = q_segments.get(s.name)
            if q is None:
                q = out[s.parent] if s.parent else ref
            out[s.name] = np.asarray(q, dtype=float)
        return out

    def forward_kinematics(self, q_segments: Mapping[str, np.ndarray],
                           forward: str | float = "+x") -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Proximal joint and distal end (both (3,), m, ENU) of every segment.

        :param q_segments: segment name -> segment-to-ENU quaternion (4,) (``q_GB``); missing segments
            follow their parent (see :meth:`resolve`).
        """
        qs = self.resolve(q_segments, forward)
        pts: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for s in self.segments:
            if not s.parent:
                start = self.root_position.copy()
            elif s.offset is None:
                start = pts[s.parent][1]
            else:
                start = pts[s.parent][0] + Q.rotate(qs[s.parent], s.offset)
            pts[s.name] = (start, start + Q.rotate(qs[s.name], s.bone))
        return pts

    def joint_positions(self, q_segments: Mapping[str, np.ndarray], forward: str | float = "+x") -> dict[str, np.ndarray]:
        """Named points (3,) m ENU: ``<segment>`` is its proximal joint, ``<segment>.end`` its distal end."""
        out: dict[str, np.ndarray] = {}
        for name, (a, b) in self.forward_kinematics(q_segments, forward).items():
            out[name] = a
            out[name + ".end"] = b
        return out

    def line_strips(self, q_segments: Mapping[str, np.ndarray], forward: str | float = "+x") -> list[np.ndarray]:
        """Bones as line strips ((k, 3) arrays, m ENU): one per segment, from the point the segment hangs
        from (its parent's proximal joint when it has an offset) through its joint to its end."""
        pts = self.forward_kinematics(q_segments, forward)
        strips = []
        for s in self.segments:
            a, b = pts[s.name]
            if s.parent and s.offset is not None and np.linalg.norm(s.offset) > 0:
                strips.append(np.stack((pts[s.parent][0], a, b)))
            else:
                strips.append(np.stack((a, b)))
        return strips


# ---------------------------------------------------------------- loading

def _num_list(v: Any, n: int, where: str) -> np.ndarray:
    if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                          and math.isfinite(x) for x in v)):
        raise ValueError(f"{where}: expected a list of {n} numbers, got {v!r}")
    return np.array(v, dtype=float)


def skeleton_from_dict(d: Mapping[str, Any], source: str = "<body>") -> Skeleton:
    """Build and validate a :class:`Skeleton`; errors are :class:`ConfigError` naming ``source`` and the key."""

    def fail(key: str, msg: str) -> ConfigError:
        return ConfigError(f"{source}: {key}: {msg}")

    known_top = {"name", "root_position", "segments"}
    for k in d:
        if k not in known_top:
            raise fail(k, f"unknown key (expected {', '.join(sorted(known_top))})")
    name = d.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise fail("name", "must be a string")
    try:
        root = _num_list(d.get("root_position", [0.0, 0.0, 1.0]), 3, "root_position")
    except ValueError as err:
        raise fail("root_position", str(err).split(": ", 1)[1]) from None
    raw = d.get("segments")
    if not isinstance(raw, list) or not raw:
        raise fail("segments", "expected at least one [[segments]] table")
    known = {"name", "parent", "length", "direction", "offset", "joint", "joint_name", "side", "flexion_sign",
             "tpose_rotation_deg"}
    segs: list[Segment] = []
    names: set[str] = set()
    for i, s in enumerate(raw):
        key = f"segments[{i}]"
        if not isinstance(s, dict):
            raise fail(key, "must be a table")
        for k in s:
            if k not in known:
                raise fail(f"{key}.{k}", f"unknown key (expected one of {', '.join(sorted(known))})")
        nm = s.get("name")
        if not isinstance(nm, str) or not nm or any(c in nm for c in "/ ."):
            raise fail(f"{key}.name", f"must be a non-empty name without '/', '.' or spaces, got {nm!r}")
        key = f"segments[{i}] ({nm})"
        if nm in names:
            raise fail(f"{key}.name", "duplicate segment name")
        parent = s.get("parent", "")
        if not isinstance(parent, str):
            raise fail(f"{key}.parent", "must be a string")
        if parent and parent not in names:
            raise fail(f"{key}.parent", f"unknown parent {parent!r} (a parent must be listed before its children)")
        if not parent and segs:
            raise fail(f"{key}.parent", "only the first segment may be the root (parent = \"\")")
        length = s.get("length")
        if not (isinstance(length, (int, float)) and not isinstance(length, bool) and 0 < length < 3):
            raise fail(f"{key}.length", f"must be a number of metres in (0, 3), got {length!r}")
        try:
            direction = _num_list(s.get("direction", [0.0, -1.0, 0.0]), 3, "direction")
            offset = None if "offset" in s and s["offset"] is None else (
                _num_list(s["offset"], 3, "offset") if "offset" in s else None)
            tpose = _num_list(s.get("tpose_rotation_deg", [0.0, 0.0, 0.0]), 3, "tpose_rotation_deg")
        except ValueError as err:
            k, msg = str(err).split(": ", 1)
            raise fail(f"{key}.{k}", msg) from None
        nd = float(np.linalg.norm(direction))
        if nd < 1e-9:
            raise fail(f"{key}.direction", "must not be zero")
        joint = s.get("joint", "generic")
        if joint not in JOINT_KINDS:
            raise fail(f"{key}.joint", f"must be one of {', '.join(JOINT_KINDS)}, got {joint!r}")
        side = s.get("side", "center")
        if side not in SIDES:
            raise fail(f"{key}.side", f"must be one of {', '.join(SIDES)}, got {side!r}")
        sign = s.get("flexion_sign", 1)
        if sign not in (1, -1):
            raise fail(f"{key}.flexion_sign", f"must be 1 or -1, got {sign!r}")
        jname = s.get("joint_name", nm)
        if not isinstance(jname, str) or not jname:
            raise fail(f"{key}.joint_name", "must be a non-empty string")
        segs.append(Segment(name=nm, parent=parent, length=float(length), direction=direction / nd, offset=offset,
                            joint=joint, joint_name=jname, side=side, flexion_sign=float(sign),
                            tpose_rotation=np.radians(tpose)))
        names.add(nm)
    return Skeleton(name=name, segments=tuple(segs), root_position=root)


def load_skeleton(path: str | os.PathLike) -> Skeleton:
    """Read a body TOML file; :class:`ConfigError` names the file and the key on any problem."""
    path = Path(path)
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{path}: cannot read body file ({err.strerror or err})") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML: {err}") from err
    return skeleton_from_dict(d, str(path))


#: body templates shipped with the package (``config/bodies/`` in the source tree holds copies to edit)
TEMPLATE_DIR = Path(__file__).resolve().parent / "templates"


def body_templates() -> list[str]:
    """Names of the shipped body templates ("arm", "full_body")."""
    return sorted(p.stem for p in TEMPLATE_DIR.glob("*.toml"))


def load_body(name_or_path: str | os.PathLike) -> Skeleton:
    """A shipped template by bare name ("arm", "full_body") or a body TOML file by path."""
    s = str(name_or_path)
    if isinstance(name_or_path, str) and s.isidentifier():
        path = TEMPLATE_DIR / f"{s}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown body template {s!r}; templates: {', '.join(body_templates())} "
                              "(or give a path to a body TOML file)")
        return load_skeleton(path)
    return load_skeleton(name_or_path)
