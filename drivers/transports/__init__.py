"""Transports, each opened from a URL-like string (as pyserial and python-can do).

=====================================  ============================================
URL                                    transport
=====================================  ============================================
``/dev/rfcomm0``, ``/dev/ttyUSB0``     serial port (pyserial)
``socket://host:port``, ``rfc2217://``  pyserial URL handlers (also ``loop://``, ``spy://``)
``i2c:1`` / ``i2c:/dev/i2c-1?mpu=0x68``  MPU6050 + magnetometer on an I2C bus (smbus2)
``replay:PATH[?speed=1.0]``            a recorded dump (speed 0 = as fast as possible)
``lsl://SOURCE_ID_OR_NAME``            another host's LSL samples stream (a sample source)
=====================================  ============================================

Backends are imported lazily, so a missing optional dependency breaks only its own transport.
"""

from __future__ import annotations

import importlib

from drivers.transports.base import Transport

#: scheme -> (transport class, URL parser); each backend parses its own URL (as pyserial's handlers do)
_BACKENDS = {
    "serial": ("drivers.transports.serial_port:SerialTransport", "drivers.transports.serial_port:parse_url"),
    "i2c": ("drivers.transports.i2c:I2CTransport", "drivers.transports.i2c:parse_url"),
    "replay": ("drivers.transports.replay:ReplayTransport", "drivers.transports.replay:parse_url"),
    "lsl": ("drivers.transports.lsl:LslSource", "drivers.transports.lsl:parse_url"),
}
#: URL prefix -> scheme; anything else is a serial port or a pyserial URL
_PREFIXES = {"i2c:": "i2c", "replay:": "replay", "lsl://": "lsl"}


def scheme_of(url: str) -> str:
    """Which backend handles ``url`` (``"serial"``, ``"i2c"``, ``"replay"`` or ``"lsl"``)."""
    for prefix, scheme in _PREFIXES.items():
        if url.startswith(prefix):
            return scheme
    return "serial"


def _load(target: str):
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def check_url(url: str) -> None:
    """Parse ``url`` with its backend's own parser, opening nothing.

    :raises ValueError: saying what the URL should look like.
    """
    if not isinstance(url, str) or not url:
        raise ValueError(f"a transport URL must be a non-empty string, got {url!r}")
    if any(ord(c) < 32 or ord(c) == 127 for c in url):
        raise ValueError(f"{url[:80]!r}: a transport URL cannot hold control characters (NUL, newline)")
    _load(_BACKENDS[scheme_of(url)][1])(url)


def open_transport(url: str, **options) -> Transport:
    """Create (not yet open) the transport for ``url``; ``options`` go to its constructor."""
    return _load(_BACKENDS[scheme_of(url)][0])(url, **options)


__all__ = ["Transport", "check_url", "open_transport", "scheme_of"]
