"""Config loading: every shipped file loads, and every mistake names the file, the key and the expectation."""

from __future__ import annotations

from pathlib import Path

import pytest

from hmcs_daemon import config
from hmcs_daemon.errors import ConfigError
from tests.conftest import REPO

NODE = '[[nodes]]\nname = "a"\ntransport = "/dev/rfcomm0"\n'


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("name", ["demo.toml", "arm.toml", "i2c.toml"])
def test_shipped_configs_load(name):
    cfg = config.load(REPO / "config" / name)
    assert cfg.nodes and all(n.transport for n in cfg.nodes)


def test_embedded_demo_is_config_demo():
    assert config.demo_text() == (REPO / "config" / "demo.toml").read_text()
    cfg = config.load_demo()
    assert [n.name for n in cfg.nodes] == ["upper_arm", "forearm"]
    assert all(n.simulated for n in cfg.nodes)


def test_arm_config_uses_rfcomm():
    cfg = config.load(REPO / "config" / "arm.toml")
    assert [n.transport for n in cfg.nodes] == ["/dev/rfcomm0", "/dev/rfcomm1"]
    assert config.load(REPO / "config" / "i2c.toml").nodes[0].transport == "i2c:1"


def test_defaults(tmp_path):
    cfg = config.load(write(tmp_path, NODE), cwd=tmp_path)
    n = cfg.nodes[0]
    assert (n.format, n.node_id, n.segment, n.calibration) == ("hmcs", None, "", None)
    assert n.ranges == config.Ranges(2000, 16, 1)
    assert cfg.filter.name == "ahf" and cfg.filter.sample_rate == 100.0
    assert cfg.outputs.rerun.mode == "auto" and cfg.outputs.csv.dir is None
    assert cfg.outputs.recorder.dir == tmp_path / "recordings"
    assert cfg.daemon.watchdog_s == 3.0


@pytest.mark.parametrize(
    "text, key, expected",
    [
        ('[[nodes]]\nname = "a"\n', "nodes[0].transport", "required"),
        (NODE + '[[nodes]]\nname = "b"\ntransport = 5\n', "nodes[1].transport", "string"),
        (NODE + '[[nodes]]\nname = "b"\ntransport = "rfcomm0"\n', "nodes[1].transport", "serial port"),
        (NODE + 'format = "mavlink"\n', "nodes[0].format", "hmcs, witmotion"),
        (NODE + "node_id = 300\n", "nodes[0].node_id", "0..255"),
        (NODE + 'axis_remap = "x,x,z"\n', "nodes[0].axis_remap", "three signed axes"),
        (NODE + "[nodes.ranges]\ngyro_dps = 300\n", "nodes[0].ranges.gyro_dps", "250, 500, 1000, 2000"),
        (NODE + "[nodes.ranges]\naccel_g = true\n", "nodes[0].ranges.accel_g", "integer"),
        (NODE + 'calibration = "."\n', "nodes[0].calibration", "a calibration file, not a folder"),
        (NODE + '[filter]\nname = "kalman"\n', "filter.name", "ahf, ekf, gda, hf"),
        (NODE + "[filter]\nsample_rate = -1\n", "filter.sample_rate", "positive"),
        (NODE + '[outputs.rerun]\nmode = "save"\n', "outputs.rerun.save", ".rrd path"),
        (NODE + '[outputs.rerun]\nsave = "x.txt"\n', "outputs.rerun.save", ".rrd"),
        (NODE + '[outputs.rerun]\nmode = "connect"\n', "outputs.rerun.connect", "gRPC URL"),
        (NODE + "[daemon]\nbackoff_max_s = 0.1\n", "daemon.backoff_max_s", ">= daemon.backoff_initial_s"),
        (NODE + 'segment = "foot"\n[body]\nmodel = "arm"\n', "nodes[0].segment", "upper_arm, forearm, hand"),
        (NODE + '[body]\nmodel = "arm"\nalign_window_s = [3, 1]\n', "body.align_window_s", "start < end"),
        (NODE + '[body]\nmodel = "arm"\npose = "apose"\n', "body.pose", "npose"),
        (NODE + '[body]\nmodel = "arm"\nalignment = "none.toml"\n', "body.alignment", "existing alignment"),
        (NODE + '[body]\nmodel = "octopus"\n', "body.model", "unknown body template"),
        ('title = "x"\n', "nodes", "at least one"),
        (NODE + '[[nodes]]\nname = "a"\ntransport = "/dev/rfcomm1"\n', "nodes[1].name", "unique"),
        (NODE + '[[nodes]]\nname = "b"\ntransport = "/dev/rfcomm0"\n', "nodes[0].node_id", "several nodes"),
    ],
)
def test_errors_name_file_key_and_expectation(tmp_path, text, key, expected):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        config.load(path)
    msg = str(info.value)
    assert str(path) in msg
    assert f"{key}:" in msg
    assert expected in msg


@pytest.mark.parametrize(
    "text, key, suggestion",
    [
        (NODE + 'transprot = "/dev/x"\n', "nodes[0].transprot", "transport"),
        (NODE + "[outputs.rerun]\nsave_path = \"a.rrd\"\n", "outputs.rerun.save_path", "save"),
        ("nodez = 1\n" + NODE, "nodez", "nodes"),
        (NODE + "[daemon]\nwatchdog = 2\n", "daemon.watchdog", "watchdog_s"),
    ],
)
def test_unknown_keys_rejected_with_suggestion(tmp_path, text, key, suggestion):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        config.load(path)
    msg = str(info.value)
    assert str(path) in msg and f"{key}: unknown key" in msg and repr(suggestion) in msg


def test_bad_toml_and_missing_file(tmp_path):
    path = write(tmp_path, "[[nodes]\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(path)
    with pytest.raises(ConfigError, match="not found"):
        config.load(tmp_path / "nope.toml")


def test_input_paths_relative_to_config_output_paths_to_cwd(tmp_path):
    sub = tmp_path / "conf"
    sub.mkdir()
    (sub / "cal.toml").write_text("# calibration\n")
    text = (NODE + 'calibration = "cal.toml"\n'
            '[outputs.rerun]\nsave = "out/x.rrd"\n[outputs.csv]\ndir = "csv"\n')
    cfg = config.load(write(sub, text), cwd=tmp_path / "work")
    assert cfg.nodes[0].calibration == sub / "cal.toml"
    assert cfg.outputs.rerun.save == tmp_path / "work" / "out" / "x.rrd"
    assert cfg.outputs.csv.dir == tmp_path / "work" / "csv"


def test_shared_transport_needs_distinct_ids(tmp_path):
    text = ('[[nodes]]\nname = "a"\ntransport = "socket://h:1"\nnode_id = 1\n'
            '[[nodes]]\nname = "b"\ntransport = "socket://h:1"\nnode_id = 2\n')
    cfg = config.load(write(tmp_path, text))
    assert [n.node_id for n in cfg.nodes] == [1, 2]
    with pytest.raises(ConfigError, match=r"nodes\[1\].node_id: expected an id unique"):
        config.load(write(tmp_path, text.replace("node_id = 2", "node_id = 1")))


def test_config_is_frozen(tmp_path):
    cfg = config.load(write(tmp_path, NODE))
    with pytest.raises(AttributeError):
        cfg.nodes[0].name = "b"  # type: ignore[misc]


def test_body_section(tmp_path):
    cfg = config.load(write(tmp_path, NODE + 'segment = "forearm"\n[body]\nmodel = "arm"\n'
                                   'align_window_s = [1, 3.5]\nsubject_yaw_deg = 90\n'))
    assert cfg.body == config.BodyConfig(model="arm", nodes=("a",), align_window_s=(1.0, 3.5), subject_yaw_deg=90.0)
    assert config.load_demo().body.model == "arm"


def test_missing_calibration_file_warns_at_load_and_fails_clearly_at_run(tmp_path, caplog):
    """`hmcs calibrate --config` must be able to load a config whose calibration file it is about to
    write; a run that needs the file refuses to start, naming the config, the key and the remedy."""
    from hmcs_daemon.cli.run import build_pipelines
    from hmcs_daemon.errors import ConfigError

    path = write(tmp_path, NODE + 'calibration = "cal/a.toml"\n')
    with caplog.at_level("WARNING", logger="hmcs_daemon.config"):
        cfg = config.load(path)
    assert cfg.nodes[0].calibration == tmp_path / "cal" / "a.toml"
    warning = " ".join(r.getMessage() for r in caplog.records)
    assert "nodes[0].calibration" in warning and "does not exist yet" in warning and "hmcs calibrate" in warning
    with pytest.raises(ConfigError) as info:
        build_pipelines(cfg)
    msg = str(info.value)
    assert str(path) in msg and "nodes[0].calibration" in msg and "does not exist" in msg
    assert "hmcs calibrate" in msg and "--node a" in msg


def test_calibrate_creates_the_file_a_config_names(tmp_path):
    """The first calibration of a node whose config already names the (not yet existing) file."""
    import numpy as np

    from hmcs_daemon.cli.main import main
    from hmcs_daemon.simulator import simulate
    from hmcs_daemon.simulator.recording import write_fuse_csv

    tr = simulate("static", duration=15.0, seed=2).nodes["node"]
    rec = write_fuse_csv(tr, tmp_path / "still.csv")
    path = write(tmp_path, NODE + 'calibration = "cal/a.toml"\n')
    assert main(["calibrate", "gyro", str(rec), "--node", "a", "--config", str(path)]) == 0
    cal_file = tmp_path / "cal" / "a.toml"
    assert cal_file.is_file()
    from hmcs_daemon.cli.run import build_pipelines

    pipes = build_pipelines(config.load(path))  # now the run starts
    assert pipes["a"].corrector is not None
    bias = np.mean(tr.gyro_bias, axis=0)
    from hmcs_daemon.calibration.files import load_calibration

    assert np.allclose(load_calibration(cal_file).gyro.bias, bias, atol=2e-3)


def test_ranges_set_the_filter_saturation_limits(tmp_path):
    """A +-2 g accelerometer clipping at full scale is flagged by the filter, not fused as gravity."""
    import math

    import numpy as np

    from drivers.sample import Sample
    from hmcs_daemon.fusion import ahf
    from hmcs_daemon.pipeline import pipeline_from_config

    cfg = config.load(write(tmp_path, NODE + "[nodes.ranges]\naccel_g = 2\ngyro_dps = 250\nmag_gain = 5\n"))
    params = config.node_filter_params(cfg, cfg.nodes[0])
    assert params["acc_range"] == pytest.approx(2 * 9.80665)
    assert params["gyr_range"] == pytest.approx(math.radians(250))
    assert params["mag_range"] == pytest.approx(2047 * 100 / 390)  # GN 5: 390 LSB/G, 2047 counts at most
    pipe = pipeline_from_config(cfg.nodes[0], cfg)
    assert pipe.filter.params["acc_range"] == pytest.approx(2 * 9.80665)
    g = 9.80665
    clipped = np.array([0.0, 19.6, 19.6])  # both axes at the +-2 g limit: a swing beyond full scale
    s = Sample(1, 0, 0.0, 0.0, np.zeros(3), np.array([0.0, 0.0, g]), None, 25.0, 0, {})
    pipe.process(s)
    out = pipe.process(Sample(1, 1, 0.01, 0.01, np.zeros(3), clipped, None, 25.0, 0, {}))
    # the AHF's continuous mode keeps the clipped reading out of the correction by its norm (flagged)
    assert int(out.internals["flags"]) & ahf.ACC_SATURATED and int(out.internals["flags"]) & ahf.ACC_REJECTED
    # [filter.params] wins over the ranges; a filter without a gyroscope limit gets none
    cfg = config.load(write(tmp_path, NODE + "[nodes.ranges]\naccel_g = 2\n[filter.params]\nacc_range = 50.0\n"))
    assert config.node_filter_params(cfg, cfg.nodes[0])["acc_range"] == 50.0
    cfg = config.load(write(tmp_path, NODE + '[nodes.ranges]\naccel_g = 2\n[filter]\nname = "gda"\n'))
    params = config.node_filter_params(cfg, cfg.nodes[0])
    assert "gyr_range" not in params and params["acc_range"] == pytest.approx(2 * g)
    pipeline_from_config(cfg.nodes[0], cfg)  # the filter accepts them


def test_demo_ranges_match_the_simulated_chips():
    from hmcs_daemon.simulator.sensors import SensorConfig

    sc = SensorConfig()
    for n in config.load_demo().nodes:
        assert (n.ranges.gyro_dps, n.ranges.accel_g, n.ranges.mag_gain) == (
            sc.gyro_range_dps, sc.accel_range_g, sc.mag_gain)


def test_daemon_table_sets_what_the_supervisor_can(tmp_path):
    """``fusion_threads`` and ``shared_io`` come from ``[daemon]``; every default is DaemonConfig's."""
    from hmcs_daemon.cli.run import live_supervisor
    from hmcs_daemon.config import DaemonConfig
    from hmcs_daemon.pipeline import NodePipeline
    from hmcs_daemon.supervisor import Supervisor, links_from_config
    from tests.test_pipeline import RecordingFilter

    p = tmp_path / "c.toml"
    p.write_text('[[nodes]]\nname = "a"\ntransport = "/dev/ttyHMCS_a"\n[[nodes]]\nname = "b"\n'
                 'transport = "/dev/ttyHMCS_b"\n[daemon]\nfusion_threads = 2\nshared_io = false\nread_pass_s = 0.01\n')
    cfg = config.load(p)
    assert cfg.daemon.fusion_threads == 2 and cfg.daemon.shared_io is False and cfg.daemon.read_pass_s == 0.01
    pipes = {n.name: NodePipeline(n.name, RecordingFilter()) for n in cfg.nodes}
    sup = live_supervisor(cfg, links_from_config(cfg), pipes, [])
    assert len(sup._worker_queues) == 2 and sup._shared_io is False and sup.read_pass_s == 0.01
    d, plain = DaemonConfig(), Supervisor(links_from_config(cfg), pipes, [])
    assert (plain.watchdog_s, plain.queue_size, plain._shared_io, plain.read_pass_s) == (
        d.watchdog_s, d.queue_size, d.shared_io, d.read_pass_s)
    for bad in ("-0.001", "0.5", "true"):
        p.write_text(f'[[nodes]]\nname = "a"\ntransport = "/dev/ttyHMCS_a"\n[daemon]\nread_pass_s = {bad}\n')
        with pytest.raises(ConfigError, match="daemon.read_pass_s"):
            config.load(p)


def test_toml_shape_check_passes_long_float_arrays_and_refuses_absurd_keys():
    """The pre-parse guard counts dotted parts of keys only: a multi-line array of many floats is fine."""
    text = ('[[nodes]]\nname = "a"\ntransport = "/dev/ttyHMCS_a"\n[filter]\nname = "ahf"\n'
            'title_note = """a.b.c.d.e.f.g.h.i.j.k.l.m.n.o.p.q.r.s"""\n')
    with pytest.raises(ConfigError, match="filter.title_note: unknown key"):  # parsed, then judged
        config.loads(text)
    config.check_toml_shape("v = [\n  " + ", ".join(["1.5"] * 40) + ",\n]\n", "<t>")
    with pytest.raises(ConfigError, match="line 2: a key of 21 dotted parts"):
        config.check_toml_shape("x = 1\n[" + ".".join("k" * 1 for _ in range(21)) + "]\n", "<t>")
