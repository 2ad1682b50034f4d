"""Offline fusion of a CSV log with any registered filter (the library behind ``hmcs fuse``).

Input CSV: a header row naming at least ``gx,gy,gz,ax,ay,az`` and optionally ``t`` and
``mx,my,mz`` (any order; other columns are ignored), then one sample per row: ``t`` seconds, gyroscope
rad/s, accelerometer m/s^2, magnetometer microtesla. Empty ``mx,my,mz`` cells (or NaN) make a 6-axis
row. Blank lines and lines starting with ``#`` are skipped. The file is UTF-8 (a byte-order mark is
skipped); a row with fewer fields than the header, or with non-empty fields beyond it, is an error.

Time steps: with a ``t`` column every step is ``t[i] - t[i-1]`` (the first sample and any row with an
empty ``t`` use the nominal ``1 / rate``); the filter's own policy handles repeated, backward and
gapped timestamps (see :mod:`hmcs_daemon.fusion.common`). ``rate`` is the nominal rate; when it is not
given it is estimated from the median step of ``t``; without a ``t`` column it is required and the
output times are ``i / rate``.

Output CSV: ``t,qw,qx,qy,qz,roll,pitch,yaw`` (quaternion body to ENU, intrinsic Z-Y'-X'' angles in
degrees) followed by the filter's scalar internal values (booleans as 0/1, 3-vectors as
``name_x,name_y,name_z``), one row per input row.

:func:`fuse_file` reads and writes whole columns (:mod:`hmcs_daemon.csv_columns`) and runs the filter's
batch path (``update_batch(..., internals=True)``) in blocks; :func:`fuse` is the per-sample reference
it matches cell for cell.
"""

from __future__ import annotations

import csv
import io
import math
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from drivers.errors import FormatError
from hmcs_daemon import csv_columns
from hmcs_daemon.fusion import create
from hmcs_daemon.fusion import quaternion as quat

REQUIRED = ("gx", "gy", "gz", "ax", "ay", "az")
OPTIONAL = ("t", "mx", "my", "mz")
OUTPUT_HEAD = ("t", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw")

#: progress callback: (rows done, rows total)
Progress = Callable[[int, int], None]
#: rows fused and written per block by :func:`fuse_file` (memory stays bounded)
BLOCK_ROWS = 8192
_BOM = b"\xef\xbb\xbf"


@dataclass
class Log:
    """A sensor log: ``t`` (N,) seconds or None, ``gyr``/``acc``/``mag`` (N, 3) in rad/s, m/s^2, uT
    (``mag`` rows NaN where absent), and ``lines`` (N,) the source line of each row."""

    t: np.ndarray | None
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    lines: np.ndarray

    def __len__(self) -> int:
        return int(self.gyr.shape[0])


def _number(cell: str, path: Path, line: int, column: str, allow_empty: bool) -> float:
    cell = cell.strip()
    if cell == "":
        if allow_empty:
            return math.nan
        raise FormatError(f"{path}:{line}: column {column!r} is empty")
    try:
        return float(cell)
    except ValueError:
        raise FormatError(f"{path}:{line}: column {column!r} is not a number: {cell!r}") from None


def read_log(path: str | Path) -> Log:
    """Read an input CSV (see the module docstring).

    :raises FormatError: not UTF-8, missing header columns or a malformed row; the message names the
        file and the line (or the byte offset).
    :raises OSError: the file cannot be read.
    """
    path = Path(path)
    raw = path.read_bytes()
    skip = len(_BOM) if raw.startswith(_BOM) else 0
    if not raw.isascii():
        try:
            raw[skip:].decode("utf-8")
        except UnicodeDecodeError as err:
            at = skip + err.start
            line = raw.count(b"\n", 0, at) + 1
            raise FormatError(f"{path}:{line}: byte {at}: not UTF-8 text ({err.reason})") from None
    head = _find_header(raw, skip, path)
    if head is None:
        raise FormatError(f"{path}: empty file (expected a header t,gx,gy,gz,ax,ay,az,mx,my,mz)")
    header, line, end = head
    idx = _column_indices(header, path, line)
    used = [i for i in idx if i >= 0]
    has_t, has_mag = idx[0] >= 0, idx[1] >= 0
    # the present fields of OPTIONAL + REQUIRED, each group read straight into its array
    widths = [1] * has_t + [3] * has_mag + [3, 3]
    got = csv_columns.parse_table(raw, len(header), used, line + 1, start=end, widths=widths)
    if got is None:  # not plain: the csv module reads it, or names the exact problem
        return _read_with_csv(raw[skip:].decode("utf-8"), path)
    arrays, first_empty, lines = got
    n = len(lines)
    parts = iter(arrays)
    t = next(parts) if has_t else None
    mag = next(parts) if has_mag else np.full((n, 3), np.nan)
    gyr, acc = next(parts), next(parts)
    # the first bad row, and in it the first problem in the order the csv path checks them
    problems: list[tuple[int, int, str]] = []
    present = [j for j, i in enumerate(idx) if i >= 0]
    for k, j in enumerate(present):
        name = (OPTIONAL + REQUIRED)[j]
        if name not in OPTIONAL and first_empty[k] >= 0:
            problems.append((int(first_empty[k]), j, f"column {name!r} is empty"))
    if has_mag:
        nan = np.isnan(mag)
        mixed = nan.any(axis=1) & ~nan.all(axis=1)
        if mixed.any():
            problems.append((int(np.argmax(mixed)), len(idx), "mx,my,mz must be all given or all empty"))
    if problems:
        row, _, why = min(problems)
        raise FormatError(f"{path}:{lines[row]}: {why}")
    return Log(t=t, gyr=gyr, acc=acc, mag=mag, lines=lines)


def _find_header(raw: bytes, start: int, path: Path) -> tuple[list[str], int, int] | None:
    """The header fields (lower case, stripped), its line number and the offset after its line; None
    if the file holds no header."""
    pos, line = start, 1
    while pos < len(raw):
        nl = raw.find(b"\n", pos)
        stop = len(raw) if nl < 0 else nl
        text = raw[pos:stop].decode("utf-8")
        try:
            rows = list(csv.reader([text]))
        except csv.Error as err:  # a NUL byte, a field over the csv module's limit
            raise FormatError(f"{path}:{line}: {err}") from None
        row = rows[0] if rows else []
        if row and not all(c.strip() == "" for c in row) and not row[0].lstrip().startswith("#"):
            return [c.strip().lower() for c in row], line, (len(raw) if nl < 0 else nl + 1)
        if nl < 0:
            return None
        pos, line = nl + 1, line + 1
    return None


def _column_indices(header: list[str], path: Path, line: int) -> list[int]:
    """The field index of each of OPTIONAL + REQUIRED (-1 when absent); FormatError for a bad header."""
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise FormatError(f"{path}:{line}: header lacks column(s) {', '.join(missing)} "
                          f"(expected t,gx,gy,gz,ax,ay,az,mx,my,mz)")
    has_mag = [c in header for c in ("mx", "my", "mz")]
    if any(has_mag) and not all(has_mag):
        raise FormatError(f"{path}:{line}: header must name all of mx,my,mz or none")
    return [header.index(c) if c in header else -1 for c in OPTIONAL + REQUIRED]


def _log(a: np.ndarray, has_t: bool, lines: np.ndarray) -> Log:
    return Log(t=a[:, 0].copy() if has_t else None, mag=np.ascontiguousarray(a[:, 1:4]),
               gyr=np.ascontiguousarray(a[:, 4:7]), acc=np.ascontiguousarray(a[:, 7:10]),
               lines=np.asarray(lines, dtype=np.int64).copy())


def _read_with_csv(text: str, path: Path) -> Log:
    """:func:`read_log` row by row with the csv module (quoted fields, odd whitespace, errors)."""
    reader = csv.reader(io.StringIO(text, newline=""))
    header: list[str] | None = None
    rows = array("d")  # flat, 10 values a row: a million rows stay at 80 MB
    lines = array("q")
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as err:
            raise FormatError(f"{path}:{reader.line_num}: {err}") from None
        line = reader.line_num
        if not row or all(c.strip() == "" for c in row) or row[0].lstrip().startswith("#"):
            continue
        if header is None:
            header = [c.strip().lower() for c in row]
            idx = _column_indices(header, path, line)
            continue
        if len(row) < len(header) or any(c.strip() for c in row[len(header):]):
            raise FormatError(f"{path}:{line}: expected {len(header)} columns, got {len(row)}")
        values = []
        for name, i in zip(OPTIONAL + REQUIRED, idx):
            if i < 0:
                values.append(math.nan)
            else:
                values.append(_number(row[i], path, line, name, allow_empty=name in OPTIONAL))
        m = values[1:4]
        if any(math.isnan(v) for v in m) and not all(math.isnan(v) for v in m):
            raise FormatError(f"{path}:{line}: mx,my,mz must be all given or all empty")
        rows.extend(values)
        lines.append(line)
    if header is None:
        raise FormatError(f"{path}: empty file (expected a header t,gx,gy,gz,ax,ay,az,mx,my,mz)")
    a = np.frombuffer(rows, dtype=float).reshape(-1, len(OPTIONAL) + len(REQUIRED))
    return _log(a, "t" in header, np.frombuffer(lines, dtype=np.int64))


def nominal_rate(log: Log, rate: float | None) -> float:
    """The nominal sample rate, Hz: ``rate`` if given, else from the median step of ``t``.

    :raises ValueError: no usable rate.
    """
    if rate is not None:
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate must be a positive number of Hz, got {rate!r}")
        return float(rate)
    if log.t is not None:
        d = np.diff(log.t)
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:
            return float(1.0 / np.median(d))
    raise ValueError("no sample rate: give rate (--rate HZ) or a t column with increasing times")


def time_steps(log: Log) -> np.ndarray | None:
    """Per-row ``dt`` (N,) in seconds from ``t`` (NaN = nominal for the filter), or None without ``t``."""
    if log.t is None:
        return None
    dt = np.full(len(log), np.nan)
    if len(log) > 1:
        dt[1:] = np.diff(log.t)
    return dt


def _columns(internals: dict[str, Any]) -> list[tuple[str, str, int]]:
    """Output columns for the internal values: (column name, key, index or -1)."""
    cols = []
    for key, v in internals.items():
        if isinstance(v, (bool, np.bool_, int, float, np.integer, np.floating)):
            cols.append((key, key, -1))
        elif isinstance(v, np.ndarray) and v.shape == (3,):
            cols.extend((f"{key}_{ax}", key, i) for i, ax in enumerate("xyz"))
    return cols


def _cell(v: Any, i: int) -> str:
    if v is None:
        return ""
    if i >= 0:
        v = v[i]
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{float(v):.9g}"


def fuse(log: Log, filter_name: str = "ahf", rate: float | None = None, params: dict[str, Any] | None = None,
         progress: Progress | None = None, chunk: int = 4096) -> Iterator[list[str]]:
    """Run filter ``filter_name`` over ``log``; yields the output header, then one row (strings) per sample.

    :param rate: nominal rate, Hz (see :func:`nominal_rate`).
    :param params: filter parameters (``ValueError`` naming a bad one).
    :param progress: called now and then with (rows done, rows total).
    :param chunk: rows fused between two conversions to Euler angles (memory stays bounded).
    """
    fs = nominal_rate(log, rate)
    f = create(filter_name, sample_rate=fs, **(params or {}))
    n = len(log)
    dt = time_steps(log)
    t_out = log.t if log.t is not None else np.arange(n) / fs
    cols: list[tuple[str, str, int]] | None = None
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        qs = np.empty((stop - start, 4))
        cells: list[list[str]] = []
        for i in range(start, stop):
            m = log.mag[i]
            d = None if dt is None or math.isnan(dt[i]) else float(dt[i])
            qs[i - start] = f.update(log.gyr[i], log.acc[i], None if math.isnan(m[0]) else m, d)
            it = f.internals
            if cols is None:
                cols = _columns(it)
                yield list(OUTPUT_HEAD) + [c for c, _, _ in cols]
            cells.append([_cell(it.get(key), j) for _, key, j in cols])
        eul = quat.to_euler_deg(qs)
        for k in range(stop - start):
            yield ([_cell(t_out[start + k], -1)] + [f"{x:.9g}" for x in qs[k]]
                   + [f"{x:.6f}" for x in eul[k]] + cells[k])
        if progress is not None:
            progress(stop, n)
    if cols is None:  # no rows: the header of the fixed columns only
        yield list(OUTPUT_HEAD)


def _output_columns(values: dict[str, np.ndarray]) -> list[tuple[str, str, int, str]]:
    """(column name, key, index or -1, kind for :func:`csv_columns.format_table`) of the internal
    values, chosen from the first sample as :func:`_columns` does (a 3-vector None there: no columns)."""
    cols = []
    for key, v in values.items():
        if v.ndim == 1:
            kind = "b" if v.dtype == bool else "i" if np.issubdtype(v.dtype, np.integer) else "g"
            cols.append((key, key, -1, kind))
        elif v.ndim == 2 and v.shape[1] == 3 and not np.all(np.isnan(v[0])):
            cols.extend((f"{key}_{ax}", key, i, "v") for i, ax in enumerate("xyz"))
    return cols


def fuse_file(src: str | Path, dst: str | Path, filter_name: str = "ahf", rate: float | None = None,
              params: dict[str, Any] | None = None, progress: Progress | None = None) -> int:
    """Read ``src``, fuse with ``filter_name`` and write ``dst``; returns the number of rows.

    Runs the filter's batch path over blocks of :data:`BLOCK_ROWS` rows and writes whole columns; the
    output is the same, cell for cell, as :func:`fuse` row by row.

    :raises FormatError: malformed input (file and line named). :raises ValueError: bad rate or
        filter parameters. :raises OSError: files.
    """
    log = read_log(src)
    fs = nominal_rate(log, rate)
    f = create(filter_name, sample_rate=fs, **(params or {}))
    n = len(log)
    dt = time_steps(log)
    t_out = log.t if log.t is not None else np.arange(n) / fs
    text = bytearray()  # one buffer for the text of every block
    with Path(dst).open("wb") as fh:
        if n == 0:
            fh.write((",".join(OUTPUT_HEAD) + "\n").encode("ascii"))
        for start in range(0, n, BLOCK_ROWS):
            stop = min(n, start + BLOCK_ROWS)
            sl = slice(start, stop)
            q, values = f.update_batch(log.gyr[sl], log.acc[sl], log.mag[sl], None if dt is None else dt[sl],
                                       internals=True)
            if start == 0:
                cols = _output_columns(values)
                fh.write((",".join(list(OUTPUT_HEAD) + [c[0] for c in cols]) + "\n").encode("ascii"))
                kinds = "gggggfff" + "".join(c[3] for c in cols)
            eul = quat.to_euler_deg(q)
            arrays = [t_out[sl], q[:, 0], q[:, 1], q[:, 2], q[:, 3], eul[:, 0], eul[:, 1], eul[:, 2]]
            arrays += [values[key] if i < 0 else values[key][:, i] for _, key, i, _ in cols]
            size = csv_columns.format_into(text, arrays, kinds)
            with memoryview(text)[:size] as view:
                fh.write(view)
            if progress is not None:
                progress(stop, n)
    return n
