"""The Rerun output through the command line: a fast replay saves every row; a viewer that is absent
fails the run at start; a viewer killed mid-run leaves a complete fallback file and exit 1; a file
that cannot be written is one line and exit 1."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hmcs_daemon.sinks.rerun import free_port, grpc_url, port_open
from hmcs_daemon.sinks.rerun.rrd import verify_rrd
from tests.conftest import REPO
from tests.rrd_reader import read_rrd
from tests.waiting import wait_for

MINUTES = 5  # two nodes: 60 000 rows, three times what the first version's queue held


def _env(tmp: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), HOME=str(tmp), XDG_CONFIG_HOME=str(tmp / "config"),
               XDG_DATA_HOME=str(tmp / "data"), XDG_CACHE_HOME=str(tmp / "cache"))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def _hmcs(args: list[str], tmp: Path, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hmcs_daemon.cli.main", *args], cwd=tmp, env=_env(tmp),
                          capture_output=True, text=True, timeout=timeout, **kw)


@pytest.mark.slow
def test_a_fast_replay_saved_to_rrd_holds_every_row(tmp_path):
    sim = _hmcs(["simulate", "arm_demo", "-o", "sim", "--duration", str(60 * MINUTES)], tmp_path)
    assert sim.returncode == 0, sim.stderr
    dumps = sorted(str(p) for p in (tmp_path / "sim").glob("*.dump"))
    assert len(dumps) == 2
    run = _hmcs(["replay", *dumps, "--save", "replay.rrd", "--no-status"], tmp_path)
    assert run.returncode == 0, run.stderr
    n = 100 * 60 * MINUTES
    assert f"replay done, {2 * n} fused samples" in run.stderr
    assert f"saved replay.rrd ({2 * n} rows" in run.stderr
    path = tmp_path / "replay.rrd"
    assert verify_rrd(path) is None
    rrd = read_rrd(path)
    got = rrd.orientations()
    assert sorted(got) == ["forearm", "upper_arm"]
    for name, (t, q) in got.items():
        assert len(t) == n, name  # every orientation, once
        assert np.all(np.diff(t) > 0), name
        assert len(rrd.scalars(f"/nodes/{name}/euler")[0]) == n
        # the diagnostic series at every second sample (the default decimation)
        assert len(rrd.scalars(f"/nodes/{name}/gyr")[0]) == n // 2
        assert len(rrd.scalars(f"/nodes/{name}/acc")[0]) == n // 2
    size = path.stat().st_size
    print(f"{size / 1e6:.1f} MB for {2 * MINUTES} node-minutes: {size / 1e6 / (2 * MINUTES):.2f} MB per node-minute")
    assert size / (2 * MINUTES) <= 1.2e6


def test_connect_to_a_closed_port_fails_at_start_with_the_fix(tmp_path):
    url = grpc_url("127.0.0.1", free_port())
    run = _hmcs(["run", "--connect", url, "--duration", "30", "--no-status"], tmp_path, timeout=60)
    assert run.returncode == 1
    errors = [ln for ln in run.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and url in errors[0] and "rerun --port" in errors[0], run.stderr
    assert "Traceback" not in run.stderr


@pytest.mark.parametrize("where", ["/proc/x.rrd", "/dev/full"])
def test_save_where_nothing_can_be_written_is_one_line_and_exit_1(tmp_path, where):
    if where == "/dev/full":
        if not Path("/dev/full").exists():
            pytest.skip("no /dev/full")
        (tmp_path / "full.rrd").symlink_to("/dev/full")
        where = str(tmp_path / "full.rrd")
    run = _hmcs(["run", "--save", where, "--duration", "30", "--no-status"], tmp_path, timeout=60)
    assert run.returncode == 1
    assert "Traceback" not in run.stderr and "saved" not in run.stderr
    errors = [ln for ln in run.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and where in errors[0], run.stderr


@pytest.mark.slow
def test_a_viewer_killed_mid_run_leaves_a_complete_fallback_file_and_exit_1(tmp_path):
    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun binary (rerun-sdk) is not on PATH")
    port = free_port()
    url = grpc_url("127.0.0.1", port)
    viewer = subprocess.Popen([exe, "--serve-grpc", "--port", str(port), "--bind", "127.0.0.1"], env=_env(tmp_path),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        assert wait_for(lambda: port_open(port), timeout=30), "the gRPC server did not start"
        proc = subprocess.Popen([sys.executable, "-m", "hmcs_daemon.cli.main", "run", "--connect", url,
                                 "--duration", "12", "--no-status"], cwd=tmp_path, env=_env(tmp_path),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(5)  # the demo's nodes stream to the viewer meanwhile
        os.killpg(viewer.pid, signal.SIGKILL)  # the `rerun` launcher and the server it runs
        viewer.wait(10)
        out, err = proc.communicate(timeout=90)
    finally:
        if viewer.poll() is None:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait(10)
    assert proc.returncode == 1, err
    assert "Traceback" not in err
    warned = [ln for ln in err.splitlines() if "stopped answering" in ln]
    assert warned, err
    fallbacks = sorted(tmp_path.glob("hmcs-fallback-*.rrd"))
    assert len(fallbacks) == 1, err
    assert verify_rrd(fallbacks[0]) is None  # complete: footer written, reads back
    assert f"saved {fallbacks[0].name}" in err or f"saved {fallbacks[0]}" in err
    got = read_rrd(fallbacks[0]).orientations()
    assert sorted(got) == ["forearm", "upper_arm"]
    for name, (t, _) in got.items():
        # from about 2 s before the viewer went (what was in flight) to the end of the run, no gap
        assert len(t) > 100 * 5, name
        assert np.max(np.diff(t)) < 0.1, name
    assert "not delivered" in err
