"""The AHF backends a test runs on: the Python reference always, the compiled one when it is built."""

from __future__ import annotations

import pytest

from hmcs_daemon.fusion import accel

BACKENDS = ["python", pytest.param("c", marks=pytest.mark.skipif(not accel.available(),
                                                                  reason="_ahf_accel not built"))]
