"""Real-node checks; they run only when HMCS_TEST_PORT names a serial port or URL.

Example: ``HMCS_TEST_PORT=/dev/rfcomm0 python3 -m pytest tests/test_hardware_serial.py``
(``HMCS_TEST_FORMAT`` picks the wire format, default ``hmcs``).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from drivers.formats import create_decoder
from drivers.transports import open_transport

PORT = os.environ.get("HMCS_TEST_PORT")
pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(not PORT, reason="set HMCS_TEST_PORT to a node's port to run hardware tests"),
]


def _collect(seconds: float):
    decoder = create_decoder(os.environ.get("HMCS_TEST_FORMAT", "hmcs"))
    samples = []
    with open_transport(PORT) as link:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            data, t_host = link.read(timeout=0.2)
            if data:
                samples.extend(decoder.feed(data, t_host))
    return samples, decoder.stats


def test_node_streams_valid_frames_at_its_rate():
    samples, stats = _collect(3.0)
    assert len(samples) >= 200, f"only {len(samples)} samples in 3 s ({stats})"
    t = np.array([s.t_dev for s in samples])
    rate = (len(t) - 1) / (t[-1] - t[0])
    assert 90.0 < rate < 110.0, f"device-time rate {rate:.1f} Hz, expected about 100 Hz"
    assert stats.crc_errors <= len(samples) // 100


def test_node_at_rest_reads_gravity():
    """Run with the node lying still."""
    samples, _ = _collect(2.0)
    acc = np.array([s.acc for s in samples])
    gyr = np.array([s.gyr for s in samples])
    assert abs(np.linalg.norm(acc.mean(axis=0)) - 9.81) < 1.0
    # MPU6050 zero-rate offset is at most +-20 deg/s before calibration (datasheet section 6.1)
    assert np.all(np.abs(gyr.mean(axis=0)) < np.radians(25.0))
