"""The two-node arm end to end: simulated sensors -> AHF -> N-pose style alignment -> elbow angle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.body.alignment import calibrate_pose
from hmcs_daemon.body.joints import body_angles, elbow_angles
from hmcs_daemon.body.skeleton import load_body
from hmcs_daemon.fusion import create
from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.simulator import simulate

X, Y, Z = np.eye(3)
FILTER = "ahf"


def rot(axis, deg):
    return Q.from_axis_angle(axis, math.radians(deg))


def fuse(trace) -> np.ndarray:
    f = create(FILTER, sample_rate=trace.rate)
    return f.update_batch(trace.gyr, trace.acc, trace.mag, dt=1.0 / trace.rate)


@pytest.fixture(scope="module", params=[0, 1, 2])
def arm_run(request):
    r = simulate("arm_swing", seed=request.param, duration=40.0)
    return r, {name: fuse(tr) for name, tr in r.nodes.items()}


def test_elbow_flexion_matches_simulation_with_ahf(arm_run):
    r, q_gs = arm_run
    arm = load_body("arm")
    t = r.t
    cal = (t >= 7.0) & (t < 9.5)  # the subject holds still for the first 10 s
    segments = {"upper_arm": "upper_arm", "forearm": "forearm"}
    # the scenario's rest pose relative to the N-pose: shoulder flexed 10 and abducted 10 degrees,
    # elbow flexed 20 degrees (segment frames: X forward, Y up, Z right)
    upper = Q.multiply(rot(Z, 10.0), rot(X, -10.0))
    offsets = {"upper_arm": upper, "forearm": Q.multiply(upper, rot(Z, 20.0))}
    al = calibrate_pose({n: q_gs[n][cal] for n in segments}, segments, arm, pose_offsets=offsets,
                        reference="upper_arm", forward_axes={"upper_arm": "+y"})  # sensor y points forward
    q_ua = al.apply("upper_arm", q_gs["upper_arm"])
    q_fa = al.apply("forearm", q_gs["forearm"])
    est = elbow_angles(q_ua, q_fa, "right")
    flexion = est["flexion"]
    truth = np.degrees(r.extra["elbow_angle"])
    moving = t >= 10.0
    rms = float(np.sqrt(np.mean((flexion[moving] - truth[moving]) ** 2)))
    # pronation against the simulator's true segment frames (X right, Y forward, Z up -> ours by `perm`)
    perm = Q.from_matrix(np.column_stack(([0, 1, 0], [0, 0, 1], [1, 0, 0])))
    true_seg = {n: Q.multiply(r.nodes[n].segment_q, perm) for n in segments}
    pron_true = elbow_angles(true_seg["upper_arm"], true_seg["forearm"])["pronation"]
    assert np.allclose(elbow_angles(true_seg["upper_arm"], true_seg["forearm"])["flexion"], truth)
    assert np.sqrt(np.mean((est["pronation"][moving] - pron_true[moving]) ** 2)) < 2.0
    print(f"seed {r.seed}: elbow flexion RMS error with {FILTER}: {rms:.2f} deg (range {truth[moving].min():.0f}..{truth[moving].max():.0f})")
    assert truth[moving].max() - truth[moving].min() > 60  # the arm really moves
    assert rms < 2.0
    # the alignment recovers the simulator's sensor mounting (sensor x down the segment, z lateral)
    true_sb = Q.conjugate(Q.multiply(Q.from_axis_angle(Y, math.pi / 2), Q.IDENTITY))  # sim frame -> sensor
    mount = Q.multiply(true_sb, perm)
    for node in segments:
        assert math.degrees(Q.angle_between(al.nodes[node].q_sb, mount)) < 1.0
    # and the body-level call gives the same numbers
    k = int(np.argmax(moving))
    ang = body_angles(arm, {"upper_arm": q_ua[k], "forearm": q_fa[k]}, forward=al.forward)
    assert ang["elbow.flexion"] == pytest.approx(flexion[k])
