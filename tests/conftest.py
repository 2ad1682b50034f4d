"""Shared test fixtures."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _keep_lsl_on_loopback() -> None:
    """Every test process, and every process a test starts, finds liblsl's configuration in a
    loopback-only file (discovery to 127.0.0.1 only) before anything loads liblsl, and HMCS refuses to
    open LSL streams without one (``hmcs_daemon.sinks.lsl_api.import_pylsl``)."""
    import tempfile

    from hmcs_daemon.sinks.lsl_api import LOOPBACK_CONFIG, loopback_problems

    if "pylsl" in sys.modules and loopback_problems(os.environ.get("LSLAPICFG")):
        raise RuntimeError("pylsl was loaded before the loopback-only LSLAPICFG was set")
    path = Path(tempfile.gettempdir()) / f"hmcs-test-lsl-{os.getpid()}.cfg"
    path.write_text(LOOPBACK_CONFIG, encoding="utf-8")
    os.environ["LSLAPICFG"] = str(path)
    os.environ["HMCS_LSL_REQUIRE_LOOPBACK"] = "1"


_keep_lsl_on_loopback()
#: ../shared beside the checkout; present on the project's machines and in CI, absent in a user's clone
SHARED = Path(os.environ.get("HMCS_SHARED", REPO.parent / "shared"))


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared folder not found at {SHARED}")
    return SHARED


@pytest.fixture
def pylsl():
    """The real ``pylsl`` on the loopback-only configuration; skips when it is not installed."""
    from hmcs_daemon.sinks.lsl_api import LslUnavailable, import_pylsl

    try:
        return import_pylsl()
    except LslUnavailable as err:
        pytest.skip(str(err))
