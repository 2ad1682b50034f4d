"""Waiting in tests for a condition a background thread brings about."""

from __future__ import annotations

import time
from typing import Callable


def wait_for(cond: Callable[[], bool], timeout: float = 30.0, poll: float = 0.01) -> bool:
    """Poll ``cond()`` until it holds (True) or ``timeout`` seconds pass (False).

    The timeout is a hang guard only: the call returns as soon as the condition holds, so no timing
    is asserted and a slow machine only waits longer.
    """
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll)
    return bool(cond())
