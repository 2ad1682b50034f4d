"""The simulated calibration sessions (``six_pose``, ``tumble``) run ``hmcs calibrate accel`` and
``hmcs calibrate mag`` end to end with no hardware, and the fits recover the errors simulated."""

from __future__ import annotations

import numpy as np

from hmcs_daemon.calibration.files import load_calibration
from hmcs_daemon.cli.main import main
from hmcs_daemon.simulator import SCENARIOS, SensorConfig, simulate
from hmcs_daemon.simulator.recording import write_recording


def test_scenarios_are_registered_and_not_benchmarks():
    for name in ("six_pose", "tumble"):
        assert name in SCENARIOS and not SCENARIOS[name].benchmark


def test_six_pose_runs_calibrate_accel_and_recovers_the_offset(tmp_path, capsys):
    bias = (0.3, -0.2, 0.1)
    run = simulate("six_pose", seed=3, sensor=SensorConfig(accel_bias=bias))
    dump = write_recording(run, tmp_path / "six")["node"]["dump"]
    out = tmp_path / "node.toml"
    assert main(["calibrate", "accel", str(dump), "--node", "node", "--out", str(out), "--accel-g", "4"]) == 0
    text = capsys.readouterr().out
    for axis in ("+x", "-x", "+y", "-y", "+z", "-z"):
        assert f"{axis} (" in text, text
    cal = load_calibration(out, node="node")
    np.testing.assert_allclose(cal.accel.offset, bias, atol=0.02)


def test_tumble_runs_calibrate_mag_and_recovers_the_hard_iron(tmp_path, capsys):
    hard = (20.0, -10.0, 5.0)
    run = simulate("tumble", seed=4, sensor=SensorConfig(hard_iron_ut=hard))
    dump = write_recording(run, tmp_path / "tum")["node"]["dump"]
    out = tmp_path / "node.toml"
    assert main(["calibrate", "mag", str(dump), "--node", "node", "--out", str(out), "--accel-g", "4"]) == 0
    cal = load_calibration(out, node="node")
    np.testing.assert_allclose(cal.mag.hard_iron, hard, atol=0.5)
    assert cal.mag.coverage > 0.5


def test_npose_with_default_flags_names_the_node_and_the_flags(tmp_path, capsys):
    """The demo's nodes carry their x axis down the arm: with the default forward axis (+x) the
    heading cannot be found, and the error says which node and which flags fix it."""
    run = simulate("arm_demo", duration=15.0, seed=1)
    paths = write_recording(run, tmp_path / "demo")
    args = ["calibrate", "npose", "--end", "9", "--out", str(tmp_path / "al.toml")]
    for node in ("upper_arm", "forearm"):
        args += ["--node", node, node, str(paths[node]["dump"])]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "node 'upper_arm'" in err and "--forward-axis upper_arm=AXIS" in err and "--subject-yaw" in err
    assert main(args + ["--subject-yaw", "90"]) == 0
