"""The LSL output against real liblsl (loopback only): stream metadata, values and timestamps."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from drivers.sample import Sample
from hmcs_daemon.sinks.base import NodeOutput
from hmcs_daemon.sinks.lsl_api import loopback_problems, source_id
from hmcs_daemon.sinks.lsl_sink import LslBody, LslNode, LslSink
from tests.conftest import REPO


def output(node: str, i: int, t_dev: float, offset: float, q) -> NodeOutput:
    s = Sample(node_id=1, seq=i, t_dev=t_dev, t_host=t_dev + offset + 0.003, gyr=np.array([0.1, 0.2, 0.3]) * i,
               acc=np.array([0, 0, 9.81]), mag=np.array([20.0, 0, -40]) if i % 2 == 0 else None)
    s.extra["t_host_mapped"] = t_dev + offset
    return NodeOutput(node=node, segment="forearm", sample=s, q_sensor=q, q_segment=q, euler_deg=np.zeros(3),
                      counters={"aligned": 1})


def inlet_for(pylsl, sid: str):
    found = pylsl.resolve_byprop("source_id", sid, minimum=1, timeout=10)
    assert found, f"stream {sid} not found"
    inlet = pylsl.StreamInlet(found[0], max_buflen=10)
    inlet.open_stream(timeout=5)
    return inlet


def pull_all(inlet, n: int, timeout: float = 10.0):
    rows, stamps = [], []
    end = time.monotonic() + timeout
    while len(rows) < n and time.monotonic() < end:
        chunk, ts = inlet.pull_chunk(timeout=0.2)
        rows += chunk
        stamps += ts
    return np.array(rows), np.array(stamps)


def test_loopback_config_is_checked(tmp_path):
    assert loopback_problems(os.environ["LSLAPICFG"]) == []
    bad = tmp_path / "lsl.cfg"
    bad.write_text("[ports]\nIPv6 = disable\n")
    problems = loopback_problems(bad)
    assert any("ResolveScope" in p for p in problems) and any("KnownPeers" in p for p in problems)
    assert loopback_problems(None) == ["LSLAPICFG is not set"]


def test_refuses_to_open_lsl_without_the_loopback_config():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("LSLAPICFG")
    r = subprocess.run([sys.executable, "-c", "from hmcs_daemon.sinks.lsl_api import import_pylsl; import_pylsl()"],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "refusing to open LSL streams" in r.stderr


def test_orientation_samples_and_angles_streams(pylsl):
    host = f"t{os.getpid()}"
    sink = LslSink([LslNode("fore", "forearm", "alice", 100.0)], [LslBody("alice", ("elbow.flexion", "elbow.pronation"),
                                                                           "fore")],
                   host=host, filter_name="ahf", samples=True)
    orient = inlet_for(pylsl, source_id(host, "alice", "fore"))
    samples = inlet_for(pylsl, source_id(host, "alice", "fore", "samples"))
    angles = inlet_for(pylsl, source_id(host, "alice", "joints"))
    info = ET.fromstring(orient.info(timeout=5).as_xml())
    assert info.findtext("name") == f"{host}/alice/fore" and info.findtext("type") == "MoCap"
    assert info.findtext("channel_count") == "4" and float(info.findtext("nominal_srate")) == 100.0
    assert info.findtext("channel_format") == "float32"
    labels = [c.findtext("label") for c in info.find("desc/channels")]
    assert labels == ["qw", "qx", "qy", "qz"]
    h = info.find("desc/hmcs")
    assert (h.findtext("host"), h.findtext("subject"), h.findtext("node"), h.findtext("segment"),
            h.findtext("filter")) == (host, "alice", "fore", "forearm", "ahf")
    assert "ENU" in h.findtext("conventions/frame") and "Hamilton" in h.findtext("conventions/quaternion")
    assert "body to earth" in h.findtext("conventions/maps") and h.findtext("version")
    sinfo = ET.fromstring(samples.info(timeout=5).as_xml())
    units = {c.findtext("label"): c.findtext("unit") for c in sinfo.find("desc/channels")}
    assert units["gx"] == "rad/s" and units["az"] == "m/s^2" and units["mz"] == "uT" and "mag_fresh" in units
    assert sinfo.findtext("channel_format") == "double64"
    ainfo = ET.fromstring(angles.info(timeout=5).as_xml())
    assert [c.findtext("unit") for c in ainfo.find("desc/channels")] == ["deg", "deg"]

    rng = np.random.default_rng(3)
    qs = rng.normal(size=(50, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    offset = time.monotonic() - 100.0  # device clock started 100 s ago
    t_dev = 100.0 + 0.01 * np.arange(50)
    time.sleep(0.3)  # let the inlets subscribe
    for i in range(50):
        sink.handle(output("fore", i, float(t_dev[i]), offset, qs[i]))
        if i % 4 == 0:
            sink.handle_skeleton(float(t_dev[i]), {}, {"elbow.flexion": float(i), "elbow.pronation": -1.0},
                                 subject="alice")
    rows, ts = pull_all(orient, 50)
    assert rows.shape == (50, 4)
    assert np.allclose(rows, qs.astype(np.float32), atol=1e-7)
    # stamped with the measurement time on LSL's clock, whatever the arrival
    want = t_dev + offset + (pylsl.local_clock() - time.monotonic())
    assert np.max(np.abs(ts - want)) < 1e-3
    srows, sts = pull_all(samples, 50)
    assert srows.shape == (50, 12) and np.allclose(sts, ts)
    assert np.allclose(srows[:, 10], t_dev) and np.array_equal(srows[:, 11], np.arange(50))
    assert np.array_equal(srows[:, 9], [1.0 if i % 2 == 0 else 0.0 for i in range(50)])
    assert np.isnan(srows[1, 6:9]).all() and np.allclose(srows[0, 6:9], [20, 0, -40])
    arows, ats = pull_all(angles, 13)
    assert arows.shape == (13, 2) and np.array_equal(arows[:, 0], np.arange(0, 50, 4))
    assert np.allclose(ats, ts[::4])
    sink.close()


def test_replay_shifts_recorded_times_to_now(pylsl):
    host = f"r{os.getpid()}"
    sink = LslSink([LslNode("a"), LslNode("b")], host=host, replay=True)
    ia, ib = inlet_for(pylsl, source_id(host, "", "a")), inlet_for(pylsl, source_id(host, "", "b"))
    time.sleep(0.3)
    q = np.array([1.0, 0, 0, 0])
    start = pylsl.local_clock()
    for i in range(20):  # recorded an hour ago; node b measured 4 ms after node a
        sink.handle(output("a", i, 0.01 * i, 5000.0, q))
        sink.handle(output("b", i, 7.0 + 0.01 * i, 5000.0 - 7.0 + 0.004, q))
    _, ta = pull_all(ia, 20, timeout=30)
    _, tb = pull_all(ib, 20, timeout=30)
    assert len(ta) == len(tb) == 20
    assert 0 <= ta[0] - start < 0.5  # now, not an hour ago (a loaded machine may stall a little)
    assert np.allclose(np.diff(ta), 0.01) and np.allclose(tb - ta, 0.004)
    sink.close()


def test_lsl_without_pylsl_says_how_to_get_it(tmp_path):
    """``--lsl`` where pylsl cannot be imported: one line naming the extra, exit 2 (bad usage)."""
    fake = tmp_path / "nolsl" / "pylsl"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError(\"No module named 'pylsl'\")\n")
    env = dict(os.environ, PYTHONPATH=f"{tmp_path / 'nolsl'}{os.pathsep}{REPO}", HOME=str(tmp_path))
    r = subprocess.run([sys.executable, "-m", "hmcs_daemon.cli.main", "run", "--lsl", "--no-rerun",
                        "--duration", "1", "--no-status"], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert 'pip install "hmcs[lsl]"' in r.stderr and len(r.stderr.strip().splitlines()) <= 2, r.stderr


def test_lsl_config_keys(tmp_path):
    from hmcs_daemon import config
    from hmcs_daemon.errors import ConfigError

    base = '[[nodes]]\nname = "a"\ntransport = "lsl://hmcs:pi1::a:samples"\n'
    p = tmp_path / "c.toml"
    p.write_text('host_name = "pi-1"\n' + base + '[outputs.lsl]\nenabled = true\nsamples = true\n'
                 '[outputs.rerun]\nrecording_id = "session7"\n')
    cfg = config.load(p)
    assert cfg.host_name == "pi-1" and cfg.outputs.lsl.enabled and cfg.outputs.lsl.samples
    assert cfg.outputs.rerun.recording_id == "session7" and cfg.nodes[0].transport.startswith("lsl://")
    for text, key in (('host_name = "pi 1"\n' + base, "host_name"),
                      (base + '[outputs.lsl]\nenabled = "yes"\n', r"outputs\.lsl\.enabled"),
                      (base + '[outputs.lsl]\nsample = true\n', r"outputs\.lsl\.sample: unknown key; did you mean 'samples'"),
                      (base.replace("lsl://hmcs:pi1::a:samples", "lsl://"), r"nodes\[0\]\.transport")):
        p.write_text(text)
        with pytest.raises(ConfigError, match=key):
            config.load(p)


def test_run_and_replay_open_the_lsl_output_as_asked(pylsl, tmp_path):
    """``--lsl`` on run (live stamps) and on replay (shifted recorded stamps); host from --host-name, the
    config, or the machine; off unless asked."""
    import argparse

    from hmcs_daemon import config
    from hmcs_daemon.cli.run import add_arguments, host_identity, open_sinks
    from hmcs_daemon.sinks.lsl_api import default_host_name
    from hmcs_daemon.sinks.lsl_sink import LslSink

    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = config.load_demo()
    host = f"w{os.getpid()}"
    for argv, replay in ((["--lsl", "--no-rerun", "--host-name", host], False),
                         (["--lsl", "--lsl-samples", "--no-rerun", "--host-name", host], True)):
        err = io.StringIO()
        sinks = open_sinks(cfg, p.parse_args(argv), err, replay=replay)
        assert f"publishing LSL streams as host '{host}'" in err.getvalue()
        lsl = [s for s in sinks if isinstance(s, LslSink)]
        assert len(lsl) == 1 and lsl[0].replay is replay and lsl[0].host == host
        assert sorted(lsl[0].pushed) == ["forearm", "upper_arm"] and bool(lsl[0]._samples) is ("--lsl-samples" in argv)
        assert any(lsl[0] in getattr(s, "sinks", []) for s in sinks)  # the body tracker feeds it the angles
        for s in sinks:
            s.close()
    assert not [s for s in open_sinks(cfg, p.parse_args(["--no-rerun"]), io.StringIO()) if isinstance(s, LslSink)]
    assert host_identity(cfg, p.parse_args([])) == (default_host_name(), "", "")
    assert host_identity(cfg, p.parse_args(["--recording-id", "s1"])) == (default_host_name(), default_host_name(), "s1")
    assert host_identity(cfg, p.parse_args(["--host-name", "pi1"])) == ("pi1", "pi1", "")
    with pytest.raises(ValueError, match="--host-name"):
        host_identity(cfg, p.parse_args(["--host-name", "pi 1"]))
    with pytest.raises(ValueError, match="--lsl-samples needs --lsl"):
        open_sinks(cfg, p.parse_args(["--no-rerun", "--lsl-samples"]), io.StringIO())
