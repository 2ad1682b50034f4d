"""The simulator feeds the register-level fakes; the I2C transport must deliver its samples unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.fakes import FakeClock, FakeHMC5883L, FakeI2CBus, FakeMPU6050
from drivers.formats.node_frame import NodeFrameDecoder, unpack_fs
from drivers.transports.i2c import I2CTransport

simulator = pytest.importorskip("hmcs_daemon.simulator")


def test_simulated_arm_swing_through_the_i2c_path():
    trace = next(iter(simulator.simulate("arm_swing", duration=15.0, seed=1).nodes.values()))
    afs, fs_sel, gain = unpack_fs(trace.fs)
    clock = FakeClock()
    mpu_src = zip(trace.acc_counts.tolist(), trace.gyr_counts.tolist(), trace.temp_counts.tolist())
    fresh = trace.mag_fresh & ~np.isnan(trace.mag).any(axis=1)
    mag_src = iter(trace.mag_counts[fresh].tolist())
    mag = FakeHMC5883L(clock=clock, source=mag_src, units="counts")
    bus = FakeI2CBus([FakeMPU6050(clock=clock, aux=[mag], source=mpu_src, units="counts")])
    url = f"i2c:1?accel_g={(2, 4, 8, 16)[afs]}&gyro_dps={(250, 500, 1000, 2000)[fs_sel]}&mag_gain={gain}"
    t = I2CTransport(url, bus_factory=lambda b: bus, clock=clock, sleep=clock.sleep)
    t.open()
    dec = NodeFrameDecoder()
    out = []
    while clock.now < 1002.5:
        out += dec.feed(*t.read(0.1))
    assert len(out) > 200
    acc = np.array([s.acc for s in out])
    gyr = np.array([s.gyr for s in out])
    # samples drawn during initialisation never reach the FIFO: find where the stream starts
    k0 = int(np.argmin(np.abs(trace.acc[:50] - acc[0]).sum(axis=1)))
    n = len(out)
    np.testing.assert_allclose(acc, trace.acc[k0:k0 + n], atol=1e-9)
    np.testing.assert_allclose(gyr, trace.gyr[k0:k0 + n], atol=1e-9)
    np.testing.assert_allclose([s.temp for s in out], trace.temp[k0:k0 + n], atol=1e-9)
    # every fresh magnetometer reading is one of the simulator's, in order, and none is lost
    got = np.array([s.mag for s in out if s.mag is not None])
    want = trace.mag[fresh]
    idx, j = [], 0
    for g in got:  # ordered match: the next simulator reading equal to the decoded one
        while not np.allclose(want[j], g, atol=1e-9):
            j += 1
        idx.append(j)
        j += 1
    assert np.all(np.diff(idx) == 1), np.flatnonzero(np.diff(idx) != 1)
