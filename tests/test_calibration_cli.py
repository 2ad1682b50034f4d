"""``hmcs calibrate``: CSV and dump recordings in, calibration and alignment files out, clear refusals."""

from __future__ import annotations

import numpy as np

from hmcs_daemon.body.alignment import load_alignment
from hmcs_daemon.calibration.files import FullScale, load_calibration
from hmcs_daemon.cli.main import main
from hmcs_daemon.fusion import quaternion as Q

FS = 100.0
HEADER = "t,gx,gy,gz,ax,ay,az,mx,my,mz"
FIELD = np.array([0.0, 25.0, -43.3])


def write_csv(path, gyr, acc, mag=None):
    n = len(gyr)
    mag = np.full((n, 3), np.nan) if mag is None else mag
    with open(path, "w") as f:
        f.write(HEADER + "\n")
        for i in range(n):
            vals = [i / FS, *gyr[i], *acc[i], *mag[i]]
            f.write(",".join("" if not np.isfinite(v) else f"{v:.9g}" for v in vals) + "\n")
    return path


def test_gyro_accel_mag_into_one_file(tmp_path, capsys):
    rng = np.random.default_rng(1)
    bias = np.radians([0.7, -1.1, 0.4])
    n = 600
    gyr = bias + rng.normal(scale=1e-3, size=(n, 3))
    acc = np.array([0.3, -0.2, 9.7]) + rng.normal(scale=0.03, size=(n, 3))
    rec = write_csv(tmp_path / "still.csv", gyr, acc)
    out = tmp_path / "cal" / "ua.toml"
    common = ["--node", "ua", "--out", str(out), "--gyro-dps", "500", "--accel-g", "4", "--mag-gain", "1"]
    assert main(["calibrate", "gyro", str(rec), *common]) == 0
    assert "gyro bias" in capsys.readouterr().out
    # six poses in one recording, with handling between them
    parts_g, parts_a = [], []
    for k in range(6):
        up = np.eye(3)[k // 2] * (1 if k % 2 == 0 else -1)
        parts_a += [9.80665 * up * [1.02, 0.98, 1.01] + [0.2, -0.3, 0.1] + rng.normal(scale=0.03, size=(300, 3)),
                    rng.normal(scale=3.0, size=(60, 3))]
        parts_g += [rng.normal(scale=1e-3, size=(300, 3)), rng.normal(scale=1.0, size=(60, 3))]
    rec = write_csv(tmp_path / "six.csv", np.vstack(parts_g), np.vstack(parts_a))
    assert main(["calibrate", "accel", str(rec), *common]) == 0
    assert "per-axis" in capsys.readouterr().out
    # turned through all orientations
    q = Q.normalize(rng.normal(size=(500, 4)))
    mag = Q.rotate_inverse(q, FIELD) * [1.1, 0.95, 1.0] + [10, -20, 5] + rng.normal(scale=0.2, size=(500, 3))
    rec = write_csv(tmp_path / "turn.csv", np.zeros((500, 3)), Q.rotate_inverse(q, [0, 0, 9.81]), mag)
    assert main(["calibrate", "mag", str(rec), *common, "--field-norm", "50"]) == 0
    assert "coverage" in capsys.readouterr().out
    cal = load_calibration(out, full_scale=FullScale(500, 4, 1), node="ua")
    assert np.allclose(cal.gyro.bias, bias, atol=1e-3)
    assert np.allclose(cal.accel.offset, [0.2, -0.3, 0.1], atol=0.02)
    assert np.allclose(cal.mag.hard_iron, [10, -20, 5], atol=0.5) and cal.mag.field_norm == 50.0
    # the same node recalibrated at other full-scale settings: refused, the file is untouched
    before = out.read_text()
    rec = write_csv(tmp_path / "still2.csv", gyr, acc)
    assert main(["calibrate", "gyro", str(rec), "--node", "ua", "--out", str(out), "--gyro-dps", "2000",
                 "--accel-g", "4", "--mag-gain", "1"]) == 1
    err = capsys.readouterr().err
    assert "gyro 500 dps" in err and "gyro 2000 dps" in err and str(out) in err
    assert out.read_text() == before


def test_refusals_are_clear(tmp_path, capsys):
    rng = np.random.default_rng(2)
    # a node turned about one axis only
    ang = np.linspace(0, 6 * np.pi, 600)
    q = Q.from_axis_angle(np.array([0, 0, 1.0]), ang)
    mag = Q.rotate_inverse(q, FIELD) + [10, -20, 5] + rng.normal(scale=0.2, size=(600, 3))
    rec = write_csv(tmp_path / "flat.csv", np.zeros((600, 3)), np.tile([0, 0, 9.81], (600, 1)), mag)
    assert main(["calibrate", "mag", str(rec), "--node", "n", "--out", str(tmp_path / "n.toml")]) == 1
    assert "one axis only" in capsys.readouterr().err
    assert not (tmp_path / "n.toml").exists()
    # accel with only four poses
    parts = [9.8 * np.eye(3)[k // 2] * (1 if k % 2 == 0 else -1) + rng.normal(scale=0.02, size=(300, 3))
             for k in range(4)]
    files = [str(write_csv(tmp_path / f"p{k}.csv", np.zeros((300, 3)), p)) for k, p in enumerate(parts)]
    assert main(["calibrate", "accel", *files, "--node", "n", "--out", str(tmp_path / "n.toml")]) == 1
    assert "missing poses +z, -z" in capsys.readouterr().err
    # gyro while moving
    rec = write_csv(tmp_path / "moving.csv", rng.normal(scale=0.5, size=(500, 3)), np.tile([0, 0, 9.81], (500, 1)))
    assert main(["calibrate", "gyro", str(rec), "--node", "n", "--out", str(tmp_path / "n.toml")]) == 1
    assert "still data" in capsys.readouterr().err
    assert main(["calibrate", "gyro", str(tmp_path / "nope.csv"), "--node", "n"]) == 2  # bad usage
    assert "nope.csv: no such recording" in capsys.readouterr().err


def test_gyro_from_a_dump_of_the_simulator(tmp_path, capsys):
    from hmcs_daemon.simulator import SensorConfig, simulate
    from hmcs_daemon.simulator.recording import write_recording

    bias_dps = (0.8, -0.5, 0.3)
    r = simulate("static", duration=15.0, sensor=SensorConfig(gyro_bias_dps=bias_dps, gyro_bias_walk_dps=0.0))
    files = write_recording(r, tmp_path)["node"]
    out = tmp_path / "node.toml"
    assert main(["calibrate", "gyro", str(files["bin"]), "--node", "node", "--out", str(out), "--gyro-dps", "2000",
                 "--accel-g", "4", "--mag-gain", "1"]) == 0
    cal = load_calibration(out)
    assert np.allclose(np.degrees(cal.gyro.bias), bias_dps, atol=0.02)


def test_npose_on_the_simulated_arm(tmp_path, capsys):
    from hmcs_daemon.simulator import simulate
    from hmcs_daemon.simulator.recording import write_fuse_csv

    r = simulate("arm_swing", seed=1, duration=15.0)
    ua = write_fuse_csv(r.nodes["upper_arm"], tmp_path / "ua.csv")
    fa = write_fuse_csv(r.nodes["forearm"], tmp_path / "fa.csv")
    out = tmp_path / "alignment.toml"
    # the arm's rest pose in this scenario is not an N-pose, but the command must run end to end
    assert main(["calibrate", "npose", "--node", "upper_arm", "upper_arm", str(ua), "--node", "forearm", "forearm",
                 str(fa), "--end", "9.5", "--window", "2", "--forward-axis", "upper_arm=+y",
                 "--forward", "+y", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "upper_arm -> upper_arm" in text
    al = load_alignment(out)
    assert set(al.nodes) == {"upper_arm", "forearm"} and al.forward == "+y"
    # a window that includes the swinging part is refused
    assert main(["calibrate", "npose", "--node", "upper_arm", "upper_arm", str(ua), "--end", "14",
                 "--window", "3", "--forward-axis", "upper_arm=+y", "--out", str(out)]) == 1
    assert "moved during the npose" in capsys.readouterr().err
    assert main(["calibrate", "npose", "--node", "upper_arm", "upper_arm", str(ua), "--end", "9.5",
                 "--forward-axis", "upper_arm=+w", "--out", str(out)]) == 1
    assert "sensor axis must be one of" in capsys.readouterr().err
