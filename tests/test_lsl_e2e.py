"""End to end over real liblsl (loopback only): two ``hmcs run`` "hosts" publish, this process resolves
and reads every stream; ``lsl://`` nodes on a third daemon fuse what another host published."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from hmcs_daemon.sinks.lsl_api import source_id
from tests.conftest import REPO

NODES = ("upper_arm", "forearm")


def hmcs(args: list[str], cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO), HOME=str(cwd))
    env.pop("DISPLAY", None)
    return subprocess.Popen([sys.executable, "-m", "hmcs_daemon.cli.main", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) if r[k] else np.nan for r in rows]) for k in rows[0]}


def finish(proc: subprocess.Popen, timeout: float = 60.0) -> str:
    try:
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    return err


@pytest.mark.slow
def test_two_hosts_publish_orientations_at_measurement_time(pylsl, tmp_path):
    """Two daemons with two simulated nodes each: four orientation streams with the right metadata and
    rate, the quaternions the same run wrote to CSV, stamped with the measurement times."""
    tag = f"e2e{os.getpid()}"
    hosts = [f"{tag}a", f"{tag}b"]
    procs = {h: hmcs(["run", "--lsl", "--host-name", h, "--no-rerun", "--csv", "csv", "--no-status",
                      "--duration", "8"], cwd=(tmp_path / h)) for h in hosts if (tmp_path / h).mkdir() is None}
    try:
        inlets = {}
        for h in hosts:
            for node in NODES:
                sid = source_id(h, "", node)
                found = pylsl.resolve_byprop("source_id", sid, minimum=1, timeout=30)
                assert found, f"{sid} not found"
                inlets[(h, node)] = pylsl.StreamInlet(found[0], max_buflen=30)
        got = {k: ([], []) for k in inlets}
        infos = {k: ET.fromstring(inl.info(timeout=10).as_xml()) for k, inl in inlets.items()}
        while any(p.poll() is None for p in procs.values()):
            for k, inl in inlets.items():
                chunk, ts = inl.pull_chunk(timeout=0.0)
                got[k][0].extend(chunk)
                got[k][1].extend(ts)
            time.sleep(0.02)
        for k, inl in inlets.items():  # what was on its way when the daemons stopped
            chunk, ts = inl.pull_chunk(timeout=0.5)
            got[k][0].extend(chunk)
            got[k][1].extend(ts)
    finally:
        errs = {h: finish(p) for h, p in procs.items()}
    offset = pylsl.local_clock() - time.monotonic()  # LSL's clock against the daemons' monotonic clock
    for (h, node), info in infos.items():
        assert info.findtext("name") == f"{h}/{node}" and info.findtext("type") == "MoCap"
        assert info.findtext("source_id") == f"hmcs:{h}::{node}"
        assert float(info.findtext("nominal_srate")) == 100.0 and info.findtext("channel_count") == "4"
        assert [c.findtext("label") for c in info.find("desc/channels")] == ["qw", "qx", "qy", "qz"]
        assert info.findtext("desc/hmcs/node") == node and info.findtext("desc/hmcs/segment") == node
        assert info.findtext("desc/hmcs/filter") == "ahf" and info.findtext("desc/hmcs/host") == h
        assert f"as host '{h}'" in errs[h]
    for (h, node), (rows, ts) in got.items():
        q, ts = np.array(rows), np.array(ts)
        assert len(ts) > 300, (h, node, len(ts))
        c = read_csv(tmp_path / h / "csv" / f"{node}.csv")
        # every LSL sample is a CSV row: same mapped time, same segment orientation (float32)
        t_lsl_of_row = c["t_host_mapped"] + offset
        idx = np.searchsorted(t_lsl_of_row, ts)
        idx = np.clip(idx, 1, len(t_lsl_of_row) - 1)
        idx = np.where(np.abs(t_lsl_of_row[idx - 1] - ts) < np.abs(t_lsl_of_row[idx] - ts), idx - 1, idx)
        assert np.max(np.abs(t_lsl_of_row[idx] - ts)) < 1e-4
        want = np.stack([c["sw"], c["sx"], c["sy"], c["sz"]], axis=1)[idx]
        assert np.max(np.abs(q - want)) <= 1e-6
        rate = (len(ts) - 1) / (ts[-1] - ts[0])
        assert abs(rate - 100.0) < 1.0, rate
        # measurement time: the simulator writes frame i at t0 + i/rate, which the earliest arrival
        # relative to its device time bounds from above (pty delivery adds only delay)
        truth = c["t_dev"][idx] + np.min(c["t_host"] - c["t_dev"]) + offset
        err_ms = np.abs(ts - truth) * 1e3
        assert np.percentile(err_ms, 99) < 5.0, (h, node, np.percentile(err_ms, [50, 99, 100]))
        print(f"{h}/{node}: {len(ts)} samples, timestamp - measurement time: median {np.median(err_ms):.2f} ms, "
              f"p99 {np.percentile(err_ms, 99):.2f} ms, max {np.max(err_ms):.2f} ms")


B_CONFIG = """\
[filter]
name = "ahf"
sample_rate = 100.0

[[nodes]]
name = "upper_arm"
transport = "lsl://hmcs:{host}::upper_arm:samples"
[nodes.ranges]
accel_g = 4

[[nodes]]
name = "forearm"
transport = "lsl://hmcs:{host}::forearm:samples"
[nodes.ranges]
accel_g = 4

[outputs.rerun]
mode = "off"
"""


def angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    d = np.abs(np.sum(q1 * q2, axis=1)) / (np.linalg.norm(q1, axis=1) * np.linalg.norm(q2, axis=1))
    return np.degrees(2 * np.arccos(np.clip(d, -1.0, 1.0)))


@pytest.mark.slow
def test_lsl_input_fuses_what_another_host_published(pylsl, tmp_path):
    """Host A reads two simulated nodes and publishes their samples; host B reads them as lsl:// nodes
    and fuses them itself: its orientations equal a direct run of the same pipeline on A's samples from
    B's first sample on (within 0.1 deg; in fact exactly), its samples carry
    A's measurement times, and losing A's streams is a lost link B counts."""
    host = f"src{os.getpid()}"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "b.toml").write_text(B_CONFIG.format(host=host))
    a = hmcs(["run", "--lsl", "--lsl-samples", "--host-name", host, "--no-rerun", "--csv", "csv", "--no-status",
              "--duration", "12"], cwd=tmp_path / "a")
    b = hmcs(["-v", "run", "b.toml", "--csv", "csv", "--no-status", "--duration", "14"], cwd=tmp_path / "b")
    finish(a)
    err_b = finish(b)
    for node in NODES:
        ca = read_csv(tmp_path / "a" / "csv" / f"{node}.csv")
        cb = read_csv(tmp_path / "b" / "csv" / f"{node}.csv")
        assert len(cb["t_dev"]) > 500, (node, len(cb["t_dev"]), err_b[-2000:])
        ia = {t: i for i, t in enumerate(ca["t_dev"])}
        pairs = [(ia[t], j) for j, t in enumerate(cb["t_dev"]) if t in ia]
        assert len(pairs) == len(cb["t_dev"])  # every sample B fused is one A measured
        ja, jb = np.array(pairs).T
        assert np.array_equal(ca["seq"][ja], cb["seq"][jb])
        # B's host times are A's measurement times, through LSL's clock correction
        assert np.percentile(np.abs(cb["t_host"][jb] - ca["t_host_mapped"][ja]), 99) < 1e-3
        # the direct run: the same pipeline fed A's samples (its CSV) from B's first sample on
        from drivers.sample import Sample
        from hmcs_daemon import config
        from hmcs_daemon.pipeline import pipeline_from_config

        cfg = config.load(tmp_path / "b" / "b.toml")
        pipe = pipeline_from_config(cfg.node(node), cfg)
        direct = []
        for i, j in zip(ja, jb):
            mag = np.array([ca["mx"][i], ca["my"][i], ca["mz"][i]])
            out = pipe.process(Sample(0, int(ca["seq"][i]), float(ca["t_dev"][i]), float(cb["t_host"][j]),
                                      np.array([ca["gx"][i], ca["gy"][i], ca["gz"][i]]),
                                      np.array([ca["ax"][i], ca["ay"][i], ca["az"][i]]),
                                      None if np.isnan(mag).any() else mag))
            direct.append(out.q_sensor)
        qb = np.stack([cb[k] for k in ("qw", "qx", "qy", "qz")], axis=1)[jb]
        ang = angle_deg(np.array(direct), qb)
        assert np.max(ang) < 0.1, (node, np.percentile(ang, [50, 99, 100]))
        print(f"{node}: {len(jb)} samples over LSL, largest difference from the direct run {np.max(ang):.2e} deg")
    assert "link lost" in err_b or "cannot open" in err_b  # A went away before B stopped
