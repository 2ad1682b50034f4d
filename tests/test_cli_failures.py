"""No silent failure, through the command line: each case of issue 10's table ends in one error line
naming what failed and the exit code of ``../shared/decisions.md`` (0 done, 1 data lost / output failed
/ nothing read, 2 bad usage), never a traceback, and what could go on went on."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO


def hmcs(*args: str, cwd: Path, timeout: float = 90.0, wrap: list[str] | None = None) -> tuple[int, str]:
    """Run ``hmcs ARGS`` in a subprocess (no display: no viewer is spawned); ``(exit code, stderr)``."""
    env = dict(os.environ, PYTHONPATH=str(REPO), HOME=str(cwd))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    cmd = [sys.executable, "-m", "hmcs_daemon.cli.main", *args]
    proc = subprocess.run((wrap or []) + cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc.returncode, proc.stderr


def csv_rows(path: Path) -> int:
    text = path.read_text()
    assert text.endswith("\n"), f"{path} ends mid-line"
    return text.count("\n") - 1


def error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("hmcs") and "error" in ln]


# ------------------------------------------------------------------ row 1: recorder on a full disk
@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full on this system")
def test_record_on_a_full_disk_fails_the_recorder_alone(tmp_path):
    """Every write of the dump gets ENOSPC (``/dev/full``): the recorder is a failed output, the CSV on a
    healthy disk keeps every row, exit 1 with the file and the OS error named."""
    rec = tmp_path / "rec"
    rec.mkdir()
    for node in ("upper_arm", "forearm"):
        (rec / f"{node}.dump").symlink_to("/dev/full")
    code, err = hmcs("run", "--duration", "3", "--no-rerun", "--no-status", "--record", "rec", "--csv", "csv",
                     cwd=tmp_path)
    assert code == 1, err
    [line] = [ln for ln in error_lines(err) if ln.startswith("hmcs: error:")]
    assert "output recorder failed" in line and "No space left on device" in line and ".dump" in line
    for node in ("upper_arm", "forearm"):
        assert csv_rows(tmp_path / "csv" / f"{node}.csv") > 150  # ~3 s at 100 Hz, all of it
    assert "recorded to" not in err


def _can_mount_tmpfs() -> str | None:
    """Why a private tmpfs cannot be mounted here (``None`` when it can)."""
    if shutil.which("unshare") is None:
        return "no unshare(1)"
    try:
        probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=16k tmpfs /mnt"],
                               capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"unshare failed: {err}"
    return None if probe.returncode == 0 else f"cannot mount a tmpfs in a private namespace: {probe.stderr.strip()}"


@pytest.mark.slow
def test_record_to_a_real_small_tmpfs_that_fills_up(tmp_path):
    """A 40 kB tmpfs (mounted in a private mount namespace) fills after a few seconds of recording:
    the recorder fails then, the CSV elsewhere is complete, exit 1."""
    why = _can_mount_tmpfs()
    if why is not None:
        pytest.skip(why)
    (tmp_path / "small").mkdir()
    wrap = ["unshare", "-rm", "sh", "-c", f'mount -t tmpfs -o size=40k tmpfs "{tmp_path / "small"}" && exec "$@"',
            "sh"]
    code, err = hmcs("run", "--duration", "8", "--no-rerun", "--no-status", "--record", "small/rec",
                     "--csv", "csv", cwd=tmp_path, wrap=wrap)
    assert code == 1, err
    assert any("output recorder failed" in ln and "No space left on device" in ln for ln in error_lines(err)), err
    for node in ("upper_arm", "forearm"):
        assert csv_rows(tmp_path / "csv" / f"{node}.csv") > 500
