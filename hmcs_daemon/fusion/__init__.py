"""Orientation filters (AHF and its baselines) and quaternion maths. Pure: no I/O, threads or clocks."""

from hmcs_daemon.fusion.base import OrientationFilter, available, create

__all__ = ["OrientationFilter", "available", "create"]
