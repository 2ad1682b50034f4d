"""Whole-table CSV reading and writing of numeric columns (the I/O of ``hmcs fuse``).

The optional compiled module ``_csv_accel`` (built from ``_csv_accel.c`` like the AHF accelerator)
does both in one pass over the bytes; without it, :func:`parse_table` says so (the caller reads with
the csv module) and :func:`format_table` formats cell by cell in Python. Both give exactly the text
and values Python gives: ``float()`` for every cell, ``format(x, ".9g")``, ``format(x, ".6f")``,
``str(int)`` and ``0``/``1`` for booleans.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

try:
    from hmcs_daemon import _csv_accel  # type: ignore[attr-defined]
except ImportError:  # built without a C compiler
    _csv_accel = None

#: column kinds of :func:`format_table`
KINDS = {
    "g": "float as format(x, '.9g')",
    "v": "float as format(x, '.9g'), NaN as an empty cell",
    "f": "float as format(x, '.6f')",
    "i": "integer as str(x)",
    "b": "boolean as 0 or 1",
}


def compiled() -> bool:
    """Whether the compiled module is built."""
    return _csv_accel is not None


def parse_table(data, ncols: int, used: Sequence[int], line0: int, start: int = 0,
                widths: Sequence[int] | None = None):
    """The numbers of the CSV rows in ``data[start:]`` (the bytes after the header line), fast, or
    ``None``.

    :param data: bytes (or any buffer); read from offset ``start`` on, without a copy.
    :param ncols: fields per row (the header's).
    :param used: indices of the fields to convert (at most 64 fields a row).
    :param line0: the line number of the first line of ``data[start:]``.
    :param widths: how the used fields are grouped into arrays, in order: a width of 1 gives a
        (rows,) array, a width of w > 1 a (rows, w) C-contiguous array of the next w used fields
        (default: one (rows,) array per used field).
    :returns: ``(arrays, first_empty, lines)``: the arrays (an empty cell is NaN), ``first_empty``
        (len(used),) int64 the first row whose cell of that field was empty (-1: none), ``lines``
        (rows,) int64 the source line of each row (blank and ``#`` comment lines skipped); or
        ``None`` when the compiled module is not built or the data is not plain (quotes, control
        bytes, a row with another number of fields, a cell that is not a number in Python's
        ``float()`` syntax): then read it with the csv module, which gives the values or the exact
        error.
    """
    widths = [1] * len(used) if widths is None else [int(w) for w in widths]
    if _csv_accel is None or not used or ncols > 64:
        return None
    if sum(widths) != len(used) or min(widths) < 1:
        raise ValueError(f"widths {widths} must be positive and add up to the {len(used)} used fields")
    rows = _csv_accel.count_lines(data, start) + 1
    arrays = [np.empty(rows) if w == 1 else np.empty((rows, w)) for w in widths]
    columns = tuple(c for a in arrays for c in ((a,) if a.ndim == 1 else (a[:, j] for j in range(a.shape[1]))))
    first_empty = np.empty(len(used), dtype=np.int64)
    lines = np.empty(rows, dtype=np.int64)
    got = _csv_accel.parse(data, start, ncols, tuple(int(i) for i in used), line0, columns, first_empty, lines)
    if not isinstance(got, int):
        return None
    return [a[:got] for a in arrays], first_empty, lines[:got]


def _cell(x, kind: str) -> str:
    if kind == "b":
        return "1" if x else "0"
    if kind == "i":
        return str(int(x))
    if kind == "v" and x != x:
        return ""
    return format(float(x), ".6f" if kind == "f" else ".9g")


def _typed(columns: Sequence[np.ndarray], kinds: str) -> list[np.ndarray]:
    """The columns as 1-D arrays of their kind's type (float64, int64, or bool seen as uint8); a
    column of the right type is used as it is, strided or not."""
    if len(columns) != len(kinds) or not columns:
        raise ValueError(f"need one kind per column, got {len(columns)} columns and kinds {kinds!r}")
    unknown = set(kinds) - set(KINDS)
    if unknown:
        raise ValueError(f"unknown column kind(s) {''.join(sorted(unknown))!r}; choose from {''.join(KINDS)}")
    n = len(columns[0])
    typed = []
    for c, k in zip(columns, kinds):
        dtype = {"b": np.bool_, "i": np.int64}.get(k, np.float64)
        a = np.asarray(c, dtype=dtype)
        if a.shape != (n,):
            raise ValueError(f"every column must be ({n},), got {a.shape}")
        typed.append(a.view(np.uint8) if k == "b" else a)
    return typed


def _format_python(typed: list[np.ndarray], kinds: str) -> bytes:
    cols = [a.tolist() for a in typed]
    return "".join(",".join(_cell(x, k) for x, k in zip(row, kinds)) + "\n" for row in zip(*cols)).encode("ascii")


def format_table(columns: Sequence[np.ndarray], kinds: str) -> bytes:
    """CSV rows (``,`` between cells, ``\\n`` after each row) of equal-length columns.

    :param columns: one (N,) array per column: float64 for kinds ``g``, ``v``, ``f``; integers for
        ``i``; booleans for ``b``.
    :param kinds: one letter of :data:`KINDS` per column.
    """
    if _csv_accel is None:
        return _format_python(_typed(columns, kinds), kinds)
    buffer = bytearray()
    n = format_into(buffer, columns, kinds)
    return bytes(memoryview(buffer)[:n])


def format_into(buffer: bytearray, columns: Sequence[np.ndarray], kinds: str) -> int:
    """:func:`format_table` written at the start of ``buffer`` (grown when too short, never shrunk);
    returns the number of bytes written. Reusing one buffer for block after block of a long table
    spares the allocation (and the page faults) of a new ``bytes`` per block."""
    typed = _typed(columns, kinds)
    if _csv_accel is not None:
        return _csv_accel.format_into(buffer, typed, kinds, len(typed[0]))
    text = _format_python(typed, kinds)
    if len(buffer) < len(text):
        buffer.extend(bytes(len(text) - len(buffer)))
    buffer[:len(text)] = text
    return len(text)
