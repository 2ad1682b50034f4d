"""Simulated chip output: counts and scaling per full-scale range, clipping, the 75 Hz magnetometer,
overflow, noise levels, determinism, and the wire-format recording."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.chips import hmc5883l, mpu6050
from drivers.formats.node_frame import FLAG_MAG_FRESH, FLAG_MAG_OVERFLOW, NodeFrameDecoder, unpack_fs
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator import EarthField, SensorConfig, simulate
from hmcs_daemon.simulator import signals as sg
from hmcs_daemon.simulator.motion import NodeMotion, RotationChain, signal_position
from hmcs_daemon.simulator.recording import FUSE_HEADER, stream_bytes, write_recording
from hmcs_daemon.simulator.sensors import simulate_node

QUIET = dict(gyro_noise_dps=0.0, gyro_bias_dps=(0.0, 0.0, 0.0), gyro_bias_walk_dps=0.0, accel_noise=0.0,
             mag_noise_ut=0.0)
T = np.arange(200) / 100.0


def _spin(rate_dps: float) -> NodeMotion:
    return NodeMotion(RotationChain([(np.array([0.0, 0.0, 1.0]), sg.Linear(math.radians(rate_dps)))]))


@pytest.mark.parametrize("range_dps,lsb", [(250, 131.0), (500, 65.5), (1000, 32.8), (2000, 16.4)])
def test_gyro_counts_per_range_and_clipping(range_dps, lsb):
    cfg = SensorConfig(gyro_range_dps=range_dps, **QUIET)
    tr = simulate_node(_spin(100.0), T, cfg, EarthField(), np.random.default_rng(0))
    assert np.all(tr.gyr_counts[:, 2] == round(100.0 * lsb))
    assert np.allclose(tr.gyr[:, 2], math.radians(round(100.0 * lsb) / lsb))
    assert unpack_fs(tr.fs)[1] == mpu6050.gyro_fs_sel(range_dps)
    fast = simulate_node(_spin(1.2 * range_dps), T, cfg, EarthField(), np.random.default_rng(0))
    assert np.all(fast.gyr_counts[:, 2] == 32767)  # saturated, not wrapped


@pytest.mark.parametrize("range_g,lsb", [(2, 16384.0), (4, 8192.0), (8, 4096.0), (16, 2048.0)])
def test_accel_counts_per_range_and_clipping(range_g, lsb):
    cfg = SensorConfig(accel_range_g=range_g, **QUIET)
    still = simulate_node(NodeMotion(RotationChain([quat.IDENTITY])), T, cfg, EarthField(), np.random.default_rng(0))
    assert np.all(still.acc_counts[:, 2] == lsb)  # +1 g up
    assert np.all(still.acc_counts[:, :2] == 0)
    assert np.allclose(still.acc[:, 2], mpu6050.STANDARD_GRAVITY)
    # shaking along x at well over the range
    w = 2 * math.pi * 2.0
    amp = 1.5 * range_g * mpu6050.STANDARD_GRAVITY / (w * w)
    shake = NodeMotion(RotationChain([quat.IDENTITY]), signal_position(sg.Sine(amp, 2.0), None, None))
    tr = simulate_node(shake, T, cfg, EarthField(), np.random.default_rng(0))
    assert tr.acc_counts[:, 0].max() == 32767 and tr.acc_counts[:, 0].min() == -32768


@pytest.mark.parametrize("gain", list(hmc5883l.GAIN_LSB_PER_GAUSS))
def test_mag_counts_per_gain_and_overflow(gain):
    cfg = SensorConfig(mag_gain=gain, **QUIET)
    earth = EarthField(50.0, 60.0)
    tr = simulate_node(NodeMotion(RotationChain([quat.IDENTITY])), T, cfg, earth, np.random.default_rng(0))
    lsb_per_ut = hmc5883l.GAIN_LSB_PER_GAUSS[gain] / hmc5883l.UT_PER_GAUSS
    expect = np.rint(earth.vector * lsb_per_ut)
    fresh = tr.mag_fresh
    assert np.all(tr.mag_counts[fresh] == expect)
    assert np.allclose(tr.mag[fresh], expect / lsb_per_ut)
    # a field beyond the ADC range on x reads -4096 there, and the sample carries no field
    limit_ut = 2047 / lsb_per_ut
    strong = simulate_node(NodeMotion(RotationChain([quat.IDENTITY])), T, cfg, earth, np.random.default_rng(0),
                           disturbance=lambda t: np.tile([1.2 * limit_ut, 0.0, 0.0], (t.shape[0], 1)))
    assert np.all(strong.mag_counts[fresh, 0] == hmc5883l.OVERFLOW)
    assert np.all(strong.flags[fresh] & FLAG_MAG_OVERFLOW)
    assert np.all(np.isnan(strong.mag))


def test_magnetometer_75hz_fresh_pattern_holds_values_between():
    tr = simulate("static", duration=20, seed=0).nodes["node"]
    fresh = tr.mag_fresh
    assert fresh.mean() == pytest.approx(0.75, abs=0.002)
    # never two held samples in a row at 100 Hz against 75 Hz, and a held sample repeats the registers
    held = np.flatnonzero(~fresh)
    assert np.all(np.diff(held) >= 3)
    h = held[held > 0]
    assert np.array_equal(tr.mag_counts[h], tr.mag_counts[h - 1])
    assert np.all(np.isnan(tr.mag[~fresh])) and not np.any(np.isnan(tr.mag[fresh]))
    assert np.all((tr.flags & FLAG_MAG_FRESH).astype(bool) == fresh)


def test_noise_and_bias_levels_are_datasheet_like():
    r = simulate("static", seed=5)
    tr = r.nodes["node"]
    bias_dps = np.degrees(tr.gyro_bias[0])
    assert np.all(np.abs(bias_dps) <= 1.0)
    resid = np.degrees(tr.gyr - tr.gyro_bias)
    assert 0.03 < resid.std(axis=0).mean() < 0.08  # 0.05 deg/s rms plus quantisation
    assert 0.02 < tr.acc.std(axis=0).mean() < 0.05
    drift = np.degrees(np.abs(tr.gyro_bias[-1] - tr.gyro_bias[0]))
    assert np.all(drift < 0.1)  # random walk stays small against the constant part
    assert np.allclose(tr.temp, 30.0 + 0.5 * tr.t / 60.0, atol=0.005)


def test_same_seed_same_run_other_seed_other_run():
    a = simulate("sudden", duration=20, seed=7)
    b = simulate("sudden", duration=20, seed=7)
    c = simulate("sudden", duration=20, seed=8)
    for name in a.nodes:
        for field in ("gyr_counts", "acc_counts", "mag_counts", "flags", "q"):
            assert np.array_equal(getattr(a.nodes[name], field), getattr(b.nodes[name], field))
        assert not np.array_equal(a.nodes[name].gyr_counts, c.nodes[name].gyr_counts)


def test_misalignment_and_iron_distort_the_field():
    earth = EarthField(50.0, 60.0)
    motion = NodeMotion(RotationChain([quat.IDENTITY]))
    cfg = SensorConfig(hard_iron_ut=(10.0, -5.0, 3.0), soft_iron=((1.1, 0.0, 0.0), (0.0, 0.9, 0.0), (0.0, 0.0, 1.0)),
                       **QUIET)
    tr = simulate_node(motion, T, cfg, earth, np.random.default_rng(0))
    expect = np.diag([1.1, 0.9, 1.0]) @ earth.vector + [10.0, -5.0, 3.0]
    assert np.allclose(np.nanmean(tr.mag, axis=0), expect, atol=0.1)
    cfg = SensorConfig(mag_misalignment_deg=(0.0, 0.0, 5.0), **QUIET)
    tr = simulate_node(motion, T, cfg, earth, np.random.default_rng(0))
    m = np.nanmean(tr.mag, axis=0)
    assert math.degrees(math.atan2(-m[0], m[1])) == pytest.approx(-5.0, abs=0.3)


def test_recording_decodes_to_the_traces_si_values(tmp_path):
    r = simulate("static_magnetic", duration=30, seed=2)
    tr = r.nodes["node"]
    paths = write_recording(r, tmp_path)["node"]
    data = paths["bin"].read_bytes()
    assert data == stream_bytes(tr) and len(data) == 35 * len(tr)
    dec = NodeFrameDecoder()
    samples = dec.feed(data, 0.0)
    assert len(samples) == len(tr) and dec.stats.crc_errors == 0
    assert np.array_equal(np.array([s.gyr for s in samples]), tr.gyr)
    assert np.array_equal(np.array([s.acc for s in samples]), tr.acc)
    mag = np.array([np.full(3, np.nan) if s.mag is None else s.mag for s in samples])
    assert np.array_equal(np.isnan(mag), np.isnan(tr.mag))
    assert np.allclose(mag[~np.isnan(mag)], tr.mag[~np.isnan(tr.mag)])
    assert np.allclose([s.t_dev for s in samples], tr.t)
    csv = np.genfromtxt(paths["csv"], delimiter=",", skip_header=1)
    assert paths["csv"].read_text().splitlines()[0] == FUSE_HEADER
    assert np.allclose(csv[:, 1:4], tr.gyr) and np.array_equal(np.isnan(csv[:, 7:]), np.isnan(tr.mag))
    truth = np.genfromtxt(paths["truth"], delimiter=",", names=True)
    assert np.allclose(np.stack([truth[c] for c in ("qw", "qx", "qy", "qz")], axis=1), tr.q, atol=1e-8)
    from drivers.dump import DumpReader

    records = DumpReader(paths["dump"]).read_all()
    assert b"".join(chunk for _, chunk in records) == data
    assert np.allclose([t for t, _ in records], tr.t)


def test_arm_truth_csv_has_segments_and_elbow(tmp_path):
    r = simulate("arm_swing", duration=20, seed=0)
    paths = write_recording(r, tmp_path, prefix="arm")
    truth = np.genfromtxt(paths["forearm"]["truth"], delimiter=",", names=True)
    assert {"seg_qw", "elbow_deg"} <= set(truth.dtype.names)
    assert np.allclose(truth["elbow_deg"], np.degrees(r.extra["elbow_angle"]), atol=1e-6)
