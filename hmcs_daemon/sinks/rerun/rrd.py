"""Checks on a written ``.rrd`` file: complete and readable."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

#: the bytes the SDK writes near the end of a file on a clean disconnect, when it writes a footer
FOOTER_MAGIC = b"RRF2FOOT"


def has_footer(path: str | os.PathLike) -> bool:
    """True when the file ends with the footer that a clean disconnect writes (a file written with
    ``FileSink(write_footer=False)`` never has one)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - 64))
        return FOOTER_MAGIC in f.read()


def verify_rrd(path: str | os.PathLike, *, footer: bool = False) -> str | None:
    """``None`` when ``path`` is a complete ``.rrd`` that reads back; else the reason in a few words.

    Every message of the file is walked (the reader's scan of the message frames, not their payloads:
    about 0.1 s for 80 MB), so a file whose last message was cut short (a disk that filled up, a killed
    process) fails.
    :param footer: the file was written with a footer (``write_footer=True``): a missing one fails too.
        Without a footer, a file that lost exactly its last whole messages cannot be told from a
        complete one; the rows it holds are all intact.
    """
    path = Path(path)
    try:
        if not path.is_file():
            return "not a regular file" if path.exists() else "the file does not exist"
        if path.stat().st_size == 0:
            return "the file is empty (disk full?)"
        if footer and not has_footer(path):
            return "no footer: the file was cut short (disk full, or the process was killed)"
        from rerun.chunk import RrdReader

        with warnings.catch_warnings():
            # the reader warns that a file without a manifest is scanned whole: that scan is the check
            warnings.simplefilter("ignore")
            try:
                stores = RrdReader(str(path)).recordings()
            except Exception as err:
                return f"the file was cut short or damaged (disk full, or the process was killed): {err}"
        if not stores:
            return "it holds no recording"
    except Exception as err:  # an unreadable file, whatever the reader says
        return f"it does not read back ({type(err).__name__}: {err})"
    return None
