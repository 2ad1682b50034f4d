"""Shared helpers of the export tests: a simulated arm recording, the config that exports it, and an
OpenSim arm model built in code."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hmcs_daemon.fusion import quaternion as Q

#: the simulator's segment frame (x right, y forward, z up along the segment) to the body model's
#: (X forward, Y up, Z right): q_body = q_sim * SIM_TO_BODY
SIM_TO_BODY = Q.from_matrix(np.column_stack(([0, 1, 0], [0, 0, 1], [1, 0, 0])))

ARM_CONFIG = """
[filter]
name = "ahf"
sample_rate = 100.0

[[nodes]]
name = "upper_arm"
transport = "sim://upper_arm?scenario=arm_demo"
node_id = 1
segment = "upper_arm"
[nodes.ranges]
gyro_dps = 2000
accel_g = 4
mag_gain = 1

[[nodes]]
name = "forearm"
transport = "sim://forearm?scenario=arm_demo"
node_id = 2
segment = "forearm"
[nodes.ranges]
gyro_dps = 2000
accel_g = 4
mag_gain = 1

[outputs.rerun]
mode = "off"

[body]
model = "arm"
align_window_s = [2.0, 4.0]
pose = "npose"
forward = "+y"
subject_yaw_deg = 90.0
"""


def simulate_arm(folder: Path, duration: float = 24.0, seed: int = 0):
    """``hmcs simulate arm_demo`` into ``folder`` plus the config; ``(SimResult, config path)``."""
    from hmcs_daemon.simulator.recording import write_recording
    from hmcs_daemon.simulator.scenarios import simulate

    result = simulate("arm_demo", duration=duration, seed=seed)
    write_recording(result, folder)
    cfg = folder / "arm.toml"
    cfg.write_text(ARM_CONFIG)
    return result, cfg


def truth_at(result, t: np.ndarray, name: str) -> np.ndarray:
    """The simulated value ``name`` ("elbow_deg" or a node's segment orientation in body frames) at device times ``t``."""
    tr = next(iter(result.nodes.values()))
    k = np.rint((np.asarray(t) * 1e6 - float(tr.t_dev_us[0])) * result.rate / 1e6).astype(int)
    if name == "elbow_deg":
        return np.degrees(result.extra["elbow_angle"][k])
    return Q.multiply(result.nodes[name].segment_q[k], SIM_TO_BODY)


def arm_model(osim):
    """A right arm in OpenSim: ``humerus_r`` on a ball joint at the shoulder, ``radius_r`` on a pin
    (about Z, the segment's right axis: flexion) at the elbow; body frames X forward, Y up, Z right,
    aligned with the ground in the default pose (arm hanging)."""
    m = osim.Model()
    m.setName("arm")
    m.setGravity(osim.Vec3(0, -9.81, 0))
    hum = osim.Body("humerus_r", 2.0, osim.Vec3(0, -0.16, 0), osim.Inertia(0.01, 0.002, 0.01))
    rad = osim.Body("radius_r", 1.2, osim.Vec3(0, -0.13, 0), osim.Inertia(0.006, 0.001, 0.006))
    zero = osim.Vec3(0, 0, 0)
    shoulder = osim.BallJoint("shoulder", m.getGround(), osim.Vec3(0, 1.4, 0), zero, hum, zero, zero)
    elbow = osim.PinJoint("elbow", hum, osim.Vec3(0, -0.32, 0), zero, rad, zero, zero)
    for b in (hum, rad):
        m.addBody(b)
    for j in (shoulder, elbow):
        m.addJoint(j)
    m.finalizeConnections()
    return m


def read_sto(path: Path):
    """A ``.sto`` as ``(t (N,), {column: (N, 4)})``: our own reading, to compare two exports of one source
    (OpenSim's reader is checked in test_export_opensense)."""
    lines = path.read_text().splitlines()
    head = lines.index("endheader") + 1
    cols = lines[head].split("\t")[1:]
    rows = [ln.split("\t") for ln in lines[head + 1:]]
    t = np.array([float(r[0]) for r in rows])
    return t, {c: np.array([[float(x) for x in r[i + 1].split(",")] for r in rows]) for i, c in enumerate(cols)}
