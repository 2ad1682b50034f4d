"""OpenSense export: the .sto read by OpenSim itself, and the IMU placer + IMU inverse kinematics run from
the setup files written beside it recover the simulated elbow flexion."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from hmcs_daemon.body.skeleton import load_body
from hmcs_daemon.cli.main import main
from hmcs_daemon.export.frames import opensim_from_enu
from hmcs_daemon.export.opensense import StoWriter, imu_columns, imu_name
from hmcs_daemon.fusion import quaternion as Q
from tests.export_helpers import arm_model, simulate_arm, truth_at


def test_column_names_follow_opensim_bodies_and_overrides():
    full = load_body("full_body")
    names = {s.name: imu_name(s) for s in full.segments}
    assert names["pelvis"] == "pelvis_imu" and names["chest"] == "torso_imu" and names["head"] == "head_imu"
    assert names["upper_arm_r"] == "humerus_r_imu" and names["forearm_l"] == "radius_l_imu"
    assert names["thigh_l"] == "femur_l_imu" and names["shank_r"] == "tibia_r_imu" and names["foot_r"] == "calcn_r_imu"
    arm = load_body("arm")
    assert imu_columns(arm, {"upper_arm": "ua", "forearm": "fa"}) == {"upper_arm": "humerus_r_imu",
                                                                      "forearm": "radius_r_imu"}
    assert imu_columns(arm, {"forearm": "fa"}, {"fa": "ulna_r_imu"}) == {"forearm": "ulna_r_imu"}
    with pytest.raises(ValueError, match="both be OpenSense column"):
        imu_columns(arm, {"upper_arm": "ua", "forearm": "fa"}, {"fa": "humerus_r_imu"})


def test_ground_frame_is_forward_up_right():
    # facing North: ground X = North, Y = Up, Z = East (the subject's right)
    q = opensim_from_enu("+y")
    assert np.allclose(Q.rotate(q, [0, 1, 0]), [1, 0, 0]) and np.allclose(Q.rotate(q, [0, 0, 1]), [0, 1, 0])
    assert np.allclose(Q.rotate(q, [1, 0, 0]), [0, 0, 1])
    # facing East it is the -90 deg about X that OpenSense users give as sensor_to_opensim_rotations
    assert np.allclose(Q.canonical(opensim_from_enu("+x")), Q.from_axis_angle(np.array([1.0, 0, 0]), -np.pi / 2))


def test_sto_is_read_by_opensim(tmp_path):
    osim = pytest.importorskip("opensim", reason="the opensim package (OpenSim 4.6) is not installed")
    arm = load_body("arm")
    rng = np.random.default_rng(1)
    q = Q.normalize(rng.normal(size=(5, 2, 4)))
    w = StoWriter(tmp_path / "o.sto", {"upper_arm": "humerus_r_imu", "forearm": "radius_r_imu"}, 100.0, "+y")
    t = 3.0 + np.arange(5) / 100
    w.write(t, {"upper_arm": q[:, 0], "forearm": q[:, 1]})
    w.close()
    table = osim.TimeSeriesTableQuaternion(str(tmp_path / "o.sto"))
    assert list(table.getColumnLabels()) == ["humerus_r_imu", "radius_r_imu"]
    assert table.getNumRows() == 5 and np.allclose(list(table.getIndependentColumn()), t)
    assert float(table.getTableMetaDataAsString("DataRate")) == 100.0
    q_og = opensim_from_enu("+y")
    for i in range(5):
        row = table.getRowAtIndex(i)
        for j in range(2):
            c = row.getElt(0, j)
            got = np.array([c.get(0), c.get(1), c.get(2), c.get(3)])
            assert np.allclose(Q.canonical(got), Q.canonical(Q.multiply(q_og, q[i, j])), rtol=0, atol=1e-12)
    assert arm.segment("forearm").side == "right"


@pytest.mark.slow
def test_opensense_end_to_end_recovers_the_simulated_elbow(tmp_path):
    """Simulate the arm (known truth), ``hmcs export --to opensense``, then the IMU placer and IMU inverse
    kinematics through the opensim Python API straight from the setup files: the elbow flexion in the .mot
    is the simulated one within 2 deg RMS."""
    osim = pytest.importorskip("opensim", reason="the opensim package (OpenSim 4.6) is not installed")
    sim = tmp_path / "sim"
    result, cfg = simulate_arm(sim, duration=22.0)
    out = tmp_path / "out"
    # the model given from the working folder: the setup names it by its absolute path
    arm_model(osim).printToXML(str(tmp_path / "arm.osim"))
    assert main(["export", str(sim), "--config", str(cfg), "--to", "opensense", "-o", str(out), "-q",
                 "--model", os.path.relpath(tmp_path / "arm.osim")]) == 0
    assert f"<model_file>{tmp_path / 'arm.osim'}</model_file>" in (out / "arm_imu_placer.xml").read_text()
    table = osim.TimeSeriesTableQuaternion(str(out / "arm_orientations.sto"))
    assert list(table.getColumnLabels()) == ["humerus_r_imu", "radius_r_imu"]
    # the placer's calibration frame: the N-pose, every virtual IMU the identity in the ground
    cal = osim.TimeSeriesTableQuaternion(str(out / "arm_calibration.sto"))
    assert cal.getNumRows() == 1 and list(cal.getColumnLabels()) == ["humerus_r_imu", "radius_r_imu"]
    for j in range(2):
        c = cal.getRowAtIndex(0).getElt(0, j)
        assert np.allclose([c.get(0), c.get(1), c.get(2), c.get(3)], [1, 0, 0, 0], atol=1e-12)
    # the script written beside the setup files runs the IMU placer and IMU inverse kinematics through
    # the opensim Python API, from any working folder, with no editing
    run = subprocess.run([sys.executable, str(out / "arm_run_opensense.py")], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert (out / "arm_calibrated.osim").is_file()
    mot = osim.TimeSeriesTable(str(out / "arm_ik.mot"))
    labels = list(mot.getColumnLabels())
    t = np.array(mot.getIndependentColumn())
    flex = np.array(mot.getDependentColumn(next(lb for lb in labels if "elbow" in lb)).to_numpy())
    truth = truth_at(result, t, "elbow_deg")
    moving = t >= 10.0
    assert moving.sum() > 800 and np.ptp(truth[moving]) > 60  # the arm really moves
    rms = float(np.sqrt(np.mean((flex[moving] - truth[moving]) ** 2)))
    print(f"OpenSense IK elbow flexion vs truth: RMS {rms:.2f} deg over {moving.sum()} frames")
    assert rms < 2.0
    assert np.abs(flex[~moving] - truth[~moving]).max() < 2.0
