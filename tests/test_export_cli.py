"""``hmcs export``: sources without a body, fuse CSVs as the source, bad arguments, config tables."""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon import config
from hmcs_daemon.cli.main import main
from hmcs_daemon.errors import ConfigError
from hmcs_daemon.fusion import quaternion as Q
from tests.export_helpers import simulate_arm, truth_at


def _arm_config(folder):
    from tests.export_helpers import ARM_CONFIG

    p = folder / "arm.toml"
    p.write_text(ARM_CONFIG)
    return p


@pytest.fixture(scope="module")
def arm_sim(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sim")
    result, cfg = simulate_arm(folder, duration=16.0)
    return folder, result, cfg


def test_a_source_without_a_body_is_refused_with_exit_2(arm_sim, tmp_path, capsys):
    folder, _, _ = arm_sim
    # without --config the dumps name no config: default nodes, no [body]
    assert main(["export", str(folder), "--to", "bvh", "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no [body]" in err and "--config" in err
    assert not (tmp_path / "o").exists()


def test_bad_arguments_exit_2(arm_sim, tmp_path, capsys):
    folder, _, cfg = arm_sim
    assert main(["export", str(folder), "--config", str(cfg), "--to", "bvh", "-o", str(tmp_path / "o"),
                 "--imu-name", "nosuch=x_imu"]) == 2
    assert "no body node nosuch" in capsys.readouterr().err
    assert main(["export", str(folder), "--config", str(cfg), "--to", "bvh", "-o", str(tmp_path / "o"),
                 "--imu-name", "forearm"]) == 2
    with pytest.raises(SystemExit):
        main(["export", str(folder), "--to", "fbx", "-o", str(tmp_path / "o")])


def test_progress_and_summary_on_stderr(arm_sim, tmp_path, capsys):
    folder, _, cfg = arm_sim
    assert main(["export", str(folder), "--config", str(cfg), "--to", "bvh", "-o", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "s of 16.0 s (" in err and "%)" in err  # the progress line: seconds of the recording done
    assert "body 'arm': 1199 frames" in err and str(tmp_path / "o" / "arm.bvh") in err


def test_imu_name_override_names_the_column(arm_sim, tmp_path):
    folder, _, cfg = arm_sim
    out = tmp_path / "o"
    assert main(["export", str(folder), "--config", str(cfg), "--to", "opensense", "-o", str(out), "-q",
                 "--imu-name", "forearm=ulna_r_imu"]) == 0
    text = (out / "arm_orientations.sto").read_text()
    assert "time\thumerus_r_imu\tulna_r_imu\n" in text


def test_fuse_csvs_export_like_the_replay(arm_sim, tmp_path):
    """Orientation CSVs from ``hmcs fuse`` with the config's start-up alignment give the simulated elbow."""
    folder, result, cfg = arm_sim
    fused = tmp_path / "fused"
    fused.mkdir()
    for node in ("upper_arm", "forearm"):
        assert main(["fuse", str(folder / f"arm_demo_{node}.csv"), "-o", str(fused / f"arm_demo_{node}.csv"),
                     "-q"]) == 0
    out = tmp_path / "o"
    assert main(["export", str(fused / "arm_demo_upper_arm.csv"), str(fused / "arm_demo_forearm.csv"),
                 "--config", str(cfg), "--to", "opensense", "-o", str(out), "-q"]) == 0
    from hmcs_daemon.body.joints import elbow_angles
    from tests.export_helpers import read_sto
    from hmcs_daemon.export.frames import opensim_from_enu

    t, cols = read_sto(out / "arm_orientations.sto")
    # the fuse CSV's t starts at 0 like the simulated device clock; frames start after the 2-4 s pose
    assert 4.0 <= t[0] < 4.1 and np.allclose(np.diff(t), 0.01)
    q_go = Q.conjugate(opensim_from_enu("+y"))
    flex = elbow_angles(Q.multiply(q_go, cols["humerus_r_imu"]), Q.multiply(q_go, cols["radius_r_imu"]))["flexion"]
    truth = truth_at(result, t, "elbow_deg")
    moving = t >= 10.0
    rms = float(np.sqrt(np.mean((flex[moving] - truth[moving]) ** 2)))
    assert np.ptp(truth[moving]) > 40 and rms < 2.0, rms


def test_fuse_csv_without_config_or_with_unknown_node(arm_sim, tmp_path, capsys):
    folder, _, cfg = arm_sim
    csv = tmp_path / "stray.csv"
    csv.write_text("t,qw,qx,qy,qz,roll,pitch,yaw\n0,1,0,0,0,0,0,0\n")
    assert main(["export", str(csv), "--to", "bvh", "-o", str(tmp_path / "o")]) == 2
    assert "--config" in capsys.readouterr().err
    assert main(["export", str(csv), "--config", str(cfg), "--to", "bvh", "-o", str(tmp_path / "o")]) == 2
    assert "matches none of the config's body nodes" in capsys.readouterr().err


def test_config_tables_are_validated(tmp_path):
    base = '[[nodes]]\nname = "a"\ntransport = "/dev/rfcomm0"\n'
    cfg = config.loads(base + '[outputs.export]\ndir = "ex"\nformats = ["bvh"]\nimu_names = { a = "x_imu" }\n'
                       '[outputs.vmc]\nenabled = true\nport = 40000\nrate_hz = 30\n', source="c.toml")
    assert cfg.outputs.export.formats == ("bvh",) and cfg.outputs.export.imu_names == {"a": "x_imu"}
    assert cfg.outputs.vmc.enabled and cfg.outputs.vmc.port == 40000 and cfg.outputs.vmc.rate_hz == 30.0
    assert config.loads(base, source="c.toml").outputs.export.dir is None
    for bad, key in (('[outputs.export]\nformats = ["fbx"]\n', "outputs.export.formats"),
                     ('[outputs.vmc]\nport = 0\n', "outputs.vmc.port"),
                     ('[outputs.vmc]\nrate = 60\n', "outputs.vmc.rate"),
                     ('[outputs.export]\nimu_names = { a = 3 }\n', "outputs.export.imu_names")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            config.loads(base + bad, source="c.toml")


def test_run_export_without_a_body_is_refused(tmp_path, capsys):
    p = tmp_path / "c.toml"
    p.write_text('[[nodes]]\nname = "a"\ntransport = "sim://node?scenario=static"\n[outputs.rerun]\nmode = "off"\n')
    assert main(["run", str(p), "--export", str(tmp_path / "ex"), "--duration", "1", "--no-status"]) == 2
    assert "needs a body in the config" in capsys.readouterr().err


@pytest.mark.slow
def test_one_file_per_body_with_several_bodies(tmp_path):
    """Two subjects ([[bodies]]) in one recording: one BVH each, each with its own subject's motion."""
    from hmcs_daemon.body.joints import elbow_angles
    from hmcs_daemon.simulator.recording import write_recording
    from hmcs_daemon.simulator.scenarios import simulate
    from tests.test_export_bvh import bvh, segments_from_bvh

    sim = tmp_path / "sim"
    runs = {}
    for seed, who in enumerate(("alice", "bob")):
        r = simulate("arm_demo", duration=16.0, seed=seed)
        r.nodes = {f"{who}_{k}": v for k, v in r.nodes.items()}
        write_recording(r, sim, prefix=who)
        runs[who] = r
    nodes = ""
    bodies = ""
    for who in runs:
        for i, seg in enumerate(("upper_arm", "forearm")):
            nodes += (f'[[nodes]]\nname = "{who}_{seg}"\ntransport = "/dev/rfcomm_{who}_{seg}"\nnode_id = {i + 1}\n'
                      f'segment = "{seg}"\n[nodes.ranges]\ngyro_dps = 2000\naccel_g = 4\nmag_gain = 1\n')
        bodies += (f'[[bodies]]\nname = "{who}"\nmodel = "arm"\nnodes = ["{who}_upper_arm", "{who}_forearm"]\n'
                   f'align_window_s = [2.0, 4.0]\nforward = "+y"\nsubject_yaw_deg = 90.0\n')
    cfg = tmp_path / "two.toml"
    cfg.write_text('[filter]\nname = "ahf"\nsample_rate = 100.0\n[outputs.rerun]\nmode = "off"\n' + nodes + bodies)
    out = tmp_path / "o"
    assert main(["export", str(sim), "--config", str(cfg), "--to", "bvh", "-o", str(out), "-q"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["alice.bvh", "bob.bvh"]
    fore = {}
    for who, r in runs.items():
        mocap = bvh.Bvh((out / f"{who}.bvh").read_text())
        got = segments_from_bvh(mocap, "+y")
        fore[who] = got["forearm"]
        t = 4.01 + np.arange(mocap.nframes) / 100.0
        flex = elbow_angles(got["upper_arm"], got["forearm"])["flexion"]
        truth = truth_at(r, t, "elbow_deg")
        moving = t >= 10.0
        rms = float(np.sqrt(np.mean((flex[moving] - truth[moving]) ** 2)))
        assert rms < 2.0, (who, rms)
    # the two subjects moved differently (different seeds): each file holds its own
    a, b = fore["alice"], fore["bob"]
    n = min(len(a), len(b))
    assert np.degrees(Q.angle_between(a[-n:], b[-n:])).max() > 20


@pytest.mark.slow
@pytest.mark.skipif(not __import__("os").path.exists("/dev/full"), reason="needs /dev/full")
def test_a_failing_export_fails_that_output_only(tmp_path, capsys):
    """The demo run with --export whose .sto cannot be written (a link to /dev/full): that output fails,
    is reported and the run exits 1; the CSV output goes on, and the BVH written so far is complete."""
    bvh = pytest.importorskip("bvh", reason="the bvh package is not installed")
    ex = tmp_path / "ex"
    ex.mkdir()
    (ex / "arm_orientations.sto").symlink_to("/dev/full")
    code = main(["run", "--no-rerun", "--no-status", "--export", str(ex), "--csv", str(tmp_path / "csv"),
                 "--duration", "6"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "export arm" in err and "arm_orientations.sto: No space left on device" in err
    rows = (tmp_path / "csv" / "forearm.csv").read_text().count("\n")
    assert rows > 400  # 6 s at 100 Hz, minus start-up
    mocap = bvh.Bvh((ex / "arm.bvh").read_text())
    assert mocap.nframes == len(mocap.frames)


def test_output_that_is_a_file_or_cannot_be_written(arm_sim, tmp_path, capsys):
    folder, _, cfg = arm_sim
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["export", str(folder), "--config", str(cfg), "--to", "bvh", "-o", str(f)]) == 2
    assert "must be a folder" in capsys.readouterr().err
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "arm.bvh").mkdir()  # the file's name is taken by a folder
    assert main(["export", str(folder), "--config", str(cfg), "--to", "bvh", "-o", str(ro), "-q"]) == 1
    err = capsys.readouterr().err
    assert "arm.bvh" in err and "Is a directory" in err


def test_replay_export_equals_hmcs_export(arm_sim, tmp_path):
    """``hmcs replay --export`` pairs the segments from every sample at the end (a fast replay lets one
    node run seconds ahead of another), so its files are byte for byte those of ``hmcs export``."""
    folder, _, cfg = arm_sim
    assert main(["replay", str(folder), "--config", str(cfg), "--no-rerun", "--no-status",
                 "--export", str(tmp_path / "r")]) == 0
    for to in ("opensense", "bvh"):
        assert main(["export", str(folder), "--config", str(cfg), "--to", to, "-o", str(tmp_path / "e"), "-q"]) == 0
    for name in ("arm_orientations.sto", "arm.bvh", "arm_imu_ik.xml"):
        assert (tmp_path / "r" / name).read_bytes() == (tmp_path / "e" / name).read_bytes(), name


def test_live_export_waits_for_a_segment_held_back_by_its_link(tmp_path):
    """A live export's frames when the forearm's samples arrive in a 1.2 s burst (a Bluetooth link holding
    them back): the frames wait for them, so they are the frames paired from all samples afterwards."""
    from hmcs_daemon.body.skeleton import load_body
    from hmcs_daemon.export.body_frames import FrameCollector
    from hmcs_daemon.export.frames import opensim_from_enu
    from hmcs_daemon.export.sink import EXPORT_HISTORY_S, BodyFramesOutput, ExportTarget
    from hmcs_daemon.export.writers import BodyExport
    from tests.export_helpers import read_sto
    from tests.test_pipeline_body import output

    arm = load_body("arm")
    body = config.load(_arm_config(tmp_path)).body
    seg_nodes = {"upper_arm": "upper_arm", "forearm": "forearm"}
    live = BodyFramesOutput(body, arm, ExportTarget(BodyExport(tmp_path / "live", "arm", arm, seg_nodes,
                                                               formats=("opensense",), forward="+y")),
                            "export arm", history_s=EXPORT_HISTORY_S)
    offline = FrameCollector(pace_node="upper_arm", nodes=body.nodes)
    n = 400
    order = [("upper_arm", i / 100) for i in range(n)]
    held = [("forearm", i / 100) for i in range(n)]
    # the forearm's samples 100..219 arrive together, 1.2 s late
    def together(a, b):
        return [x for pair in zip(a, b) for x in pair]

    order = together(order[:100], held[:100]) + order[100:220] + held[100:220] + together(order[220:], held[220:])
    for node, t in order:
        out = output(node, t)
        live.handle(out)
        offline.handle(out)
    live.close()
    t_live, cols = read_sto(tmp_path / "live" / "arm_orientations.sto")
    frames = offline.frames()
    assert len(t_live) == len(frames) == n
    q_go = Q.conjugate(opensim_from_enu("+y"))
    fore = Q.multiply(q_go, cols["radius_r_imu"])
    assert np.degrees(Q.angle_between(fore, frames.segments["forearm"])).max() < 1e-5  # arccos resolution


def _two_bodies(tmp_path, vmc_body: str = ""):
    nodes = bodies = ""
    for who in ("alice", "bob"):
        for i, seg in enumerate(("upper_arm", "forearm")):
            nodes += f'[[nodes]]\nname = "{who}_{seg}"\ntransport = "/dev/rfcomm_{who}{i}"\nsegment = "{seg}"\n'
        bodies += (f'[[bodies]]\nname = "{who}"\nmodel = "arm"\nnodes = ["{who}_upper_arm", "{who}_forearm"]\n'
                   f'align_window_s = [2.0, 4.0]\n')
    extra = f'[outputs.vmc]\nbody = "{vmc_body}"\n' if vmc_body else ""
    p = tmp_path / "two.toml"
    p.write_text(nodes + bodies + extra)
    return config.load(p, cwd=tmp_path)


def test_live_exports_one_output_per_body_and_vmc_names_its_body(tmp_path):
    pytest.importorskip("pythonosc", reason="python-osc is not installed")
    from hmcs_daemon.errors import UsageError
    from hmcs_daemon.export.sink import LiveExports

    ex = LiveExports(_two_bodies(tmp_path), str(tmp_path / "ex"))
    assert [s.name for s in ex.sinks] == ["export alice", "export bob"]
    assert sorted(p.name for p in (tmp_path / "ex").iterdir()) == ["alice.bvh", "alice_orientations.sto",
                                                                    "bob.bvh", "bob_orientations.sto"]
    for s in ex.sinks:
        s.close()
    with pytest.raises(UsageError, match=r"VMC sends one avatar.*\[outputs.vmc\] body"):
        LiveExports(_two_bodies(tmp_path), vmc="127.0.0.1:39539")
    with pytest.raises(UsageError, match="no body 'carol'"):
        LiveExports(_two_bodies(tmp_path, "carol"), vmc="127.0.0.1:39539")
    ex = LiveExports(_two_bodies(tmp_path, "bob"), vmc="127.0.0.1:39539")
    assert [s.name for s in ex.sinks] == ["vmc"] and ex.sinks[0].nodes == {"bob_upper_arm", "bob_forearm"}
    ex.sinks[0].close()
