"""End to end through pseudo-terminals: simulated nodes -> real serial transport -> decoder -> AHF -> sinks.

The simulator serves each node on its own pty exactly as a Bluetooth node appears on /dev/rfcommN;
the daemon's supervisor reads them with the real serial transport. Orientations are read back from
the saved ``.rrd`` and checked against the simulator's truth.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from hmcs_daemon import config
from hmcs_daemon.fusion import base
from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.pipeline import pipeline_from_config
from hmcs_daemon.sinks.base import Sink
from hmcs_daemon.simulator.serve import NodeSpec, SimulatedNodeServer
from hmcs_daemon.supervisor import Supervisor, links_from_config

pytest.importorskip("serial")

#: (name, node id, simulated role, scenario)
NODES = [("upper_arm", 1, "upper_arm", "arm_swing"), ("forearm", 2, "forearm", "arm_swing"),
         ("sensor3", 3, "node", "slow_rotation")]


def make_config(tmp_path: Path, nodes=NODES) -> config.Config:
    text = '[filter]\nname = "ahf"\n'
    for name, nid, role, scen in nodes:
        text += f'[[nodes]]\nname = "{name}"\ntransport = "sim://{role}?scenario={scen}"\nnode_id = {nid}\n'
    p = tmp_path / "e2e.toml"
    p.write_text(text)
    return config.load(p, cwd=tmp_path)


class ListSink(Sink):
    def __init__(self):
        self.outputs = []

    def handle(self, out):
        self.outputs.append(out)

    def by_node(self, name):
        return [o for o in self.outputs if o.node == name]


def start(cfg, sinks, server_kw=None, **sup_kw):
    specs = [NodeSpec.from_url(n.transport, name=n.name, node_id=n.node_id) for n in cfg.nodes]
    server = SimulatedNodeServer(specs, **(server_kw or {}))
    urls = server.start()
    pipes = {n.name: pipeline_from_config(n, cfg) for n in cfg.nodes}
    sup_kw.setdefault("backoff_initial_s", 0.1)
    sup_kw.setdefault("backoff_max_s", 0.4)
    sup = Supervisor(links_from_config(cfg, urls), pipes, sinks, **sup_kw)
    sup.start()
    return server, sup


def truth_index(trace, t_dev: np.ndarray) -> np.ndarray:
    """Index into the (looping) trace of each sample's device time."""
    i = np.rint((t_dev * 1e6 - float(trace.t_dev_us[0])) * trace.rate / 1e6).astype(int)
    return i % len(trace.t)


def contiguous(seqs) -> bool:
    d = np.diff(np.asarray(seqs, dtype=np.int64)) % 65536
    return bool(np.all(d == 1))


def test_three_nodes_fused_saved_to_rrd_match_truth(tmp_path):
    from hmcs_daemon.sinks.rerun_sink import RerunSink
    from tests.rrd_reader import has_footer, read_rrd

    cfg = make_config(tmp_path)
    rrd_path = tmp_path / "e2e.rrd"
    sink = RerunSink(save=rrd_path, nodes=[n.name for n in cfg.nodes])
    lst = ListSink()
    server, sup = start(cfg, [sink, lst], server_kw={"speed": 2.0})
    time.sleep(6.0)  # 12 s of simulated motion
    sup.stop()
    server.stop()
    assert has_footer(rrd_path)
    got = read_rrd(rrd_path).orientations()
    assert sorted(got) == sorted(n.name for n in cfg.nodes)
    for n in cfg.nodes:
        t, q = got[n.name]
        assert len(t) > 1000, n.name  # about 1200 samples each
        assert len(t) == len(lst.by_node(n.name))
        # the rrd holds exactly what the pipeline produced (float32 storage)
        mine = np.array([o.q_sensor for o in lst.by_node(n.name)])
        assert np.allclose(np.abs(np.sum(q * mine, axis=1)), 1.0, atol=1e-5)
        trace = server.truth(n.name)
        j = truth_index(trace, t)
        err = np.degrees(Q.angle_between(q, trace.q[j]))
        # at rest (the scenarios start still for several seconds) the fused orientation is the truth
        rest = (trace.t[j] > 1.0) & (trace.t[j] < 4.5)
        assert rest.sum() > 200 and np.percentile(err[rest], 99) < 2.0, (n.name, np.percentile(err[rest], 99))
        # in motion it is exactly what the same filter gives offline on the same measurements, so the
        # daemon adds no error of its own (timing, gaps, decoding) to the filter's
        ref = base.create(cfg.filter.name, sample_rate=cfg.filter.sample_rate)
        dts = np.concatenate([[np.nan], np.diff(t)])
        q_ref = ref.update_batch(trace.gyr[j], trace.acc[j], trace.mag[j], dts)
        assert np.degrees(Q.angle_between(q, q_ref)).max() < 0.05, n.name
        st = sup.node_health[n.name]
        assert st.drops == 0 and st.pipeline_errors == 0 and st.sink_errors == 0


def test_dropped_link_reconnects_while_others_lose_nothing(tmp_path):
    cfg = make_config(tmp_path)
    lst = ListSink()
    server, sup = start(cfg, [lst], watchdog_s=0.5)
    time.sleep(1.5)
    server.drop("forearm", 1.5)  # the pty closes; it reopens at the same path after 1.5 s
    time.sleep(3.0)
    sup.stop()
    server.stop()
    assert sup.link_health["forearm"].reconnects >= 1
    fore = lst.by_node("forearm")
    assert max(o.sample.t_dev for o in fore) - fore[0].sample.t_dev > 3.5  # data after the reconnect
    assert any(o.counters.get("reinit") for o in fore) or fore[-1].counters["reinits"] >= 1
    for name in ("upper_arm", "sensor3"):
        outs = lst.by_node(name)
        assert len(outs) > 400
        assert contiguous([o.sample.seq for o in outs]), name
        assert sup.link_health[name].reconnects == 0
        assert sup.node_health[name].drops == 0 and outs[-1].counters["lost"] == 0


def test_garbage_on_one_link_harms_no_other(tmp_path):
    cfg = make_config(tmp_path)
    lst = ListSink()
    server, sup = start(cfg, [lst])
    for _ in range(10):
        time.sleep(0.25)
        server.inject_garbage("upper_arm", 300)
    time.sleep(0.5)
    sup.stop()
    server.stop()
    up = sup.link_health["upper_arm"].decoder_stats
    assert up["bytes_discarded"] > 0
    # garbage goes between frames: every intact frame still arrives
    ups = lst.by_node("upper_arm")
    assert contiguous([o.sample.seq for o in ups])
    for name in ("forearm", "sensor3"):
        ds = sup.link_health[name].decoder_stats
        assert ds["crc_errors"] == 0 and ds["bytes_discarded"] == 0 and ds["resyncs"] == 0
        outs = lst.by_node(name)
        assert len(outs) > 250 and contiguous([o.sample.seq for o in outs])


def test_demo_aligns_at_startup_and_drives_the_arm(tmp_path):
    """The embedded demo: both nodes find their mounting from the pose held at start-up (the body
    model's N-pose, which the simulated wearer holds to within about 20 degrees); from then on their
    segments stand in that pose while the wearer rests, and the skeleton hangs from the shoulder."""
    from hmcs_daemon.body.skeleton import load_body
    from hmcs_daemon.pipeline import BodyTracker

    cfg = config.load_demo(cwd=tmp_path)
    lst = ListSink()

    class Skel(Sink):
        def __init__(self):
            self.calls = []

        def handle(self, out):
            pass

        def handle_skeleton(self, t_dev, joints, angles):
            self.calls.append((t_dev, joints, angles))

    skel = Skel()
    body = load_body(cfg.body.model)
    tracker = BodyTracker(body, [skel], pace_node="upper_arm", forward=cfg.body.forward)
    server, sup = start(cfg, [lst, tracker], server_kw={"speed": 2.0})
    time.sleep(5.0)  # 10 s of simulated time, the wearer at rest
    sup.stop()
    server.stop()
    for name in ("upper_arm", "forearm"):
        outs = lst.by_node(name)
        flags = np.array([o.counters["aligned"] for o in outs])
        assert flags[0] == 0 and flags[-1] == 1 and np.all(np.diff(flags) >= 0)
        t_aligned = outs[int(np.argmax(flags))].sample.t_dev - outs[0].sample.t_dev
        assert cfg.body.align_window_s[1] <= t_aligned < cfg.body.align_window_s[1] + 0.1
        aligned = [o for o in outs if o.counters["aligned"]]
        assert len(aligned) > 200
        npose = body.calibration_pose(cfg.nodes[0].segment, "npose", cfg.body.forward)
        got = np.array([o.q_segment for o in aligned])
        assert np.degrees(Q.angle_between(got, npose)).max() < 2.0, name
    assert len(skel.calls) > 50
    t, joints, angles = skel.calls[-1]
    # arm hanging straight down from the shoulder: elbow below the shoulder by the upper arm's length
    assert np.allclose(joints["forearm"], joints["upper_arm"] + [0, 0, -0.32], atol=0.02)
    assert abs(angles["elbow.flexion"]) < 3.0
