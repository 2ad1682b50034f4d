"""OpenSim OpenSense: the orientations ``.sto`` and the IMU placer / IMU inverse kinematics setup files.

The ``.sto`` (what ``opensim.TimeSeriesTableQuaternion`` reads): a header of ``DataRate=``,
``DataType=Quaternion``, ``version=3``, ``OpenSimVersion=``, ``endheader``; then one tab-separated line
``time <imu> <imu> ...`` and one line per frame, each cell ``w,x,y,z``.

What the cells hold: every node-driven segment's orientation (our alignment already applied), in
OpenSim's ground frame (:mod:`hmcs_daemon.export.frames`: X forward, Y up, Z right), so each column is a
virtual IMU whose axes are its segment's. In the N-pose every cell is the identity, which is the default
pose of OpenSim's models (all coordinates zero: standing, arms hanging, palms facing the thighs); the
IMU placer then finds the identity offset and IMU inverse kinematics reproduces the segments' motion
(the placer is given a one-frame file of that N-pose, so the recording may start in any pose). The
ENU-to-ground rotation is applied in the file, so ``sensor_to_opensim_rotations`` is ``0 0 0`` in both
setup files, and no heading correction is asked of the placer (the data already faces ground +X).

Column names: OpenSense attaches ``<body>_imu`` to the model's body ``<body>``; ours come from the
segment names of the body templates (:data:`OPENSIM_BODIES`, ``_r`` / ``_l`` from the segment's
side), and any node's can be overridden (``imu_names``: node -> column).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import IO, Mapping

import numpy as np

from hmcs_daemon.export.frames import opensim_from_enu
from hmcs_daemon.fusion import quaternion as Q

#: our segment base names (without ``_r`` / ``_l``) -> the body names of OpenSim's full-body models
#: (Rajagopal 2016, gait2392); limbs get ``_r`` / ``_l`` from the segment's side
OPENSIM_BODIES = {
    "pelvis": "pelvis", "chest": "torso", "trunk": "torso", "torso": "torso", "head": "head",
    "shoulder": "scapula", "upper_arm": "humerus", "forearm": "radius", "hand": "hand",
    "thigh": "femur", "shank": "tibia", "foot": "calcn",
}
_CENTRAL = {"pelvis", "torso", "head"}
OPENSIM_VERSION = "4.6"


def base_name(segment: str) -> str:
    """``upper_arm_r`` -> ``upper_arm``."""
    for suffix in ("_r", "_l"):
        if segment.endswith(suffix):
            return segment[: -len(suffix)]
    return segment


def imu_name(segment, node: str = "", overrides: Mapping[str, str] | None = None) -> str:
    """The OpenSense column of ``segment`` (a :class:`hmcs_daemon.body.skeleton.Segment`) driven by ``node``."""
    if overrides and node in overrides:
        return overrides[node]
    body = OPENSIM_BODIES.get(base_name(segment.name))
    if body is None:
        return f"{segment.name}_imu"
    if body not in _CENTRAL and segment.side in ("right", "left"):
        body += "_r" if segment.side == "right" else "_l"
    return f"{body}_imu"


def imu_columns(skeleton, segment_nodes: Mapping[str, str], overrides: Mapping[str, str] | None = None
                ) -> dict[str, str]:
    """Segment -> column for every node-driven segment (``segment_nodes``: segment -> node), in body order.

    :raises ValueError: two segments would share a column.
    """
    cols: dict[str, str] = {}
    for s in skeleton.segments:
        if s.name in segment_nodes:
            cols[s.name] = imu_name(s, segment_nodes[s.name], overrides)
    seen: dict[str, str] = {}
    for seg, col in cols.items():
        if col in seen:
            raise ValueError(f"segments {seen[col]!r} and {seg!r} would both be OpenSense column {col!r}; "
                             f"rename one with imu_names")
        if not col or any(c in col for c in "\t ,"):
            raise ValueError(f"OpenSense column {col!r} (segment {seg!r}) must be non-empty, without tabs, "
                             f"spaces or commas")
        seen[col] = seg
    return cols



class StoWriter:
    """Streams an OpenSense orientations ``.sto`` (module docstring), one row per frame.

    :param path: the file. :param columns: segment -> column name (:func:`imu_columns`).
    :param rate: ``DataRate``, Hz. :param forward: the body's forward axis (fixes the ENU-to-ground rotation).
    """

    def __init__(self, path: str | os.PathLike, columns: Mapping[str, str], rate: float,
                 forward: str | float = "+x") -> None:
        self.path = Path(path)
        self.columns = dict(columns)
        self.q_og = opensim_from_enu(forward)
        self.rows = 0
        self._f: IO[str] | None = open(self.path, "w", encoding="ascii", newline="\n")
        self._f.write(f"DataRate={rate:f}\nDataType=Quaternion\nversion=3\nOpenSimVersion={OPENSIM_VERSION}\n"
                      "endheader\n")
        self._f.write("time\t" + "\t".join(self.columns.values()) + "\n")

    def write(self, t: np.ndarray, segments: Mapping[str, np.ndarray]) -> None:
        """Frames at device times ``t`` (N,) s with ``segments``: segment -> (N, 4) ``q_GB``."""
        if self._f is None:
            raise ValueError(f"{self.path}: the writer is closed")
        t = np.atleast_1d(np.asarray(t, dtype=float))
        # every column at once: (N, columns, 4) in the ground frame; repr() round-trips each float
        q = np.stack([np.asarray(segments[seg], dtype=float).reshape(-1, 4) for seg in self.columns], axis=1)
        q = Q.canonical(Q.multiply(self.q_og, q)).tolist()
        lines = [f"{ti!r}\t" + "\t".join(f"{a!r},{b!r},{c!r},{d!r}" for a, b, c, d in row)
                 for ti, row in zip(t.tolist(), q)]
        if lines:
            try:
                self._f.write("\n".join(lines) + "\n")
            except OSError as err:
                raise OSError(err.errno, err.strerror, str(self.path)) from err  # name the file
        self.rows += len(lines)

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            f, self._f = self._f, None
            try:
                f.close()
            except OSError as err:
                raise OSError(err.errno, err.strerror, str(self.path)) from err  # name the file


def _xml(root_tag: str, fields: list[tuple[str, str]]) -> str:
    doc = ET.Element("OpenSimDocument", Version="40600")
    tool = ET.SubElement(doc, root_tag)
    for tag, text in fields:
        ET.SubElement(tool, tag).text = text
    ET.indent(doc, "\t")
    return '<?xml version="1.0" encoding="UTF-8" ?>\n' + ET.tostring(doc, encoding="unicode") + "\n"


def write_setup_files(sto: str | os.PathLike, model: str | os.PathLike, t_range: tuple[float, float],
                      columns: Mapping[str, str], rate: float, forward: str | float = "+x") -> dict[str, Path]:
    """The IMU placer and IMU inverse kinematics setup files beside ``sto``.

    The placer reads ``model`` and calibrates on ``<stem>_calibration.sto``: one frame with every column
    the identity, which is what our virtual IMUs read with their segments in the N-pose (module
    docstring), so each IMU is placed aligned with its body in the model's default pose whatever pose
    the recording starts in (our own alignment has already put the sensors on their segments). It
    writes ``<stem>_calibrated.osim``; inverse kinematics reads that model and ``sto`` and writes
    ``<stem>_ik.mot`` (degrees). Paths are relative to the folder, which is where ``opensim-cmd
    run-tool`` resolves them from; ``model`` is written as given.

    Also ``<stem>_run_opensense.py``: runs both tools through the opensim Python API from the folder
    (the API resolves the setup's relative paths from the working folder, ``opensim-cmd`` from the setup
    file's).

    :param columns: segment -> column, as in ``sto``. :param rate: its ``DataRate``, Hz.
    :returns: ``{"calibration": path, "placer": path, "ik": path, "script": path}``.
    """
    sto = Path(sto)
    folder, stem = sto.parent, sto.stem.removesuffix("_orientations")
    calibrated = f"{stem}_calibrated.osim"
    placer = folder / f"{stem}_imu_placer.xml"
    ik = folder / f"{stem}_imu_ik.xml"
    calibration = folder / f"{stem}_calibration.sto"
    cal = StoWriter(calibration, columns, rate, forward)
    try:
        npose = Q.conjugate(cal.q_og)[None]  # the N-pose segment frame: the identity in the ground
        cal.write(np.array([t_range[0]]), {seg: npose for seg in columns})
    finally:
        cal.close()
    placer.write_text(_xml("IMUPlacer", [
        ("model_file", str(model)),
        ("sensor_to_opensim_rotations", "0 0 0"),
        ("orientation_file_for_calibration", calibration.name),
        ("output_model_file", calibrated),
    ]), encoding="utf-8")
    ik.write_text(_xml("IMUInverseKinematicsTool", [
        ("results_directory", "."),
        ("model_file", calibrated),
        ("time_range", f"{t_range[0]!r} {t_range[1]!r}"),
        ("output_motion_file", f"{stem}_ik.mot"),
        ("sensor_to_opensim_rotations", "0 0 0"),
        ("orientations_file", sto.name),
    ]), encoding="utf-8")
    script = folder / f"{stem}_run_opensense.py"
    script.write_text(_RUNNER.format(placer=placer.name, ik=ik.name, mot=f"{stem}_ik.mot"), encoding="utf-8")
    return {"calibration": calibration, "placer": placer, "ik": ik, "script": script}


_RUNNER = '''"""IMU placer, then IMU inverse kinematics, from the setup files beside this script (python3 THIS_FILE)."""
import os
import sys

import opensim

os.chdir(os.path.dirname(os.path.abspath(__file__)))
if not opensim.IMUPlacer("{placer}").run(False):
    sys.exit("the IMU placer failed")
if not opensim.IMUInverseKinematicsTool("{ik}").run(False):
    sys.exit("IMU inverse kinematics failed")
print("wrote", os.path.abspath("{mot}"))
'''

