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
from tests.waiting import wait_for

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


def wait_until(condition, what: str, guard_s: float = 90.0) -> None:
    """Wait for ``condition()``; fail naming ``what`` if the hang guard runs out."""
    assert wait_for(condition, guard_s, poll=0.05), f"gave up waiting for {what}"


def device_span(lst: "ListSink", name: str) -> float:
    """Seconds of device time the node's outputs cover so far."""
    outs = lst.by_node(name)
    return outs[-1].sample.t_dev - outs[0].sample.t_dev if len(outs) > 1 else 0.0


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


CONVERGENCE_S = 10.0  # every scenario rests this long first (hmcs_daemon.simulator.scenarios)

#: bounds on the fused orientation error against the truth after the 10 s convergence window, motion
#: included (degrees). From the offline accuracy benchmark (docs/accuracy.md, AHF defaults): arm_swing
#: total RMSE 2.82 (upper arm) and 1.65 (forearm) pooled over seeds 0-2, slow_rotation 0.13; the live
#: run must also stay within RELATIVE_MARGIN of the same filter run offline on the same samples.
BOUNDS = {"arm_swing": (3.5, 8.0), "slow_rotation": (0.5, 1.5)}  # (RMSE, max)
RELATIVE_MARGIN = 0.3  # deg of RMSE


def offline_error(cfg, node, trace, t_end: float) -> tuple[float, float]:
    """RMSE and max (deg) of the node's filter run offline over the whole trace from its first sample,
    as the accuracy benchmark runs it, over the convergence window's end to ``t_end`` (device time)."""
    f = base.create(cfg.filter.name, sample_rate=cfg.filter.sample_rate, **config.node_filter_params(cfg, node))
    q = f.update_batch(trace.gyr, trace.acc, trace.mag)
    err = np.degrees(Q.angle_between(q, trace.q))
    span = (trace.t >= CONVERGENCE_S) & (trace.t <= t_end)
    return float(np.sqrt(np.mean(err[span] ** 2))), float(err[span].max())


def test_three_nodes_fused_saved_to_rrd_match_truth(tmp_path):
    """Every node's orientation, read back from the .rrd, against the simulator's truth over the whole
    run after the convergence window: the arm swings for about 25 s of it."""
    from hmcs_daemon.sinks.rerun import RerunSink
    from hmcs_daemon.sinks.rerun.rrd import verify_rrd
    from tests.rrd_reader import read_rrd

    cfg = make_config(tmp_path)
    rrd_path = tmp_path / "e2e.rrd"
    sink = RerunSink(save=rrd_path, nodes=[n.name for n in cfg.nodes])
    lst = ListSink()
    server, sup = start(cfg, [sink, lst], server_kw={"speed": 6.0})
    # 32 s of simulated time: 10 s rest, then motion
    wait_until(lambda: all(device_span(lst, n.name) >= 32.0 for n in cfg.nodes), "32 s of data from every node")
    sup.stop()
    server.stop()
    assert verify_rrd(rrd_path) is None  # complete: every message reads back
    got = read_rrd(rrd_path).orientations()
    assert sorted(got) == sorted(n.name for n in cfg.nodes)
    for n, (_, _, _, scenario) in zip(cfg.nodes, NODES):
        t, q = got[n.name]
        assert len(t) > 3000, n.name  # about 3600 samples each
        assert len(t) == len(lst.by_node(n.name))
        assert contiguous([o.sample.seq for o in lst.by_node(n.name)]), n.name
        # the rrd holds exactly what the pipeline produced (float32 storage)
        mine = np.array([o.q_sensor for o in lst.by_node(n.name)])
        assert np.allclose(np.abs(np.sum(q * mine, axis=1)), 1.0, atol=1e-5)
        trace = server.truth(n.name)
        j = truth_index(trace, t)
        assert np.all(np.diff(j) == 1)  # one pass of the scenario, no sample missing
        err = np.degrees(Q.angle_between(q, trace.q[j]))
        after = trace.t[j] >= CONVERGENCE_S
        assert trace.t[j][-1] > 30.0
        rmse, worst = float(np.sqrt(np.mean(err[after] ** 2))), float(err[after].max())
        off_rmse, off_max = offline_error(cfg, n, trace, trace.t[j][-1])
        print(f"{n.name}: live RMSE {rmse:.2f} max {worst:.2f} deg; offline RMSE {off_rmse:.2f} max {off_max:.2f}")
        max_rmse, max_err = BOUNDS[scenario]
        assert rmse < max_rmse and worst < max_err, (n.name, rmse, worst)
        assert rmse < off_rmse + RELATIVE_MARGIN, (n.name, rmse, off_rmse)
        # and sample by sample it is what the same filter gives offline on the same measurements, so
        # the daemon adds no error of its own (timing, gaps, decoding)
        ref = base.create(cfg.filter.name, sample_rate=cfg.filter.sample_rate, **config.node_filter_params(cfg, n))
        dts = np.concatenate([[np.nan], np.diff(t)])
        q_ref = ref.update_batch(trace.gyr[j], trace.acc[j], trace.mag[j], dts)
        assert np.degrees(Q.angle_between(q, q_ref)).max() < 0.05, n.name
        st = sup.node_health[n.name]
        assert st.drops == 0 and st.pipeline_errors == 0 and not sup.failed_outputs


def test_truth_index_follows_a_looping_server():
    """Past the end of the scenario the server starts it again with device time running on: the
    truth index wraps with it."""
    from drivers.formats import create_decoder
    from hmcs_daemon.simulator import simulate

    trace = simulate("static", duration=15.0, seed=0).nodes["node"]
    server = SimulatedNodeServer([NodeSpec("node", 1, "static")], duration=15.0)
    n = len(trace)
    for i in (0, 5, n - 1, n, n + 7, 3 * n + 2):
        frame = server._frame("node", i)
        (sample,) = create_decoder("hmcs").feed(frame, 0.0)
        assert truth_index(trace, np.array([sample.t_dev]))[0] == i % n
        assert np.array_equal(sample.gyr, trace.gyr[i % n])


def test_dropped_link_reconnects_while_others_lose_nothing(tmp_path):
    cfg = make_config(tmp_path)
    lst = ListSink()
    server, sup = start(cfg, [lst], watchdog_s=0.5)
    wait_until(lambda: all(len(lst.by_node(n.name)) >= 100 for n in cfg.nodes), "every node streaming")
    server.drop("forearm", 1.5)  # the pty closes; it reopens at the same path after 1.5 s
    wait_until(lambda: sup.link_health["forearm"].reconnects >= 1 and device_span(lst, "forearm") > 3.6
               and all(len(lst.by_node(n)) > 450 for n in ("upper_arm", "sensor3")),
               "forearm back after the drop")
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
    wait_until(lambda: sup.link_health["upper_arm"].decoder_stats["bytes_discarded"] > 0
               and all(len(lst.by_node(n)) > 260 for n in ("forearm", "sensor3")), "garbage discarded")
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


#: the simulator's segment frame (x right, y forward, z up along the segment) to the body model's
#: (X forward, Y up, Z right): q_body = q_sim * SIM_TO_BODY
SIM_TO_BODY = Q.from_matrix(np.column_stack(([0, 1, 0], [0, 0, 1], [1, 0, 0])))


def test_demo_aligns_at_startup_and_draws_the_arm_as_simulated(tmp_path):
    """The embedded demo, out of the box: the simulated wearer (arm_demo) faces North and holds the
    N-pose while each node finds its mounting from the window the demo config names; from then on,
    through 20 s of swinging, every segment's orientation is the simulated segment's and the elbow
    flexion logged to Rerun is the simulated joint angle within issue 6's 2 degrees RMS."""
    from hmcs_daemon.body.skeleton import load_body
    from hmcs_daemon.pipeline import BodyTracker
    from hmcs_daemon.sinks.rerun import RerunSink
    from tests.rrd_reader import read_rrd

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
    # the simulated nodes share one device clock and run 5x faster than real time here, which no host
    # mapping can follow: pair them on that clock
    tracker = BodyTracker(body, [skel], pace_node="upper_arm", forward=cfg.body.forward, time_base="device")
    rrd_path = tmp_path / "demo.rrd"
    rr_sink = RerunSink(save=rrd_path, nodes=[n.name for n in cfg.nodes], bones=tracker.bones())
    tracker.sinks.append(rr_sink)
    server, sup = start(cfg, [lst, rr_sink, tracker], server_kw={"speed": 5.0})
    # 30 s of simulated time: the N-pose until 10 s, then the swing
    wait_until(lambda: all(device_span(lst, n.name) >= 30.5 for n in cfg.nodes), "30 s of the demo")
    sup.stop()
    server.stop()
    run = server.result("upper_arm")
    for n in cfg.nodes:
        outs = lst.by_node(n.name)
        flags = np.array([o.counters["aligned"] for o in outs])
        assert flags[0] == 0 and flags[-1] == 1 and np.all(np.diff(flags) >= 0)
        t_aligned = outs[int(np.argmax(flags))].sample.t_dev - outs[0].sample.t_dev
        assert cfg.body.align_window_s[1] <= t_aligned < cfg.body.align_window_s[1] + 0.1
        aligned = [o for o in outs if o.counters["aligned"]]
        trace = server.truth(n.name)
        j = truth_index(trace, np.array([o.sample.t_dev for o in aligned]))
        assert trace.t[j][-1] > 28.0
        got = np.array([o.q_segment for o in aligned])
        # at rest the segments stand in the body model's N-pose...
        rest = trace.t[j] < CONVERGENCE_S
        npose = body.calibration_pose(n.segment, "npose", cfg.body.forward)
        assert rest.sum() > 300 and np.degrees(Q.angle_between(got[rest], npose)).max() < 2.0, n.name
        # ...and throughout they are the simulated segments (the sensors' error plus the alignment's)
        err = np.degrees(Q.angle_between(got, Q.multiply(trace.segment_q[j], SIM_TO_BODY)))
        moving = ~rest
        rmse = float(np.sqrt(np.mean(err[moving] ** 2)))
        print(f"{n.name}: segment RMSE {rmse:.2f} max {err[moving].max():.2f} deg while swinging")
        assert rmse < 2.5 and err[moving].max() < 6.0, (n.name, rmse, err[moving].max())
    # the elbow flexion of the demo's two segments, paired by device time, against the simulated joint
    # angle: issue 6's target
    from hmcs_daemon.body.joints import elbow_angles

    seg = {n.name: {o.sample.t_dev: o.q_segment for o in lst.by_node(n.name) if o.counters["aligned"]}
           for n in cfg.nodes}
    both = np.array(sorted(set(seg["upper_arm"]) & set(seg["forearm"])))
    k = np.rint(both * run.rate).astype(int)
    flex = elbow_angles(np.array([seg["upper_arm"][x] for x in both]),
                        np.array([seg["forearm"][x] for x in both]), "right")["flexion"]
    truth = np.degrees(run.extra["elbow_angle"][k])
    moving = run.t[k] >= CONVERGENCE_S
    assert moving.sum() > 1500 and truth[moving].max() - truth[moving].min() > 60  # the arm really moves
    rms = float(np.sqrt(np.mean((flex[moving] - truth[moving]) ** 2)))
    print(f"elbow flexion RMS error {rms:.2f} deg (truth {truth[moving].min():.0f}..{truth[moving].max():.0f})")
    assert rms < 2.0
    assert np.abs(flex[~moving] - truth[~moving]).max() < 2.0  # straight in the N-pose
    # the elbow flexion logged to Rerun: the body tracker pairs the segments by their (host-mapped)
    # measurement time, not by which output the fusion worker happened to deliver last, so the logged
    # values meet the same target against the simulated angle at their time stamps
    rrd = read_rrd(rrd_path)
    t, elbow_angles = rrd.scalars("/joints/elbow")  # one entity per joint, a series per angle
    flexion = elbow_angles[:, rrd.static("/joints/elbow")["SeriesLines:names"].index("elbow flexion")]
    k = np.rint(t * run.rate).astype(int)
    elbow = np.degrees(run.extra["elbow_angle"])
    moving = run.t[k] >= CONVERGENCE_S
    assert moving.sum() > 400
    rms_rrd = float(np.sqrt(np.mean((flexion[moving] - elbow[k][moving]) ** 2)))
    print(f"elbow flexion in the .rrd: RMS error {rms_rrd:.2f} deg")
    assert rms_rrd < 2.0
    assert np.abs(flexion[~moving] - elbow[k][~moving]).max() < 2.0
    t_dev, joints, angles = skel.calls[int(np.argmin(np.abs(np.array([c[0] for c in skel.calls]) - 5.0)))]
    # in the N-pose the arm hangs straight down from the shoulder
    assert np.allclose(joints["forearm"], joints["upper_arm"] + [0, 0, -0.32], atol=0.02)
