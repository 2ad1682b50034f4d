"""BodyTracker: segments paired by measurement time, whatever order the fusion worker delivers them in."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sample import Sample
from hmcs_daemon.body.joints import elbow_angles
from hmcs_daemon.body.skeleton import load_body
from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.pipeline import BodyTracker
from hmcs_daemon.sinks.base import NodeOutput, Sink

RATE = 100.0
FORWARD = "+y"
BODY = load_body("arm")
# the two nodes' device clocks differ; both map onto the host clock
DEV_OFFSET = {"upper_arm": 0.0, "forearm": 1234.5}
HOST_OFFSET = 50.0


class Skel(Sink):
    def __init__(self):
        self.calls = []

    def handle(self, out):
        pass

    def handle_skeleton(self, t_dev, joints, angles):
        if "elbow.flexion" in angles:  # before the forearm's first output the body has no elbow
            self.calls.append((t_dev, angles))


def q_true(seg: str, t: float) -> np.ndarray:
    """Segment orientation at host time ``t``: both segments swing fast (flexion about 300 deg/s)."""
    base = BODY.calibration_pose(seg, "npose", FORWARD)
    if seg == "upper_arm":
        return Q.multiply(Q.from_axis_angle(np.array([1.0, 0, 0]), 0.6 * np.sin(2.0 * t)), base)
    swing = 0.6 * np.sin(2.0 * t) - 0.8 - 0.8 * np.sin(6.0 * t)
    return Q.multiply(Q.from_axis_angle(np.array([1.0, 0, 0]), swing), base)


def output(node: str, t: float, mapped: bool = True) -> NodeOutput:
    q = q_true(node, t)
    s = Sample(node_id=1, seq=0, t_dev=t + DEV_OFFSET[node], t_host=t + HOST_OFFSET + 0.02,
               gyr=np.zeros(3), acc=np.array([0, 0, 9.81]), mag=None)
    if mapped:
        s.extra["t_host_mapped"] = t + HOST_OFFSET
    return NodeOutput(node=node, segment=node, sample=s, q_sensor=q, q_segment=q, euler_deg=np.zeros(3),
                      counters={"aligned": 1})


def truth_flexion(t: float) -> float:
    return float(elbow_angles(q_true("upper_arm", t), q_true("forearm", t), "right")["flexion"])


def interleaved(skew: int, fore_phase: float = 0.0, n: int = 300):
    """Both nodes' outputs in delivery order: the forearm's ``skew`` samples behind (negative: ahead),
    delivered in bursts of 4 as a shared fusion worker does; its samples ``fore_phase`` of a period late."""
    up = [("upper_arm", i / RATE) for i in range(n)]
    fo = [("forearm", (i + fore_phase) / RATE) for i in range(n)]
    order = []
    for i in range(0, n, 4):
        a, b = up[i:i + 4], fo[max(i - skew, 0):max(i + 4 - skew, 0)] if skew >= 0 else fo[i:i + 4 - skew]
        order += a + b if skew >= 0 else b + a
    seen = set()
    return [x for x in order if not (x in seen or seen.add(x))]


@pytest.mark.parametrize("skew", [5, -5])
def test_joint_angle_is_the_truth_at_the_pace_sample_despite_delivery_skew(skew):
    skel = Skel()
    tr = BodyTracker(BODY, [skel], pace_node="upper_arm", forward=FORWARD)
    for node, t in interleaved(skew):
        tr.handle(output(node, t))
    assert len(skel.calls) > 60
    stamps = np.array([c[0] for c in skel.calls])
    assert np.all(np.diff(stamps) >= tr.period_s - 1e-9)  # the pace node's device times, a period apart
    t_host = stamps - DEV_OFFSET["upper_arm"]
    got = np.array([c[1]["elbow.flexion"] for c in skel.calls])
    truth = np.array([truth_flexion(t) for t in t_host])
    assert np.ptp(truth) > 60
    assert np.abs(got - truth).max() < 1e-6
    # pairing with whatever the other segment delivered last would be degrees off at this speed
    lagged = np.array([truth_flexion(t) for t in t_host - 0.05])
    assert np.abs(lagged - truth).max() > 5.0


def test_samples_between_the_pace_samples_are_interpolated():
    skel = Skel()
    tr = BodyTracker(BODY, [skel], pace_node="upper_arm", forward=FORWARD)
    for node, t in interleaved(3, fore_phase=0.5):
        tr.handle(output(node, t))
    t_host = np.array([c[0] for c in skel.calls]) - DEV_OFFSET["upper_arm"]
    got = np.array([c[1]["elbow.flexion"] for c in skel.calls])
    truth = np.array([truth_flexion(t) for t in t_host])
    assert len(got) > 60 and np.abs(got - truth).max() < 0.1  # nearest sample alone: up to 1.5 deg


def test_device_time_used_without_a_clock_mapping(monkeypatch):
    # no t_host_mapped (as when outputs come from elsewhere than NodePipeline): pairing on device time,
    # right when the nodes share one clock
    monkeypatch.setitem(DEV_OFFSET, "forearm", 0.0)
    skel = Skel()
    tr = BodyTracker(BODY, [skel], pace_node="upper_arm", forward=FORWARD)
    for node, t in interleaved(5):
        tr.handle(output(node, t, mapped=False))
    t_dev = np.array([c[0] for c in skel.calls])
    got = np.array([c[1]["elbow.flexion"] for c in skel.calls])
    assert len(got) > 60 and np.abs(got - [truth_flexion(t) for t in t_dev]).max() < 1e-6


def test_a_node_that_stops_is_not_waited_for():
    skel = Skel()
    tr = BodyTracker(BODY, [skel], pace_node="upper_arm", forward=FORWARD, history_s=0.2)
    for node, t in interleaved(0):
        if node == "upper_arm" or t < 1.0:
            tr.handle(output(node, t))
    stamps = np.array([c[0] for c in skel.calls])
    assert stamps.max() > 2.9  # the forearm stopped at 1 s; the skeleton goes on with its last pose
    with pytest.raises(ValueError):
        BodyTracker(BODY, [skel], history_s=0)
    with pytest.raises(ValueError, match="time_base"):
        BodyTracker(BODY, [skel], time_base="wall")


def test_device_time_base_ignores_a_mapping_that_cannot_follow(monkeypatch):
    # nodes on one shared clock, whose host mapping is off per node (a clock running faster than real
    # time, as simulated nodes in tests): time_base="device" pairs on the shared clock
    monkeypatch.setitem(DEV_OFFSET, "forearm", 0.0)
    skel = Skel()
    tr = BodyTracker(BODY, [skel], pace_node="upper_arm", forward=FORWARD, time_base="device")
    for node, t in interleaved(5):
        out = output(node, t)
        out.sample.extra["t_host_mapped"] += 0.05 if node == "forearm" else 0.0  # a wrong mapping
        tr.handle(out)
    t_dev = np.array([c[0] for c in skel.calls])
    got = np.array([c[1]["elbow.flexion"] for c in skel.calls])
    assert len(got) > 60 and np.abs(got - [truth_flexion(t) for t in t_dev]).max() < 1e-6


def test_a_pace_node_far_behind_still_pairs_with_the_segment_ahead_of_it():
    """A fast replay: the forearm's outputs run more than ``history_s`` ahead of the pace node's (both
    delivered at once); the forearm's history must keep what the pace node's samples pair with."""
    skel = Skel()
    tr = BodyTracker(BODY, [skel], pace_node="upper_arm", forward=FORWARD, history_s=0.2)
    order = interleaved(-80)  # the forearm 0.8 s ahead
    for node, t in order:
        tr.handle(output(node, t))
    t_host = np.array([c[0] for c in skel.calls]) - DEV_OFFSET["upper_arm"]
    got = np.array([c[1]["elbow.flexion"] for c in skel.calls])
    truth = np.array([truth_flexion(t) for t in t_host])
    assert len(got) > 60 and np.ptp(truth) > 60
    assert np.abs(got - truth).max() < 1e-6


def test_a_replay_waits_for_a_segment_seconds_behind(tmp_path):
    """``hmcs replay``'s trackers keep REPLAY_HISTORY_S: a segment 2 s of device time behind the pace
    node (a fast replay) is waited for and paired at the pace sample's time, not taken for stopped."""
    from hmcs_daemon.pipeline import REPLAY_HISTORY_S

    skel = Skel()
    tr = BodyTracker(BODY, [skel], pace_node="upper_arm", forward=FORWARD, history_s=REPLAY_HISTORY_S)
    order = interleaved(200, n=500)  # the forearm 2 s behind, once both have started
    order.remove(("forearm", 0.0))
    for node, t in [("forearm", 0.0)] + order:
        tr.handle(output(node, t))
    t_host = np.array([c[0] for c in skel.calls]) - DEV_OFFSET["upper_arm"]
    got = np.array([c[1]["elbow.flexion"] for c in skel.calls])
    truth = np.array([truth_flexion(t) for t in t_host])
    assert len(got) > 60 and np.abs(got - truth).max() < 1e-6
