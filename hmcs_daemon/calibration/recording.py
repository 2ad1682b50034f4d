"""Reading a node's recording into arrays for the calibration fits.

Two inputs: the ``hmcs fuse`` CSV (header ``t,gx,gy,gz,ax,ay,az,mx,my,mz`` in s, rad/s, m/s^2, uT; empty
magnetometer fields where no reading arrived) and dump / raw byte files of one link
(:mod:`drivers.dump`), decoded with a wire-format decoder (:mod:`drivers.formats`).
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.errors import FormatError
from hmcs_daemon.errors import CalibrationError

CSV_COLUMNS = ("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz")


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
    """The ``hmcs fuse`` CSV format (extra columns are ignored; ``temp`` is read when present)."""
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise CalibrationError(f"{path}: empty file") from None
        missing = [c for c in CSV_COLUMNS[:7] if c not in header]
        if missing:
            raise CalibrationError(f"{path}: CSV header lacks {', '.join(missing)} "
                                   f"(expected {','.join(CSV_COLUMNS)})")
        cols = [header.index(c) if c in header else -1 for c in (*CSV_COLUMNS, "temp")]
        rows = []
        for lineno, row in enumerate(reader, start=2):
            if not row or row[0].startswith("#"):
                continue
            try:
                rows.append([float(row[c]) if c >= 0 and c < len(row) and row[c].strip() else math.nan
                             for c in cols])
            except ValueError:
                raise CalibrationError(f"{path}: line {lineno}: not a number in {row!r}") from None
    a = np.array(rows, dtype=float).reshape(-1, 11)
    if np.isnan(a[:, :7]).any():
        bad = int(np.argmax(np.isnan(a[:, :7]).any(axis=1)))
        raise CalibrationError(f"{path}: data row {bad + 1} lacks time, gyro or accel values")
    return Recording(path, a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7:10], a[:, 10], _rate(path, a[:, 0]))


def read_dump(path: Path, wire_format: str | None = None, node_id: int | None = None) -> Recording:
    """A dump or raw byte file of one link, decoded with ``wire_format`` (default: the dump's metadata,
    else "hmcs"); ``node_id`` picks one node when the link carries several."""
    from drivers.dump import DumpReader
    from drivers.formats import create_decoder

    try:
        reader = DumpReader(path)
        fmt = wire_format or reader.metadata.get("wire_format") or "hmcs"
        dec = create_decoder(fmt, **({"node_id": node_id} if node_id is not None else {}))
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


def read_recording(path: str | os.PathLike, wire_format: str | None = None, node_id: int | None = None) -> Recording:
    """A ``.csv`` file as the fuse CSV, anything else as a dump / raw byte file."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: recording not found")
    if path.suffix.lower() == ".csv":
        return read_csv(path)
    return read_dump(path, wire_format, node_id)
