"""The per-node sensor calibration file (TOML, or JSON when the name ends in ``.json``).

One small readable file per node, named by the node's config. Every value is in SI units (gyro rad/s,
accel m/s^2, mag microtesla) and is valid only for the full-scale settings it was made with, which the
file records; :func:`load_calibration` refuses a file whose settings differ from the node's. Sections
``gyro``, ``accel`` and ``mag`` are each optional (a node may be only partly calibrated). Example::

    schema_version = 1
    node = "upper_arm"
    date = "2026-12-13T11:40:00Z"

    [chips]
    mpu = "MPU6050"
    mpu_who_am_i = 104
    mag = "HMC5883L"

    [full_scale]
    gyro_dps = 2000
    accel_g = 16
    mag_gain = 1            # HMC5883L GN code 0..7 (1 = 1090 LSB/gauss)

    [units]
    gyro = "rad/s"
    accel = "m/s^2"
    mag = "uT"

    [gyro]
    bias = [0.0123, -0.0045, 0.0021]
    temperature_c = 27.5
    n_samples = 500

    [accel]
    model = "per-axis"      # or "full"
    offset = [0.12, -0.05, 0.31]
    matrix = [[0.998, 0.0, 0.0], [0.0, 1.002, 0.0], [0.0, 0.0, 0.995]]
    rms_residual = 0.004    # m/s^2

    [mag]
    hard_iron = [12.0, -30.0, 5.0]
    soft_iron = [[0.91, -0.05, 0.03], [-0.05, 1.09, -0.02], [0.03, -0.02, 0.96]]
    field_norm = 47.4       # uT
    rms_residual = 0.0064   # fraction of field_norm
    coverage = 1.0          # fraction of the sphere of directions
    n_samples = 600

The model applied is ``gyr_c = gyr - bias``, ``acc_c = matrix @ (acc - offset)``,
``mag_c = soft_iron @ (mag - hard_iron)`` (see :mod:`hmcs_daemon.calibration.apply`).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from hmcs_daemon.compat import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.chips.hmc5883l import GAIN_LSB_PER_GAUSS
from drivers.chips.mpu6050 import ACCEL_RANGE_G, GYRO_RANGE_DPS
from hmcs_daemon.errors import CalibrationError

SCHEMA_VERSION = 1
UNITS = {"gyro": "rad/s", "accel": "m/s^2", "mag": "uT"}


@dataclass(frozen=True, slots=True)
class FullScale:
    """Full-scale settings of a node: gyro range deg/s (250/500/1000/2000), accel range g (2/4/8/16),
    HMC5883L gain code GN (0..7) or None for a node without a magnetometer."""

    gyro_dps: int
    accel_g: int
    mag_gain: int | None = None

    def __post_init__(self) -> None:
        if self.gyro_dps not in GYRO_RANGE_DPS.values():
            raise ValueError(f"gyro_dps must be one of {sorted(GYRO_RANGE_DPS.values())}, got {self.gyro_dps!r}")
        if self.accel_g not in ACCEL_RANGE_G.values():
            raise ValueError(f"accel_g must be one of {sorted(ACCEL_RANGE_G.values())}, got {self.accel_g!r}")
        if self.mag_gain is not None and self.mag_gain not in GAIN_LSB_PER_GAUSS:
            raise ValueError(f"mag_gain must be an HMC5883L GN code 0..7 or None, got {self.mag_gain!r}")

    def describe(self) -> str:
        mag = "none" if self.mag_gain is None else str(self.mag_gain)
        return f"gyro {self.gyro_dps} dps, accel {self.accel_g} g, mag gain {mag}"


@dataclass(frozen=True, slots=True)
class GyroCal:
    bias: np.ndarray  # (3,) rad/s
    temperature_c: float = float("nan")
    n_samples: int = 0


@dataclass(frozen=True, slots=True)
class AccelCal:
    offset: np.ndarray  # (3,) m/s^2
    matrix: np.ndarray  # (3, 3)
    model: str = "per-axis"
    rms_residual: float = float("nan")  # m/s^2


@dataclass(frozen=True, slots=True)
class MagCal:
    hard_iron: np.ndarray  # (3,) uT
    soft_iron: np.ndarray  # (3, 3)
    field_norm: float  # uT
    rms_residual: float = float("nan")  # fraction of field_norm
    coverage: float = float("nan")  # 0..1
    n_samples: int = 0


@dataclass(frozen=True, slots=True)
class CalibrationFile:
    """The contents of one node's calibration file."""

    node: str
    full_scale: FullScale
    gyro: GyroCal | None = None
    accel: AccelCal | None = None
    mag: MagCal | None = None
    date: str = ""
    chips: dict[str, Any] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION

    def merged(self, other: "CalibrationFile") -> "CalibrationFile":
        """This file with every section present in ``other`` replaced by ``other``'s (same settings only)."""
        if other.full_scale != self.full_scale:
            raise CalibrationError(
                f"cannot merge calibrations made with different full-scale settings: "
                f"{self.full_scale.describe()} vs {other.full_scale.describe()}")
        return replace(self, gyro=other.gyro or self.gyro, accel=other.accel or self.accel,
                       mag=other.mag or self.mag, date=other.date or self.date,
                       chips={**self.chips, **other.chips})


def now_iso() -> str:
    """UTC time now, ISO 8601 with a Z, seconds resolution."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# ---------------------------------------------------------------- to and from plain dicts

def _vec(v, n: int, where: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{where} must be {n} finite numbers")
    return a


def _mat(v, where: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"{where} must be a 3x3 array of finite numbers")
    return a


def to_dict(cal: CalibrationFile) -> dict[str, Any]:
    """Plain dict (lists and numbers) in file layout."""
    d: dict[str, Any] = {"schema_version": cal.schema_version, "node": cal.node, "date": cal.date or now_iso()}
    if cal.chips:
        d["chips"] = dict(cal.chips)
    fs: dict[str, Any] = {"gyro_dps": cal.full_scale.gyro_dps, "accel_g": cal.full_scale.accel_g}
    if cal.full_scale.mag_gain is not None:
        fs["mag_gain"] = cal.full_scale.mag_gain
    d["full_scale"] = fs
    d["units"] = dict(UNITS)
    if cal.gyro is not None:
        d["gyro"] = {"bias": cal.gyro.bias.tolist(), "temperature_c": cal.gyro.temperature_c,
                     "n_samples": cal.gyro.n_samples}
    if cal.accel is not None:
        d["accel"] = {"model": cal.accel.model, "offset": cal.accel.offset.tolist(),
                      "matrix": cal.accel.matrix.tolist(), "rms_residual": cal.accel.rms_residual}
    if cal.mag is not None:
        d["mag"] = {"hard_iron": cal.mag.hard_iron.tolist(), "soft_iron": cal.mag.soft_iron.tolist(),
                    "field_norm": cal.mag.field_norm, "rms_residual": cal.mag.rms_residual,
                    "coverage": cal.mag.coverage, "n_samples": cal.mag.n_samples}
    return d


def from_dict(d: dict[str, Any]) -> CalibrationFile:
    """Inverse of :func:`to_dict`; raises ``ValueError`` naming the bad key."""
    if d.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"schema_version must be {SCHEMA_VERSION}, got {d.get('schema_version')!r}")
    units = d.get("units", UNITS)
    for k, v in units.items():
        if k in UNITS and v != UNITS[k]:
            raise ValueError(f"units.{k} must be {UNITS[k]!r}, got {v!r}")
    fs = d.get("full_scale")
    if not isinstance(fs, dict):
        raise ValueError("full_scale: missing table")
    try:
        full_scale = FullScale(int(fs["gyro_dps"]), int(fs["accel_g"]),
                               None if fs.get("mag_gain") is None else int(fs["mag_gain"]))
    except KeyError as err:
        raise ValueError(f"full_scale.{err.args[0]}: missing") from None
    except ValueError as err:
        raise ValueError(f"full_scale: {err}") from None
    gyro = accel = mag = None
    if "gyro" in d:
        g = d["gyro"]
        gyro = GyroCal(_vec(g.get("bias"), 3, "gyro.bias"), float(g.get("temperature_c", math.nan)),
                       int(g.get("n_samples", 0)))
    if "accel" in d:
        a = d["accel"]
        model = a.get("model", "per-axis")
        if model not in ("per-axis", "full"):
            raise ValueError(f"accel.model must be 'per-axis' or 'full', got {model!r}")
        accel = AccelCal(_vec(a.get("offset"), 3, "accel.offset"), _mat(a.get("matrix"), "accel.matrix"), model,
                         float(a.get("rms_residual", math.nan)))
    if "mag" in d:
        m = d["mag"]
        norm = float(m.get("field_norm", math.nan))
        if not norm > 0:
            raise ValueError("mag.field_norm must be a positive number of uT")
        mag = MagCal(_vec(m.get("hard_iron"), 3, "mag.hard_iron"), _mat(m.get("soft_iron"), "mag.soft_iron"), norm,
                     float(m.get("rms_residual", math.nan)), float(m.get("coverage", math.nan)),
                     int(m.get("n_samples", 0)))
    node = d.get("node")
    if not isinstance(node, str) or not node:
        raise ValueError("node: must be a non-empty string")
    return CalibrationFile(node=node, full_scale=full_scale, gyro=gyro, accel=accel, mag=mag,
                           date=str(d.get("date", "")), chips=dict(d.get("chips", {})))


# ---------------------------------------------------------------- a minimal TOML writer

def _toml_string(s: str) -> str:
    """A TOML basic string: quote, backslash and control characters (except tab) escaped."""
    out = []
    for c in s:
        if c in '"\\':
            out.append("\\" + c)
        elif (ord(c) < 0x20 and c != "\t") or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04X}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr round-trips exactly
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    # bare keys are ASCII letters, digits, "_" and "-" only; anything else is a quoted key
    return k if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else _toml_string(k)


def dumps_toml(d: dict[str, Any], header: str = "") -> str:
    """TOML text of a dict of scalars, lists and nested tables (dicts)."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []

    def table(t: dict[str, Any], prefix: str) -> None:
        if prefix and (not t or any(not isinstance(v, dict) for v in t.values())):
            lines.append("")
            lines.append(f"[{prefix}]")
        for k, v in t.items():
            if not isinstance(v, dict):
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in t.items():
            if isinstance(v, dict):
                table(v, f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k))

    table(d, "")
    return "\n".join(lines) + "\n"


def save_calibration(cal: CalibrationFile, path: str | os.PathLike) -> Path:
    """Write ``cal`` to ``path`` (TOML, or JSON for ``.json``) atomically; returns the path."""
    path = Path(path)
    d = to_dict(cal)
    if path.suffix.lower() == ".json":
        text = json.dumps(d, indent=2) + "\n"
    else:
        text = dumps_toml(d, header=f"HMCS sensor calibration of node {cal.node!r} (SI units; see docs/calibration.md)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    return path


def load_calibration(path: str | os.PathLike, full_scale: FullScale | None = None,
                     node: str | None = None) -> CalibrationFile:
    """Read a calibration file.

    :param full_scale: the node's configured settings; when given and different from the file's, the
        file is refused (calibrations do not carry over between ranges).
    :param node: when given and different from the file's ``node``, the file is refused.
    :raises CalibrationError: missing, unreadable or invalid file, or settings that do not match; the
        message names the file (and both settings).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise CalibrationError(f"calibration file {path}: cannot read ({err.strerror or err})") from err
    try:
        if path.suffix.lower() == ".json":
            d = json.loads(raw.decode("utf-8"))
        else:
            d = tomllib.loads(raw.decode("utf-8"))
        cal = from_dict(d)
    except (ValueError, UnicodeDecodeError, TypeError, AttributeError) as err:
        raise CalibrationError(f"calibration file {path}: {err}") from err
    if full_scale is not None and cal.full_scale != full_scale:
        raise CalibrationError(
            f"calibration file {path} was made with full-scale settings ({cal.full_scale.describe()}) "
            f"that differ from the node's ({full_scale.describe()}); recalibrate at the node's settings "
            "or change the node's full-scale settings back")
    if node is not None and cal.node != node:
        raise CalibrationError(f"calibration file {path} is for node {cal.node!r}, not {node!r}")
    return cal
