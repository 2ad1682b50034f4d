"""HMCS: inertial/magnetic human motion capture daemon."""

__version__ = "0.1.0"
