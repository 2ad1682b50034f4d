"""Daemon-level errors; the root of the tree lives in :mod:`drivers.errors`."""

from __future__ import annotations

from drivers.errors import FormatError, HMCSError


class UsageError(HMCSError):
    """Arguments or configuration rejected before anything started (the CLI exits 2)."""


class ConfigError(UsageError):
    """A configuration file is invalid; the message names the file, the key and what was expected."""


class CalibrationError(HMCSError):
    """Calibration data cannot support a fit, or a calibration file does not match the node."""


class OutputError(HMCSError):
    """An output cannot start: a file that cannot be written, a viewer that does not answer; the message
    names it and the fix."""


__all__ = ["HMCSError", "UsageError", "ConfigError", "CalibrationError", "FormatError", "OutputError"]
