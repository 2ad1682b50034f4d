"""End to end over I2C: register-level fakes of an MPU6050 + HMC5883L (GY-86 style, behind the MPU6050's
bypass) -> the I2C transport -> node frames -> decoder -> AHF, configured from a config file."""

from __future__ import annotations


import numpy as np

from drivers.fakes import FakeHMC5883L, FakeI2CBus, FakeMPU6050
from drivers.transports.i2c import I2CTransport
from hmcs_daemon import config
from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.pipeline import pipeline_from_config
from hmcs_daemon.supervisor import Supervisor, links_from_config
from tests.test_e2e_live import ListSink
from tests.waiting import wait_for

G = 9.80665
EARTH_UT = np.array([0.0, 22.0, -42.0])  # ENU: north and down, about 47 uT


def test_i2c_node_fused_with_configured_ranges(tmp_path):
    q_true = Q.normalize(Q.from_euler(np.radians(12.0), np.radians(-20.0), np.radians(40.0)))
    acc = Q.rotate_inverse(q_true, np.array([0.0, 0.0, G]))
    mag = Q.rotate_inverse(q_true, EARTH_UT)
    hmc = FakeHMC5883L(source=lambda t: mag)
    mpu = FakeMPU6050(source=lambda t: (acc, np.zeros(3)), aux=[hmc])
    made = []

    def factory(url, **opts):
        t = I2CTransport(url, bus_factory=lambda bus: FakeI2CBus([mpu]), **opts)
        made.append(t)
        return t

    p = tmp_path / "i2c.toml"
    p.write_text('[[nodes]]\nname = "node"\ntransport = "i2c:1"\nnode_id = 7\n'
                 '[nodes.ranges]\ngyro_dps = 500\naccel_g = 4\n')
    cfg = config.load(p)
    sink = ListSink()
    sup = Supervisor(links_from_config(cfg), {"node": pipeline_from_config(cfg.nodes[0], cfg)}, [sink],
                     transport_factory=factory)
    sup.start()
    wait_for(lambda: len(sink.outputs) > 150, poll=0.05)
    sup.stop()
    assert made[0].fs_sel == 1 and made[0].afs_sel == 1  # 500 deg/s, 4 g, as configured
    outs = sink.outputs
    assert len(outs) > 100 and all(o.sample.node_id == 7 for o in outs)
    assert outs[-1].counters["lost"] == 0
    assert sum(o.sample.mag is not None for o in outs) > 0.6 * len(outs)  # 75 Hz magnetometer
    err = np.degrees(Q.angle_between(np.array([o.q_sensor for o in outs[50:]]), q_true))
    assert err.max() < 2.0


def test_shipped_i2c_config_sets_the_chips_and_the_filter_to_its_ranges():
    """config/i2c.toml asks for +-2000 deg/s and +-16 g: the transport programs exactly that (not the
    driver's own defaults) and the filter's saturation limits follow."""
    from tests.conftest import REPO

    cfg = config.load(REPO / "config" / "i2c.toml")
    node = cfg.nodes[0]
    (link,) = links_from_config(cfg)
    mpu = FakeMPU6050(source=lambda t: (np.array([0.0, 0.0, G]), np.zeros(3)), aux=[FakeHMC5883L()])
    t = I2CTransport(link.url, bus_factory=lambda bus: FakeI2CBus([mpu]), **link.transport_options)
    assert (t.fs_sel, t.afs_sel) == (3, 3)
    assert (node.ranges.gyro_dps, node.ranges.accel_g) == (2000, 16)
    filt = pipeline_from_config(node, cfg).filter
    assert filt.params["acc_range"] == 16 * G and filt.params["gyr_range"] == np.radians(2000)
