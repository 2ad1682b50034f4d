"""Sensor chips, wire formats and transports: bytes from hardware to timestamped samples in SI units."""
