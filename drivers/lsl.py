"""Lab Streaming Layer facts shared by the LSL node source (``drivers.transports.lsl``) and the LSL
output (``hmcs_daemon.sinks.lsl_sink``): loading ``pylsl`` and the samples stream's channel layout.

``pylsl`` is optional (``pip install "hmcs[lsl]"``); :func:`import_pylsl` is the one place it is
imported, so a missing package gives one clear message.

Keeping LSL on one machine: liblsl announces outlets and resolves streams by multicast and broadcast
on every interface unless a configuration file named by the environment variable ``LSLAPICFG`` (read
when liblsl first starts) says otherwise. :data:`LOOPBACK_CONFIG` is such a file's text; with it every
discovery packet goes to 127.0.0.1 only. Setting ``HMCS_LSL_REQUIRE_LOOPBACK=1`` makes
:func:`import_pylsl` refuse to load liblsl unless ``LSLAPICFG`` names a file holding all of it (the
test suite sets both for every process it starts).
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

#: liblsl configuration that keeps discovery on the loopback interface
LOOPBACK_CONFIG = """\
[ports]
IPv6 = disable

[multicast]
ResolveScope = machine
AddressesOverride = {127.0.0.1}
ListenAddress = 127.0.0.1

[lab]
KnownPeers = {127.0.0.1}
"""

#: (section, key, value) lines a loopback-only configuration must hold
_LOOPBACK_KEYS = (("ports", "IPv6", "disable"), ("multicast", "ResolveScope", "machine"),
                  ("multicast", "AddressesOverride", "{127.0.0.1}"), ("multicast", "ListenAddress", "127.0.0.1"),
                  ("lab", "KnownPeers", "{127.0.0.1}"))

INSTALL_HINT = 'the LSL output and input need pylsl: pip install "hmcs[lsl]" (its wheel bundles liblsl)'

#: channels of a node's samples stream (``cf_double64``): calibrated SI values, then a 0/1 flag for a
#: fresh magnetometer reading (its channels are NaN otherwise), the device time and the sequence counter
SAMPLE_CHANNELS = (("gx", "rad/s"), ("gy", "rad/s"), ("gz", "rad/s"),
                   ("ax", "m/s^2"), ("ay", "m/s^2"), ("az", "m/s^2"),
                   ("mx", "uT"), ("my", "uT"), ("mz", "uT"),
                   ("mag_fresh", "bool"), ("t_dev", "s"), ("seq", "count"))
ORIENTATION_CHANNELS = ("qw", "qx", "qy", "qz")
SAMPLES_TYPE = "IMU"
ORIENTATION_TYPE = "MoCap"
ANGLES_TYPE = "JointAngles"


class LslUnavailable(ValueError):
    """``pylsl`` (or its liblsl) cannot be loaded; the message says how to get it. A ``ValueError``:
    asking for LSL without it is a usage error (exit 2)."""


def loopback_problems(path: str | os.PathLike | None) -> list[str]:
    """What keeps the liblsl configuration at ``path`` from being loopback-only (``[]``: nothing)."""
    if not path:
        return ["LSLAPICFG is not set"]
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        return [f"LSLAPICFG={path}: cannot read it ({err.strerror or err})"]
    section, found = "", set()
    for line in text.splitlines():
        line = line.split(";")[0].strip()
        m = re.match(r"^\[(\w+)\]$", line)
        if m:
            section = m.group(1)
        elif "=" in line:
            k, _, v = line.partition("=")
            found.add((section, k.strip(), v.strip()))
    return [f"LSLAPICFG={path}: missing [{s}] {k} = {v}" for s, k, v in _LOOPBACK_KEYS if (s, k, v) not in found]


def import_pylsl():
    """The ``pylsl`` module; raises :class:`LslUnavailable` with the install hint when it is missing,
    and ``RuntimeError`` when ``HMCS_LSL_REQUIRE_LOOPBACK`` is set without a loopback-only ``LSLAPICFG``."""
    if os.environ.get("HMCS_LSL_REQUIRE_LOOPBACK"):
        problems = loopback_problems(os.environ.get("LSLAPICFG"))
        if problems:
            raise RuntimeError("refusing to open LSL streams: HMCS_LSL_REQUIRE_LOOPBACK is set and "
                               + "; ".join(problems))
    try:
        import pylsl
    except ImportError as err:
        raise LslUnavailable(f"{INSTALL_HINT} ({err})") from None
    except RuntimeError as err:  # pylsl raises this when it cannot find liblsl
        raise LslUnavailable(f"{INSTALL_HINT}; liblsl did not load: {err}") from None
    return pylsl


class LslClock:
    """Maps the daemon's host clock (``time.monotonic()``) onto LSL's ``local_clock()``.

    Both count seconds of the same steady clock on Linux, but from different origins on other systems,
    so the offset is measured: the smallest bracket of a few paired reads (the tightest pair wins).
    """

    def __init__(self, local_clock, reads: int = 16) -> None:
        best = (float("inf"), 0.0)
        for _ in range(reads):
            a = time.monotonic()
            lsl = local_clock()
            b = time.monotonic()
            if b - a < best[0]:
                best = (b - a, lsl - (a + b) / 2)
        self.offset = best[1]

    def to_lsl(self, t_host: float) -> float:
        """LSL time of host time ``t_host``."""
        return t_host + self.offset

    def to_host(self, t_lsl: float) -> float:
        """Host time of LSL time ``t_lsl`` (on this machine's LSL clock)."""
        return t_lsl - self.offset
