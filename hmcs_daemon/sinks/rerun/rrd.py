"""Checks on a written ``.rrd`` file: complete (footer written) and readable."""

from __future__ import annotations

import os
from pathlib import Path

#: the bytes the SDK writes near the end of a file on a clean disconnect
FOOTER_MAGIC = b"RRF2FOOT"


def has_footer(path: str | os.PathLike) -> bool:
    """True when the file ends with the footer that a clean disconnect writes."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - 64))
        return FOOTER_MAGIC in f.read()


def verify_rrd(path: str | os.PathLike) -> str | None:
    """``None`` when ``path`` is a complete ``.rrd`` whose footer and first message read back; else the
    reason in a few words."""
    path = Path(path)
    try:
        if not path.is_file():
            return "not a regular file" if path.exists() else "the file does not exist"
        if path.stat().st_size == 0:
            return "the file is empty (disk full?)"
        if not has_footer(path):
            return "no footer: the file was cut short (disk full, or the process was killed)"
        from rerun.chunk import RrdReader

        if not RrdReader(str(path)).recordings():
            return "it holds no recording"
    except Exception as err:  # an unreadable file, whatever the reader says
        return f"it does not read back ({type(err).__name__}: {err})"
    return None
