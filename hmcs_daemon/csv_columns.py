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


def parse_table(data: bytes, ncols: int, used: Sequence[int], line0: int):
    """The numbers of the CSV rows in ``data`` (the bytes after the header line), fast, or ``None``.

    :param ncols: fields per row (the header's).
    :param used: indices of the fields to convert, one output column each (at most 64 fields).
    :param line0: the line number of the first line of ``data``.
    :returns: ``(values (rows, len(used)) float64, empty (rows, len(used)) bool, lines (rows,) int64)``
        (blank and ``#`` comment lines skipped; an empty cell is NaN in ``values`` and True in
        ``empty``), or ``None`` when the compiled module is not built or the data is not plain
        (quotes, control bytes, a row with another number of fields, a cell that is not a number in
        Python's ``float()`` syntax): then read it with the csv module, which gives the values or the
        exact error.
    """
    if _csv_accel is None or not used or ncols > 64:
        return None
    rows = data.count(b"\n") + 1
    values = np.empty((rows, len(used)))
    empty = np.empty((rows, len(used)), dtype=np.uint8)
    lines = np.empty(rows, dtype=np.int64)
    got = _csv_accel.parse(data, ncols, tuple(int(i) for i in used), line0, values, empty, lines)
    if not isinstance(got, int):
        return None
    return values[:got], empty[:got].view(bool), lines[:got]


def _cell(x, kind: str) -> str:
    if kind == "b":
        return "1" if x else "0"
    if kind == "i":
        return str(int(x))
    if kind == "v" and x != x:
        return ""
    return format(float(x), ".6f" if kind == "f" else ".9g")


def format_table(columns: Sequence[np.ndarray], kinds: str) -> bytes:
    """CSV rows (``,`` between cells, ``\\n`` after each row) of equal-length columns.

    :param columns: one (N,) array per column: float64 for kinds ``g``, ``v``, ``f``; integers for
        ``i``; booleans for ``b``.
    :param kinds: one letter of :data:`KINDS` per column.
    """
    if len(columns) != len(kinds) or not columns:
        raise ValueError(f"need one kind per column, got {len(columns)} columns and kinds {kinds!r}")
    unknown = set(kinds) - set(KINDS)
    if unknown:
        raise ValueError(f"unknown column kind(s) {''.join(sorted(unknown))!r}; choose from {''.join(KINDS)}")
    n = len(columns[0])
    typed = []
    for c, k in zip(columns, kinds):
        dtype = {"b": np.bool_, "i": np.int64}.get(k, np.float64)
        a = np.ascontiguousarray(c, dtype=dtype)
        if a.shape != (n,):
            raise ValueError(f"every column must be ({n},), got {a.shape}")
        typed.append(a.view(np.uint8) if k == "b" else a)
    if _csv_accel is not None:
        return _csv_accel.format(typed, kinds, n)
    cols = [a.tolist() for a in typed]
    return "".join(",".join(_cell(x, k) for x, k in zip(row, kinds)) + "\n" for row in zip(*cols)).encode("ascii")
