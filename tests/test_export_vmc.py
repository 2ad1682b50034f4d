"""VMC output: the handedness, rest-pose and global-to-local steps worked by hand, and a running ``hmcs run``
whose bundles, received by a python-osc server on 127.0.0.1, give back our segment orientations."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from hmcs_daemon.body.skeleton import load_body, npose_quaternion
from hmcs_daemon.cli.main import main
from hmcs_daemon.export.frames import from_unity, opensim_from_enu, to_unity, unity_matrix
from hmcs_daemon.export.settings import parse_host_port
from hmcs_daemon.export.vmc import VmcMapping
from hmcs_daemon.fusion import quaternion as Q
from tests.export_helpers import read_sto
from tests.waiting import wait_for

S = math.sqrt(0.5)
UP = np.array([0, 0, 1.0])


def test_handedness_turning_left_is_a_negative_rotation_about_unity_y():
    M = unity_matrix("+y")  # facing North: Unity X = East, Y = Up, Z = North
    assert np.allclose(M @ [1, 0, 0], [1, 0, 0]) and np.allclose(M @ [0, 1, 0], [0, 0, 1]) and round(np.linalg.det(M)) == -1
    # turning left (counter-clockwise seen from above, +90 deg about ENU Up) is -90 deg about Unity's Y:
    # Unity's positive sense is clockwise in its left-handed frame
    q = Q.from_axis_angle(UP, np.pi / 2)
    assert np.allclose(to_unity(q, M), [S, 0, -S, 0])
    # the closed form is M R M^T
    rng = np.random.default_rng(3)
    for forward in ("+x", "-y", 37.0):
        M = unity_matrix(forward)
        qs = Q.normalize(rng.normal(size=(50, 4)))
        assert np.allclose(Q.to_matrix(to_unity(qs, M)), M @ Q.to_matrix(qs) @ M.T)
        assert np.allclose(from_unity(to_unity(qs, M), M), qs)


def test_rest_pose_n_pose_arms_hang_minus_90_about_forward_t_pose_is_identity():
    full = load_body("full_body")
    vm = VmcMapping(full, "+y")
    npose = {s.name: npose_quaternion("+y") for s in full.segments}
    loc = vm.local_rotations(npose)
    # from the T-pose (arm along Unity +X) to hanging (-Y): -90 deg about Unity Z (forward); the left arm +90
    assert np.allclose(loc["RightUpperArm"], [S, 0, 0, -S]) and np.allclose(loc["LeftUpperArm"], [S, 0, 0, S])
    # below the upper arms and for the trunk and legs the N-pose is the T-pose
    for b in ("Hips", "Spine", "Head", "RightLowerArm", "LeftHand", "RightUpperLeg", "LeftFoot", "Chest", "Neck"):
        assert np.allclose(loc[b], [1, 0, 0, 0]), b
    tpose = {s.name: full.calibration_pose(s.name, "tpose", "+y") for s in full.segments}
    assert all(np.allclose(q, [1, 0, 0, 0]) for q in vm.local_rotations(tpose).values())
    assert vm.fillers == ["Neck", "Chest"] or set(vm.fillers) == {"Neck", "Chest"}


def test_global_to_local_elbow_flexed_in_the_t_pose():
    arm = load_body("arm")
    vm = VmcMapping(arm, "+y")
    q_t = {s: arm.calibration_pose(s, "tpose", "+y") for s in ("upper_arm", "forearm")}
    # the elbow flexed 90 deg (about the segment's Z): the forearm turns from pointing right (+X) to forward
    # (+Z); the upper arm stays in the T-pose, so the forearm's local rotation is its global one: -90 about Y
    fore = Q.multiply(q_t["forearm"], Q.from_axis_angle(np.array([0, 0, 1.0]), np.pi / 2))
    loc = vm.local_rotations({"upper_arm": q_t["upper_arm"], "forearm": fore})
    assert np.allclose(loc["RightUpperArm"], [1, 0, 0, 0]) and np.allclose(loc["RightLowerArm"], [S, 0, -S, 0])
    assert np.allclose(loc["RightHand"], [1, 0, 0, 0])  # no node: it follows the forearm
    # the whole arm turned 90 deg left about Up as one piece: the upper arm carries it, the forearm's local stays
    turn = Q.from_axis_angle(UP, np.pi / 2)
    loc2 = vm.local_rotations({"upper_arm": Q.multiply(turn, q_t["upper_arm"]), "forearm": Q.multiply(turn, fore)})
    assert np.allclose(loc2["RightUpperArm"], [S, 0, -S, 0]) and np.allclose(loc2["RightLowerArm"], loc["RightLowerArm"])


def compose_back(vm: VmcMapping, local: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Local Unity rotations composed down our chain, back to ENU and our rest pose: ``q_GB`` per segment."""
    from hmcs_daemon.export.vmc import UNITY_PARENT

    glob: dict[str, np.ndarray] = {}

    def unity_global(bone: str) -> np.ndarray:
        if bone not in glob:
            parent = UNITY_PARENT[bone]
            q = local.get(bone, np.array([1.0, 0, 0, 0]))
            glob[bone] = q if parent is None or parent not in local else Q.multiply(unity_global(parent), q)
        return glob[bone]

    return {seg: Q.multiply(from_unity(unity_global(b), vm.M), vm.q_t[seg]) for seg, b in vm.bones.items()}


def test_random_body_round_trips_through_local_unity_rotations():
    full = load_body("full_body")
    vm = VmcMapping(full, 25.0)
    rng = np.random.default_rng(7)
    qs = {s.name: Q.normalize(rng.normal(size=4)) for s in full.segments}
    back = compose_back(vm, vm.local_rotations(qs))
    for seg, q in qs.items():
        assert np.degrees(Q.angle_between(back[seg], q)) < 1e-6, seg


def test_host_port_parsing():
    assert parse_host_port("127.0.0.1:39540") == ("127.0.0.1", 39540)
    assert parse_host_port(":4000") == ("127.0.0.1", 4000)
    assert parse_host_port("localhost") == ("localhost", 39539)
    with pytest.raises(ValueError, match="port"):
        parse_host_port("127.0.0.1:x")


def test_vmc_without_python_osc_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pythonosc", None)
    assert main(["run", "--no-rerun", "--vmc", "127.0.0.1:39539", "--duration", "1"]) == 2
    assert "pip install 'hmcs[vmc]'" in capsys.readouterr().err


@pytest.mark.slow
def test_running_demo_sends_bundles_that_compose_back_to_our_segments(tmp_path):
    """``hmcs run`` on the demo with ``--vmc`` and ``--export``, stopped by SIGTERM: every received bundle's
    bones, composed and taken back to ENU and the N-pose, equal the segment orientations the run exported
    for the same frame within 0.01 deg; the export files are complete."""
    pytest.importorskip("pythonosc", reason="python-osc is not installed")
    bvh = pytest.importorskip("bvh", reason="the bvh package is not installed")
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer

    bundles: list[dict] = []
    current: dict = {}
    lock = threading.Lock()

    def on_msg(address, *args):
        with lock:
            if address == "/VMC/Ext/Bone/Pos":
                current.setdefault("bones", {})[args[0]] = np.array([args[7], args[4], args[5], args[6]])
            elif address == "/VMC/Ext/OK":
                current["ok"] = args
            elif address == "/VMC/Ext/T":
                current["t"] = args[0]
                bundles.append(dict(current))
                current.clear()

    disp = Dispatcher()
    disp.set_default_handler(on_msg)
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), disp)
    port = server.server_address[1]
    threading.Thread(target=server.serve_forever, daemon=True).start()
    out = tmp_path / "exports"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(os.getcwd()), os.environ.get("PYTHONPATH", "")) if p))
    proc = subprocess.Popen([sys.executable, "-m", "hmcs_daemon.cli.main", "run", "--no-rerun", "--no-status",
                             "--vmc", f"127.0.0.1:{port}", "--export", str(out)], cwd=tmp_path, env=env,
                            stderr=subprocess.PIPE, text=True)
    try:
        # the demo aligns at 4 s and starts swinging at 10 s
        assert wait_for(lambda: bundles and bundles[-1]["t"] > 11.5, 60.0, poll=0.1), "no VMC frames up to 11.5 s"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        server.shutdown()
    assert proc.returncode == 0, err[-3000:]
    with lock:
        got = list(bundles)
    assert len(got) > 300 and all(b["ok"] == (1, 3, 0, 1) for b in got)
    ts = np.array([b["t"] for b in got])
    rate = (len(ts) - 1) / (ts[-1] - ts[0])
    assert 55 < rate <= 61, rate  # rate-limited to 60 Hz of device time
    t, cols = read_sto(out / "arm_orientations.sto")
    assert np.all(np.diff(t) > 0)  # one row per pace sample
    q_go = Q.conjugate(opensim_from_enu("+y"))
    ours = {"upper_arm": Q.multiply(q_go, cols["humerus_r_imu"]), "forearm": Q.multiply(q_go, cols["radius_r_imu"])}
    vm = VmcMapping(load_body("arm"), "+y")
    worst = 0.0
    for b in got:
        i = int(np.argmin(np.abs(t - b["t"])))
        assert abs(t[i] - b["t"]) < 1e-4  # /VMC/Ext/T is a float32
        assert set(b["bones"]) == {"RightUpperArm", "RightLowerArm", "RightHand"}
        back = compose_back(vm, b["bones"])
        for seg in ours:
            worst = max(worst, float(np.degrees(Q.angle_between(back[seg], ours[seg][i]))))
    print(f"{len(got)} VMC frames at {rate:.1f} Hz; worst difference from the exported segments {worst:.2e} deg")
    assert worst < 0.01
    # the arm moved during the check
    spread = np.degrees(Q.angle_between(ours["forearm"], ours["forearm"][0])).max()
    assert spread > 10
    # the exports are complete after SIGTERM: the BVH frame count is every frame, the setup files are there
    mocap = bvh.Bvh((out / "arm.bvh").read_text())
    assert mocap.nframes == len(mocap.frames) >= len(t) > 600
    assert (out / "arm_imu_placer.xml").is_file() and (out / "arm_imu_ik.xml").is_file()


def test_bundle_holds_root_bones_ok_and_time():
    pytest.importorskip("pythonosc", reason="python-osc is not installed")
    from pythonosc.osc_bundle import OscBundle

    full = load_body("full_body")
    vm = VmcMapping(full, "+x")
    frame = OscBundle(vm.bundle(12.5, {s.name: npose_quaternion("+x") for s in full.segments}))
    msgs = [(m.address, m.params) for m in frame]
    assert msgs[0][0] == "/VMC/Ext/Root/Pos" and msgs[0][1][0] == "root" and msgs[0][1][-1] == 1.0
    assert msgs[-2] == ("/VMC/Ext/OK", [1, 3, 0, 1]) and msgs[-1][0] == "/VMC/Ext/T"
    assert msgs[-1][1][0] == pytest.approx(12.5)
    bones = {p[0]: p[1:] for a, p in msgs if a == "/VMC/Ext/Bone/Pos"}
    assert set(bones) >= {"Hips", "Spine", "Chest", "Neck", "Head", "LeftUpperArm", "RightLowerLeg", "LeftFoot"}
    # the hips stand at the pelvis height above the root; the right thigh hangs 9 cm to the right (+X)
    assert np.allclose(bones["Hips"][:3], [0, 0.98, 0], atol=1e-6)
    assert np.allclose(bones["RightUpperLeg"][:3], [0.09, 0, 0], atol=1e-6)
