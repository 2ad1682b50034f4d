"""The ``[outputs.export]`` and ``[outputs.vmc]`` tables of the daemon's configuration.

::

    [outputs.export]                 # written while `hmcs run` runs, complete after Ctrl-C / SIGTERM
    dir = "exports"                  # folder (relative to the working folder); no dir = no export;
                                     # one <body>_orientations.sto / <body>.bvh per body
    formats = ["opensense", "bvh"]   # default both
    model = "model.osim"             # the OpenSim model the IMU placer setup names
    imu_names = { forearm = "ulna_r_imu" }   # node -> OpenSense column (default from its segment)

    [outputs.vmc]                    # live bones to a VMC receiver (needs python-osc: hmcs[vmc])
    enabled = true
    host = "127.0.0.1"
    port = 39539
    rate_hz = 60.0
    body = "alice"                   # with several [[bodies]]: which one

Both need the config's ``[body]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

#: what an export can write
FORMATS = ("opensense", "bvh")
#: the VMC protocol's usual receiver port (VSeeFace, VNyan, EVMC4U) and our default frame rate
DEFAULT_PORT = 39539
DEFAULT_RATE_HZ = 60.0


@dataclass(frozen=True, slots=True)
class ExportConfig:
    """``[outputs.export]``: ``dir`` None = off."""

    dir: Path | None = None
    formats: tuple[str, ...] = FORMATS
    model: str = "model.osim"
    imu_names: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True, slots=True)
class VmcConfig:
    """``[outputs.vmc]``."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    rate_hz: float = DEFAULT_RATE_HZ
    #: the body sent when the config has several (its ``[[bodies]]`` name)
    body: str = ""


def parse_export(v, raw) -> ExportConfig:
    """``[outputs.export]`` with the config's validator ``v`` (errors name the file and key)."""
    t = v.table(raw, "outputs.export", ("dir", "formats", "model", "imu_names"))
    out_dir = v.output_folder(v.string(t, "dir", "outputs.export.dir"), "outputs.export.dir") if "dir" in t else None
    formats = t.get("formats", list(FORMATS))
    if (not isinstance(formats, list) or not formats or any(f not in FORMATS for f in formats)
            or len(set(formats)) != len(formats)):
        raise v.fail("outputs.export.formats", f"a list of distinct formats among {', '.join(FORMATS)}", formats)
    model = v.string(t, "model", "outputs.export.model", default="model.osim")
    names = t.get("imu_names", {})
    if not isinstance(names, dict) or any(not isinstance(x, str) or not x for x in names.values()):
        raise v.fail("outputs.export.imu_names", "a table of node = \"column_imu\" strings", names)
    return ExportConfig(out_dir, tuple(formats), model, MappingProxyType(dict(names)))


def parse_vmc(v, raw) -> VmcConfig:
    """``[outputs.vmc]`` with the config's validator ``v``."""
    t = v.table(raw, "outputs.vmc", ("enabled", "host", "port", "rate_hz", "body"))
    return VmcConfig(enabled=v.boolean(t, "enabled", "outputs.vmc.enabled", False),
                     host=v.string(t, "host", "outputs.vmc.host", default="127.0.0.1"),
                     port=v.integer(t, "port", "outputs.vmc.port", DEFAULT_PORT, lo=1, hi=65535),
                     rate_hz=v.number(t, "rate_hz", "outputs.vmc.rate_hz", DEFAULT_RATE_HZ),
                     body=v.string(t, "body", "outputs.vmc.body", default=""))


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` or ``HOST`` (port 39539).

    :raises ValueError: naming the bad part."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(DEFAULT_PORT)
    host = host.strip("[]") or "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--vmc expects HOST:PORT, got {text!r} (port {port!r} is not a number)") from None
    if not 0 < p < 65536:
        raise ValueError(f"--vmc expects HOST:PORT with a port in 1..65535, got {text!r}")
    return host, p
