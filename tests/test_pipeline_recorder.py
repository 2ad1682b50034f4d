"""The recorder keeps every link's bytes and arrival times exactly, and names the nodes for replay."""

from __future__ import annotations

from drivers.dump import DumpReader
from hmcs_daemon.sinks.recorder import DEMO, Recorder
from hmcs_daemon.supervisor import LinkSpec


def test_recorder_round_trip(tmp_path):
    links = [LinkSpec("upper_arm", "/dev/rfcomm0", "hmcs", {1: "upper_arm"}),
             LinkSpec("a+b", "socket://h:1", "hmcs", {1: "a", 2: "b"}),
             LinkSpec("any", "/dev/ttyUSB0", "witmotion", {None: "any"})]
    rec = Recorder(tmp_path / "rec", links)
    chunks = [(b"\xa5\x5a" + bytes(range(i, i + 20)), 100.0 + 0.01 * i) for i in range(50)]
    for data, t in chunks:
        rec.write("upper_arm", data, t)
    rec.write("a+b", b"xyz", 5.5)
    rec.link_opened("any", "/dev/ttyUSB0")  # connected, sent nothing: an empty dump
    rec.write("unknown", b"ignored", 1.0)
    rec.close()
    rec.close()
    rec.write("upper_arm", b"after close", 1.0)  # ignored, never raises
    got = DumpReader(tmp_path / "rec" / "upper_arm.dump")
    assert [(d, t) for t, d in got.read_all()] == [(d, round(t * 1e9) / 1e9) for d, t in chunks]
    assert got.metadata["nodes"] == {"1": "upper_arm"} and got.metadata["config"] == DEMO
    assert got.metadata["url"] == "/dev/rfcomm0" and got.metadata["wire_format"] == "hmcs"
    ab = DumpReader(tmp_path / "rec" / "a+b.dump")
    assert ab.metadata["nodes"] == {"1": "a", "2": "b"} and ab.read_all() == [(5.5, b"xyz")]
    anyl = DumpReader(tmp_path / "rec" / "any.dump")
    assert anyl.metadata["nodes"] == {"*": "any"} and anyl.read_all() == []


def test_recorder_names_config_file(tmp_path):
    cfg = tmp_path / "arm.toml"
    cfg.write_text("")
    rec = Recorder(tmp_path / "r", [LinkSpec("n", "/dev/x", "hmcs", {None: "n"})], config_path=cfg)
    assert not (tmp_path / "r").exists()  # nothing is made before the link connects
    rec.link_opened("n", "/dev/x")
    rec.close()
    assert DumpReader(tmp_path / "r" / "n.dump").metadata["config"] == str(cfg.resolve())
