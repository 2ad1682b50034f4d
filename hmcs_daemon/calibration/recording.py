"""Reading a node's recording into arrays for the calibration fits.

Two inputs: the ``hmcs fuse`` CSV (header ``t,gx,gy,gz,ax,ay,az,mx,my,mz`` in s, rad/s, m/s^2, uT; empty
magnetometer fields where no reading arrived) and dump / raw byte files of one link
(:mod:`drivers.dump`), decoded with a wire-format decoder (:mod:`drivers.formats`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.errors import FormatError
from hmcs_daemon.errors import CalibrationError

@dataclass(frozen=True, slots=True)
class Recording:
    """One node's samples: ``t`` (N,) s, ``gyr`` (N, 3) rad/s, ``acc`` (N, 3) m/s^2, ``mag`` (N, 3) uT with
    NaN rows where none, ``temp`` (N,) C (NaN if unknown), ``rate`` Hz (from the median sample spacing)."""

    path: Path
    t: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    temp: np.ndarray
    rate: float

    def window(self, start: float | None, end: float | None) -> "Recording":
        """Samples with ``start <= t - t[0] < end`` (seconds from the recording's start; None = open)."""
        rel = self.t - self.t[0]
        keep = np.ones(len(rel), dtype=bool)
        if start is not None:
            keep &= rel >= start
        if end is not None:
            keep &= rel < end
        if not keep.any():
            raise CalibrationError(f"{self.path}: no samples between {start} s and {end} s")
        return Recording(self.path, self.t[keep], self.gyr[keep], self.acc[keep], self.mag[keep], self.temp[keep],
                         self.rate)


def _rate(path: Path, t: np.ndarray) -> float:
    if len(t) < 2:
        raise CalibrationError(f"{path}: fewer than 2 samples")
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise CalibrationError(f"{path}: time stamps do not increase")
    return 1.0 / dt


def read_csv(path: Path) -> Recording:
    """The ``hmcs fuse`` CSV format, read by :func:`hmcs_daemon.offline.read_log`; needs the ``t`` column."""
    from hmcs_daemon.offline import read_log

    try:
        log = read_log(path)
    except FormatError as err:
        raise CalibrationError(str(err)) from err
    if log.t is None or np.isnan(log.t).any():
        raise CalibrationError(f"{path}: calibration needs a t column with a time on every row")
    return Recording(path, log.t, log.gyr, log.acc, log.mag, np.full(len(log), math.nan), _rate(path, log.t))


def read_dump(path: Path, wire_format: str | None = None, node_id: int | None = None,
              full_scale=None) -> Recording:
    """A dump or raw byte file of one link, decoded with ``wire_format`` (default: the dump's metadata,
    else "hmcs"); ``node_id`` picks one node when the link carries several; ``full_scale`` (a
    :class:`~hmcs_daemon.calibration.files.FullScale`) is passed to decoders of formats that do not carry
    the chips' ranges themselves (``accel_g``, ``gyro_dps``, ``mag_gain`` options)."""
    import inspect

    from drivers.dump import DumpReader
    from drivers.formats import decoder_class

    try:
        reader = DumpReader(path)
        fmt = wire_format or reader.metadata.get("wire_format") or "hmcs"
        cls = decoder_class(fmt)
        accepted = inspect.signature(cls).parameters
        opts = {} if node_id is None else {"node_id": node_id}
        if full_scale is not None:
            for k in ("accel_g", "gyro_dps", "mag_gain"):
                v = getattr(full_scale, k)
                if k in accepted and v is not None:
                    opts[k] = v
        dec = cls(**opts)
        samples = []
        for t_host, chunk in reader:
            samples.extend(dec.feed(chunk, t_host))
    except (FormatError, ValueError) as err:
        raise CalibrationError(f"{path}: {err}") from err
    if not samples:
        raise CalibrationError(f"{path}: no {fmt} samples decoded")
    ids = {s.node_id for s in samples}
    if len(ids) > 1:
        raise CalibrationError(f"{path}: frames of several nodes ({sorted(ids)}); pick one with --node-id")
    t = np.array([s.t_dev for s in samples])
    gyr = np.array([s.gyr for s in samples])
    acc = np.array([s.acc for s in samples])
    mag = np.array([s.mag if s.mag is not None else (math.nan,) * 3 for s in samples], dtype=float)
    temp = np.array([s.temp for s in samples], dtype=float)
    return Recording(path, t, gyr, acc, mag, temp, _rate(path, t))


def read_recording(path: str | os.PathLike, wire_format: str | None = None, node_id: int | None = None,
                   full_scale=None) -> Recording:
    """A ``.csv`` file as the fuse CSV, anything else as a dump / raw byte file (see :func:`read_dump`)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: recording not found")
    if path.suffix.lower() == ".csv":
        return read_csv(path)
    return read_dump(path, wire_format, node_id, full_scale)
