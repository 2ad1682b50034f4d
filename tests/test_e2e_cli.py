"""End to end through the command line: SIGTERM leaves complete files, replay equals live, raw dumps replay."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.dump import DumpReader
from hmcs_daemon.cli.main import main
from hmcs_daemon.sinks.csv_sink import COLUMNS
from tests.conftest import REPO
from tests.waiting import wait_for


def read_csv(path: Path) -> list[list[str]]:
    text = path.read_text()
    assert text.endswith("\n"), f"{path} ends mid-line"
    lines = text.splitlines()
    assert lines[0].split(",") == list(COLUMNS)
    rows = [ln.split(",") for ln in lines[1:]]
    assert all(len(r) == len(COLUMNS) for r in rows), f"{path} has a short row"
    return rows


@pytest.fixture(scope="module")
def sigterm_run(tmp_path_factory):
    """``hmcs run`` (the built-in demo) in a subprocess, ended by SIGTERM once data flows."""
    tmp = tmp_path_factory.mktemp("sigterm")
    env = dict(os.environ, PYTHONPATH=str(REPO), HOME=str(tmp))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "hmcs_daemon.cli.main", "run", "--save", "live.rrd", "--csv", "csv",
         "--record", "rec", "--no-status"],
        cwd=tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        csvs = [tmp / "csv" / f"{node}.csv" for node in ("upper_arm", "forearm")]

        def rows(p: Path) -> int:
            return p.read_bytes().count(b"\n") if p.exists() else 0

        # SIGTERM goes as soon as both nodes wrote enough (or the daemon ended early)
        wait_for(lambda: min(rows(p) for p in csvs) >= 300 or proc.poll() is not None, 60.0, poll=0.2)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return tmp, proc.returncode, err


def test_sigterm_leaves_complete_files(sigterm_run):
    from hmcs_daemon.sinks.rerun.rrd import verify_rrd
    from tests.rrd_reader import read_rrd

    tmp, rc, err = sigterm_run
    assert rc == 0, err
    assert "open it with: rerun" in err
    assert verify_rrd(tmp / "live.rrd") is None  # complete: every message reads back
    orient = read_rrd(tmp / "live.rrd").orientations()
    assert sorted(orient) == ["forearm", "upper_arm"]
    for node in ("upper_arm", "forearm"):
        rows = read_csv(tmp / "csv" / f"{node}.csv")
        assert len(rows) > 150
        # every output reached both sinks: the .rrd has exactly the CSV's samples
        t_csv = np.array([float(r[1]) for r in rows])
        t_rrd, _ = orient[node]
        assert len(t_rrd) == len(rows) and np.allclose(np.sort(t_csv), t_rrd, atol=1e-6)
        dump = DumpReader(tmp / "rec" / f"{node}.dump")
        chunks = dump.read_all()
        assert dump.truncated_at is None and len(chunks) > 100
        assert dump.metadata["wire_format"] == "hmcs" and node in dump.metadata["nodes"].values()


def test_replay_output_equals_live_output(sigterm_run, tmp_path):
    tmp, rc, _ = sigterm_run
    assert rc == 0
    out = tmp_path / "replay"
    assert main(["replay", str(tmp / "rec"), "--csv", str(out), "--no-rerun", "--no-status"]) == 0
    for node in ("upper_arm", "forearm"):
        live = (tmp / "csv" / f"{node}.csv").read_text()
        assert (out / f"{node}.csv").read_text() == live, node


def test_replay_paced_also_equal(sigterm_run, tmp_path):
    """Pacing changes when chunks are delivered, never what comes out."""
    tmp, _, _ = sigterm_run
    out = tmp_path / "paced"
    dump = tmp / "rec" / "forearm.dump"
    assert main(["replay", str(dump), "--speed", "8", "--csv", str(out), "--no-rerun", "--no-status"]) == 0
    assert (out / "forearm.csv").read_text() == (tmp / "csv" / "forearm.csv").read_text()


def test_plain_raw_dump_replays(tmp_path):
    from hmcs_daemon.simulator import simulate
    from hmcs_daemon.simulator.recording import stream_bytes

    trace = simulate("static", duration=15.0, seed=1).nodes
    trace = next(iter(trace.values()))
    raw = tmp_path / "arm.bin"  # as `cat /dev/rfcomm0 > arm.bin` would leave it
    data = stream_bytes(trace)
    raw.write_bytes(b"\x00garbage" + data[:-10])  # starts mid-stream, ends mid-frame
    out = tmp_path / "csv"
    assert main(["replay", str(raw), "--csv", str(out), "--no-rerun", "--no-status"]) == 0
    rows = read_csv(out / "arm.csv")
    assert len(rows) == len(trace.t) - 1  # every complete frame
    assert [int(r[0]) for r in rows] == [int(s) for s in trace.seq[:-1]]


def test_replay_several_simulator_dumps_and_their_folder(tmp_path):
    """`hmcs simulate arm_swing -o DIR` then `hmcs replay DIR` (or the two dumps): one node per dump,
    named from the dump's metadata, each fused from all of its frames."""
    from hmcs_daemon.simulator import simulate
    from hmcs_daemon.simulator.recording import write_recording

    run = simulate("arm_swing", duration=15.0, seed=1)
    paths = write_recording(run, tmp_path / "sim")
    for args, out in (([str(tmp_path / "sim")], tmp_path / "dir"),
                      ([str(paths["upper_arm"]["dump"]), str(paths["forearm"]["dump"])], tmp_path / "files")):
        assert main(["replay", *args, "--csv", str(out), "--no-rerun", "--no-status"]) == 0
        assert sorted(p.name for p in out.iterdir()) == ["forearm.csv", "upper_arm.csv"]
        for node, trace in run.nodes.items():
            rows = read_csv(out / f"{node}.csv")
            assert [int(r[0]) for r in rows] == [int(s) for s in trace.seq], node


def test_replay_errors_are_clear(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "missing.dump"), "--no-rerun"]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["replay", str(tmp_path / "empty"), "--no-rerun"]) == 2
    assert "no *.dump files" in capsys.readouterr().err


def test_help_everywhere(capsys):
    for cmd in ("run", "replay", "record", "ports", "simulate", "calibrate", "fuse", "bench"):
        with pytest.raises(SystemExit) as info:
            main([cmd, "--help"])
        assert info.value.code == 0
        assert "usage: hmcs " + cmd in capsys.readouterr().out


def test_ports_lists_serial_ports_without_placeholder_descriptions(monkeypatch):
    from types import SimpleNamespace

    from serial.tools import list_ports

    from hmcs_daemon.cli.ports import serial_ports

    fake = [SimpleNamespace(device="/dev/ttyS0", description="n/a"),
            SimpleNamespace(device="/dev/ttyUSB0", description="CP2102 USB to UART")]
    monkeypatch.setattr(list_ports, "comports", lambda include_links=False: fake)
    got = dict(serial_ports())
    assert got["/dev/ttyS0"] == "" and got["/dev/ttyUSB0"] == "CP2102 USB to UART"


def test_ports_probe_finds_chips_on_a_fake_bus():
    from drivers.fakes import FakeHMC5883L, FakeI2CBus, FakeMPU6050, FakeQMC5883L
    from hmcs_daemon.cli.ports import probe_bus

    found = probe_bus(FakeI2CBus([FakeMPU6050(), FakeHMC5883L()]))
    assert any(s.startswith("0x68: WHO_AM_I 0x68") for s in found)
    assert any("0x1E: HMC5883L" in s for s in found)
    found = probe_bus(FakeI2CBus([FakeMPU6050(0x69), FakeQMC5883L()]))
    assert any(s.startswith("0x69") for s in found) and any("0x0D: QMC5883L" in s for s in found)
    assert probe_bus(FakeI2CBus([])) == []


def test_config_error_from_cli(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[nodes]]\nname = "a"\ntransprot = "/dev/rfcomm0"\n')
    assert main(["run", str(bad), "--no-rerun"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "nodes[0].transprot" in err and "'transport'" in err


def test_replay_equals_live_across_reconnects_and_garbage(tmp_path):
    """Live: one link drops and comes back, another gets garbage; the replay of the recording (which
    has no reconnects) still gives byte-identical outputs."""
    from hmcs_daemon import config
    from hmcs_daemon.pipeline import pipeline_from_config
    from hmcs_daemon.simulator.serve import NodeSpec, SimulatedNodeServer
    from hmcs_daemon.sinks.csv_sink import CsvSink
    from hmcs_daemon.sinks.recorder import Recorder
    from hmcs_daemon.supervisor import Supervisor, links_from_config

    p = tmp_path / "two.toml"
    p.write_text('[[nodes]]\nname = "upper_arm"\ntransport = "sim://upper_arm?scenario=arm_swing"\nnode_id = 1\n'
                 '[[nodes]]\nname = "forearm"\ntransport = "sim://forearm?scenario=arm_swing"\nnode_id = 2\n')
    cfg = config.load(p)
    server = SimulatedNodeServer([NodeSpec.from_url(n.transport, name=n.name, node_id=n.node_id)
                                  for n in cfg.nodes], speed=2.0)
    urls = server.start()
    links = links_from_config(cfg, urls)
    rec = Recorder(tmp_path / "rec", links, config_path=p)
    sup = Supervisor(links, {n.name: pipeline_from_config(n, cfg) for n in cfg.nodes},
                     [CsvSink(tmp_path / "live")], recorder=rec, watchdog_s=0.5, backoff_initial_s=0.1,
                     backoff_max_s=0.2)
    sup.start()

    outputs = lambda node: sup.node_health[node].outputs  # noqa: E731
    wait_for(lambda: outputs("forearm") > 100 and outputs("upper_arm") > 100)
    server.drop("forearm", 1.5)
    for _ in range(4):
        server.inject_garbage("upper_arm", 200)
        time.sleep(0.4)  # spreads the garbage over several frames; no assertion depends on it
    before = outputs("forearm")
    reached = wait_for(lambda: sup.link_health["forearm"].reconnects >= 1
                       and sup.link_health["upper_arm"].decoder_stats.get("bytes_discarded", 0) > 0
                       and outputs("forearm") > max(before, 300) + 100 and outputs("upper_arm") > 400,
                       timeout=90.0)
    sup.stop()
    server.stop()
    assert reached, (sup.link_health["forearm"].reconnects, outputs("forearm"), outputs("upper_arm"))
    assert sup.link_health["forearm"].reconnects >= 1
    assert sup.link_health["upper_arm"].decoder_stats["bytes_discarded"] > 0
    assert main(["replay", str(tmp_path / "rec"), "--csv", str(tmp_path / "replay"), "--no-rerun",
                 "--no-status"]) == 0
    for node in ("upper_arm", "forearm"):
        live = (tmp_path / "live" / f"{node}.csv").read_text()
        # every row the daemon fused is in the file (a header line, then one line a row)
        assert len(live.splitlines()) - 1 == outputs(node) > 300, node
        assert (tmp_path / "replay" / f"{node}.csv").read_text() == live, node
    fore = read_csv(tmp_path / "live" / "forearm.csv")
    assert any(r[-1] == "1" for r in fore)  # the break re-initialised the forearm in both runs


def test_bad_output_options_are_clear_errors(capsys):
    assert main(["run", "--save", "x.txt", "--duration", "1"]) == 2
    assert "must end in .rrd" in capsys.readouterr().err
    assert main(["run", "--connect", "http://x", "--duration", "1"]) == 2
    assert "rerun+http://" in capsys.readouterr().err


def test_record_command_writes_replayable_dumps(tmp_path):
    out = tmp_path / "rec"
    assert main(["record", "-o", str(out), "--duration", "1.5", "--no-status"]) == 0
    for node in ("upper_arm", "forearm"):
        d = DumpReader(out / f"{node}.dump")
        assert len(d.read_all()) > 50 and d.metadata["config"] == "<demo>"
    assert main(["replay", str(out), "--csv", str(tmp_path / "csv"), "--no-rerun", "--no-status"]) == 0
    assert len(read_csv(tmp_path / "csv" / "forearm.csv")) > 50


def test_record_before_the_first_calibration_run_refuses_until_it_exists(tmp_path, capsys):
    """The first calibration's workflow: the config already names the file; `hmcs record` records the
    data it is made from, `hmcs run` refuses clearly until it exists."""
    cfg = tmp_path / "arm.toml"
    cfg.write_text('[[nodes]]\nname = "upper_arm"\ntransport = "sim://upper_arm?scenario=arm_swing"\nnode_id = 1\n'
                   'calibration = "cal/upper_arm.toml"\n')
    out = tmp_path / "rec"
    assert main(["record", str(cfg), "-o", str(out), "--duration", "1.0", "--no-status"]) == 0
    assert "does not exist yet; recording without it" in capsys.readouterr().err
    assert len(DumpReader(out / "upper_arm.dump").read_all()) > 20
    assert main(["run", str(cfg), "--no-rerun", "--duration", "1", "--no-status"]) == 2
    err = capsys.readouterr().err
    assert "nodes[0].calibration" in err and "does not exist" in err and "hmcs calibrate" in err
