"""What the daemon's LSL streams share: names and ids, and the mapping between the daemon's clock and
LSL's. Loading ``pylsl``, keeping it on loopback and the samples stream's layout are in
:mod:`drivers.lsl` (the LSL node source uses them too) and re-exported here."""

from __future__ import annotations

import re
import socket

from drivers.lsl import (ANGLES_TYPE, INSTALL_HINT, LOOPBACK_CONFIG, ORIENTATION_CHANNELS, ORIENTATION_TYPE,  # noqa: F401
                         SAMPLE_CHANNELS, SAMPLES_TYPE, LslClock, LslUnavailable, import_pylsl,
                         loopback_problems)


def default_host_name() -> str:
    """The machine's name (first label of the host name), as a name of letters, digits, ``-`` and ``_``."""
    return safe_name(socket.gethostname().split(".")[0]) or "host"


def safe_name(text: str) -> str:
    """``text`` with every character other than letters, digits, ``-`` and ``_`` made ``_``."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", text.strip())


def source_id(host: str, subject: str, node: str, stream: str = "") -> str:
    """The stable LSL ``source_id`` ``hmcs:<host>:<subject>:<node>`` (subject empty for a single body),
    with ``:<stream>`` for a node's second stream (``samples``); LabRecorder reconnects by it."""
    sid = f"hmcs:{host}:{subject}:{node}"
    return f"{sid}:{stream}" if stream else sid


def stream_name(host: str, subject: str, node: str, stream: str = "") -> str:
    """The stream's human-readable name: ``<host>/<subject>/<node>`` without empty parts, with
    ``/<stream>`` for a second stream."""
    return "/".join(p for p in (host, subject, node, stream) if p)
