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

_BACKENDS = {
    "serial": "drivers.transports.serial_port:SerialTransport",
    "i2c": "drivers.transports.i2c:I2CTransport",
    "replay": "drivers.transports.replay:ReplayTransport",
    "lsl": "drivers.transports.lsl:LslSource",
}


def scheme_of(url: str) -> str:
    """Which backend handles ``url``."""
    if url.startswith("i2c:"):
        return "i2c"
    if url.startswith("replay:"):
        return "replay"
    if url.startswith("lsl://"):
        return "lsl"
    return "serial"


def open_transport(url: str, **options) -> Transport:
    """Create (not yet open) the transport for ``url``; ``options`` go to its constructor."""
    module, _, attr = _BACKENDS[scheme_of(url)].partition(":")
    cls = getattr(importlib.import_module(module), attr)
    return cls(url, **options)


__all__ = ["Transport", "open_transport", "scheme_of"]
