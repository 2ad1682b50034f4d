"""The project's exception tree.

Every error the project raises on purpose derives from :class:`HMCSError`, so a caller can catch
one type. Library errors are wrapped with ``raise ... from err`` so the cause stays visible.
"""

from __future__ import annotations


class HMCSError(Exception):
    """Root of every error raised by the project."""


class TransportError(HMCSError):
    """A transport could not be opened, or failed while in use."""


class PortNotFoundError(TransportError):
    """The named serial port or device does not exist."""


class PortBusyError(TransportError):
    """The port is held by another process."""


class PortPermissionError(TransportError):
    """The user may not open the port (for serial ports: not in the ``dialout`` group)."""


class LinkLostError(TransportError):
    """An open link went away (device unplugged, Bluetooth out of range, peer closed)."""


class EndOfData(TransportError):
    """A finite source (a recording) has delivered everything: the one end-of-data signal of
    :meth:`drivers.transports.base.Transport.read`. Not a failure: the run is complete."""


class DeviceError(HMCSError):
    """A chip is missing, answers with the wrong identity, or refuses its configuration."""


class FormatError(HMCSError):
    """A file or stream is not in the expected format (the message names where)."""
