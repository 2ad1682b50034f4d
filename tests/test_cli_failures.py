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


# ------------------------------------------------------------------ row 3: tolerant text lines
def test_i2cdevlib_log_with_an_extra_field_and_no_final_newline_is_read_whole(tmp_path):
    """A logger variant appends a field to every ``a/g:`` line, and the file's last line has no newline:
    every line is a fused sample (the extra field counted, not a rejection)."""
    lines = [f"a/g:\t{i}\t2\t16384\t{i % 7}\t-3\t4\t{10 * i}" for i in range(203)]
    log_file = tmp_path / "arm.txt"
    log_file.write_text("Initializing I2C devices...\r\n" + "\r\n".join(lines))  # no newline at the end
    code, err = hmcs("replay", str(log_file), "--format", "i2cdevlib", "--no-rerun", "--no-status", "--csv", "csv",
                     cwd=tmp_path)
    assert code == 0, err
    assert csv_rows(tmp_path / "csv" / "arm.csv") == 203
    assert "replay done, 203 fused samples" in err


def test_a_rejected_text_line_is_logged_with_its_number_and_reason(tmp_path):
    lines = [f"a/g:\t{i}\t2\t16384\t0\t-3\t4" for i in range(50)]
    lines[20] = "a/g:\t1\t2\t3"  # a field short
    log_file = tmp_path / "arm.txt"
    log_file.write_text("\n".join(lines) + "\n")
    code, err = hmcs("replay", str(log_file), "--format", "i2cdevlib", "--no-rerun", "--csv", "csv", cwd=tmp_path)
    assert "line 21 rejected: an a/g: line needs 6 numbers, got 3" in err
    assert csv_rows(tmp_path / "csv" / "arm.csv") == 49
    status = [ln for ln in err.splitlines() if ln.startswith("arm ")]
    assert status and "lost 1" in status[-1] and "err 1" in status[-1], status  # counted, never silent
    assert code == 0, err


# ------------------------------------------------------------------ row 7: corrupt dumps
def _simulated_dump(tmp_path: Path, seconds: float = 15.0) -> tuple[Path, int]:
    from hmcs_daemon.simulator import simulate
    from hmcs_daemon.simulator.recording import write_recording

    run = simulate("static", duration=seconds, seed=2)
    paths = write_recording(run, tmp_path / "sim")
    node, trace = next(iter(run.nodes.items()))
    return Path(paths[node]["dump"]), len(trace.t)


def test_a_corrupt_dump_is_skipped_past_counted_and_exit_1(tmp_path):
    """A huge record length in the middle of a dump and a flipped bit further on: both records are
    skipped (named with their byte offsets), everything else is fused, exit 1 (data was lost)."""
    import struct

    from drivers.dump import DumpReader

    dump, n = _simulated_dump(tmp_path)
    recs = DumpReader(dump).read_all()
    data = bytearray(dump.read_bytes())
    o = 14 + struct.unpack_from("<I", data, 10)[0]
    offsets = []
    for _, d in recs:
        offsets.append(o)
        o += 18 + len(d)
    struct.pack_into("<I", data, offsets[10] + 10, 0xFFFFFF00)  # record 10 claims 4 GB
    data[offsets[len(recs) // 2] + 20] ^= 0x01  # a bit flip in a chunk further on
    dump.write_bytes(bytes(data))
    code, err = hmcs("replay", str(dump), "--no-rerun", "--no-status", "--csv", "csv", cwd=tmp_path)
    assert code == 1, err
    assert f"byte offset {offsets[10]}" in err and f"byte offset {offsets[len(recs) // 2]}" in err
    assert any("2 corrupt record(s) skipped" in ln for ln in error_lines(err)), err
    rows = csv_rows(next((tmp_path / "csv").glob("*.csv")))
    assert n - 2 * max(len(d) for _, d in recs) // 35 - 2 <= rows < n


def test_a_dump_with_a_huge_metadata_length_is_one_error_line(tmp_path):
    import struct

    dump, _ = _simulated_dump(tmp_path)
    data = bytearray(dump.read_bytes())
    struct.pack_into("<I", data, 10, 0xFFFFFFF0)
    dump.write_bytes(bytes(data))
    code, err = hmcs("replay", str(dump), "--no-rerun", "--no-status", cwd=tmp_path)
    assert code in (1, 2) and "metadata length" in err and str(dump) in err, err
    assert len(error_lines(err)) == 1


# ------------------------------------------------------------------ row 15: simulate --serve and SIGTERM
def test_simulate_serve_removes_its_pty_folder_on_sigterm(tmp_path):
    import signal

    env = dict(os.environ, PYTHONPATH=str(REPO), TMPDIR=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-m", "hmcs_daemon.cli.main", "simulate", "arm_swing", "--serve"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        for line in proc.stdout:  # ends when the server prints its banner (or dies)
            lines.append(line)
            if line.startswith("serving"):
                break
        folders = list(tmp_path.glob("hmcs-sim-*"))
        assert len(folders) == 1 and any(folders[0].iterdir()), lines
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert not list(tmp_path.glob("hmcs-sim-*"))


# ------------------------------------------------------------------ row 11: `hmcs` alone, --version
def test_hmcs_alone_prints_help_and_version_works(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    alone = subprocess.run([sys.executable, "-m", "hmcs_daemon.cli.main"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=60)
    assert alone.returncode == 0 and "usage: hmcs" in alone.stdout and "run" in alone.stdout
    assert "demo" in alone.stdout and not list(tmp_path.iterdir())  # nothing started, nothing written
    ver = subprocess.run([sys.executable, "-m", "hmcs_daemon.cli.main", "--version"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=60)
    assert ver.returncode == 0 and ver.stdout.startswith("hmcs ")


# ------------------------------------------------------------------ row 9: nothing read, bad durations
def test_no_node_ever_connects_is_exit_1(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[[nodes]]\nname = "arm"\ntransport = "/dev/ttyHMCS_absent"\n')
    code, err = hmcs("run", str(cfg), "--duration", "1.5", "--no-rerun", "--no-status", cwd=tmp_path)
    assert code == 1
    assert any("link arm (/dev/ttyHMCS_absent) never connected" in ln for ln in error_lines(err)), err


def test_record_on_a_dead_port_is_exit_1(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[[nodes]]\nname = "arm"\ntransport = "/dev/ttyHMCS_absent"\n')
    code, err = hmcs("record", str(cfg), "-o", "rec", "--duration", "1.5", "--no-status", cwd=tmp_path)
    assert code == 1 and "never connected" in err and "replay with" not in err, err


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf", "1e308", "soon"])
def test_a_bad_duration_is_usage_exit_2(tmp_path, value):
    code, err = hmcs("run", "--duration", value, "--no-rerun", cwd=tmp_path, timeout=30)
    assert code == 2 and "--duration" in err and not list(tmp_path.glob("*.csv")), err


def test_a_replay_of_zero_samples_is_exit_1(tmp_path):
    empty = tmp_path / "noise.bin"
    empty.write_bytes(b"\x00garbage, no frame at all" * 10)
    code, err = hmcs("replay", str(empty), "--no-rerun", "--no-status", cwd=tmp_path)
    assert code == 1 and any("no sample was read" in ln for ln in error_lines(err)), err


# ------------------------------------------------------------------ row 8: config edge values
NODE = '[[nodes]]\nname = "arm"\ntransport = "/dev/ttyHMCS_absent"\n'


@pytest.mark.parametrize("text, key", [
    (NODE + "[filter]\nsample_rate = 1e308\n", "filter.sample_rate"),
    (NODE + "[daemon]\nbackoff_initial_s = 1e308\nbackoff_max_s = 1e308\n", "daemon.backoff_initial_s"),
    (NODE + "[daemon]\nwatchdog_s = 1e308\n", "daemon.watchdog_s"),
    (NODE + "[daemon]\nstatus_period_s = 1e-300\n", "daemon.status_period_s"),
    (NODE + "[daemon]\nqueue_size = 1000000000000000000000\n", "daemon.queue_size"),
    ('[[nodes]]\nname = "arm"\ntransport = "/dev/rfcomm0\\u0000x"\n', "nodes[0].transport"),
    ('[[nodes]]\nname = "arm"\ntransport = "socket://host:99999"\n', "nodes[0].transport"),
    ('[[nodes]]\nname = "arm"\ntransport = "nosuch://x"\n', "nodes[0].transport"),
    ('[[nodes]]\nname = "' + "a" * 5_000_000 + '"\ntransport = "/dev/rfcomm0"\n', "nodes[0].name"),
    (NODE + '[outputs.rerun]\nmode = "connect"\nconnect = "rerun+http://127.0.0.1:port/proxy"\n',
     "outputs.rerun.connect"),
    (NODE + '[outputs.rerun]\nmode = "connect"\nconnect = "rerun+http:// spaces/"\n', "outputs.rerun.connect"),
    (NODE + "[body]\nmodel = \"arm\"\nsubject_yaw_deg = 1e308\n", "subject_yaw_deg"),
    ("x = " + "[" * 100_000 + "]" * 100_000 + "\n", "nested more than"),
    ("a" + ".a" * 100_000 + " = 1\n", "dotted parts"),
], ids=lambda v: v[:40].replace("\n", " ") if len(v) < 200 else f"{v[:12]}...({len(v)} chars)")
def test_config_edge_values_are_one_line_naming_the_key(tmp_path, capsys, text, key):
    from hmcs_daemon.cli.main import main

    cfg = tmp_path / "edge.toml"
    cfg.write_text(text)
    assert main(["run", str(cfg), "--no-rerun", "--duration", "1", "--no-status"]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and str(cfg) in lines[0], err[:500]
    assert len(lines[0]) < 600  # a 5 MB value is not echoed back


def test_csv_dir_naming_a_file_is_refused(tmp_path, capsys):
    from hmcs_daemon.cli.main import main

    (tmp_path / "afile").write_text("x")
    cfg = tmp_path / "c.toml"
    cfg.write_text(NODE + f'[outputs.csv]\ndir = "{tmp_path / "afile"}"\n')
    assert main(["run", str(cfg), "--no-rerun", "--duration", "1", "--no-status"]) == 2
    err = capsys.readouterr().err
    assert "outputs.csv.dir" in err and "is a file" in err


def test_csv_option_naming_a_file_fails_that_output_alone(tmp_path):
    (tmp_path / "afile").write_text("x")
    code, err = hmcs("run", "--no-rerun", "--duration", "2", "--no-status", "--csv", "afile", "--record", "rec",
                     cwd=tmp_path)
    assert code == 1 and any("output CsvSink failed" in ln and "afile" in ln for ln in error_lines(err)), err
    assert (tmp_path / "rec" / "upper_arm.dump").stat().st_size > 1000  # the recorder went on


def test_a_bad_connect_url_on_the_command_line_is_usage(tmp_path, capsys):
    from hmcs_daemon.cli.main import main

    assert main(["run", "--connect", "rerun+http://127.0.0.1:99999/proxy", "--duration", "1"]) == 2
    assert "port in 1..65535" in capsys.readouterr().err


@pytest.mark.parametrize("args", [["--rate", "1e308"], ["--duration", "1e308"], ["--rate", "nan"], ["--duration", "8"]])
def test_simulate_refuses_values_no_run_can_be_made_of(tmp_path, capsys, args):
    from hmcs_daemon.cli.main import main

    assert main(["simulate", "static", "-o", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hmcs simulate: error:") and args[0] in err and not list(tmp_path.iterdir())
