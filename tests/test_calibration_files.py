"""The per-node calibration file: round trip, refusal for other full-scale settings, application."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hmcs_daemon.calibration.apply import SensorCalibration
from hmcs_daemon.calibration.files import (AccelCal, CalibrationFile, FullScale, GyroCal, MagCal, load_calibration,
                                           save_calibration)
from hmcs_daemon.errors import CalibrationError

FS = FullScale(gyro_dps=2000, accel_g=4, mag_gain=1)


def make_cal() -> CalibrationFile:
    rng = np.random.default_rng(1)
    return CalibrationFile(
        node="upper_arm", full_scale=FS, date="2026-12-13T11:00:00Z",
        chips={"mpu": "MPU6050", "mpu_who_am_i": 0x68, "mag": "HMC5883L"},
        gyro=GyroCal(rng.normal(size=3) * 0.01, 29.5, 500),
        accel=AccelCal(rng.normal(size=3) * 0.1, np.eye(3) + rng.normal(size=(3, 3)) * 0.01, "full", 0.0042),
        mag=MagCal(rng.normal(size=3) * 20, np.eye(3) + rng.normal(size=(3, 3)) * 0.05, 49.87, 0.0061, 0.93, 812),
    )


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_round_trip(tmp_path, suffix):
    cal = make_cal()
    path = save_calibration(cal, tmp_path / f"upper_arm{suffix}")
    back = load_calibration(path, full_scale=FS, node="upper_arm")
    assert back.node == cal.node and back.full_scale == FS and back.date == cal.date and back.chips == cal.chips
    assert np.array_equal(back.gyro.bias, cal.gyro.bias) and back.gyro.temperature_c == 29.5
    assert np.array_equal(back.accel.matrix, cal.accel.matrix) and back.accel.model == "full"
    assert np.array_equal(back.mag.soft_iron, cal.mag.soft_iron) and np.array_equal(back.mag.hard_iron, cal.mag.hard_iron)
    assert (back.mag.field_norm, back.mag.coverage, back.mag.n_samples) == (49.87, 0.93, 812)
    # saving again gives the same text
    again = save_calibration(back, tmp_path / f"again{suffix}")
    assert again.read_text() == path.read_text()


def test_partial_file_round_trips(tmp_path):
    cal = CalibrationFile(node="n1", full_scale=FullScale(500, 8, None), gyro=GyroCal(np.array([0.01, 0.0, -0.02])))
    back = load_calibration(save_calibration(cal, tmp_path / "n1.toml"))
    assert back.accel is None and back.mag is None and back.full_scale.mag_gain is None
    assert np.array_equal(back.gyro.bias, cal.gyro.bias)


def test_other_full_scale_settings_are_refused(tmp_path):
    path = save_calibration(make_cal(), tmp_path / "upper_arm.toml")
    other = FullScale(gyro_dps=500, accel_g=4, mag_gain=1)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path, full_scale=other)
    msg = str(info.value)
    assert str(path) in msg and "gyro 2000 dps" in msg and "gyro 500 dps" in msg


def test_wrong_node_and_bad_files_are_refused(tmp_path):
    path = save_calibration(make_cal(), tmp_path / "upper_arm.toml")
    with pytest.raises(CalibrationError, match="for node 'upper_arm', not 'forearm'"):
        load_calibration(path, node="forearm")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.toml")
    bad = tmp_path / "bad.json"
    d = json.loads(json.dumps({"schema_version": 1, "node": "x", "full_scale": {"gyro_dps": 2000, "accel_g": 4},
                               "mag": {"hard_iron": [1, 2], "soft_iron": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                                       "field_norm": 50}}))
    bad.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=r"bad.json: mag.hard_iron must be 3"):
        load_calibration(bad)
    bad.write_text(json.dumps({"schema_version": 1, "node": "x", "full_scale": {"gyro_dps": 300, "accel_g": 4}}))
    with pytest.raises(CalibrationError, match="gyro_dps"):
        load_calibration(bad)
    bad.write_text(json.dumps({"schema_version": 1, "node": "x", "full_scale": {"gyro_dps": 250, "accel_g": 2},
                               "units": {"gyro": "deg/s"}}))
    with pytest.raises(CalibrationError, match="units.gyro"):
        load_calibration(bad)


def test_sensor_calibration_apply():
    cal = make_cal()
    sc = SensorCalibration.from_file(cal)
    gyr, acc, mag = np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 9.8]), np.array([10.0, 20.0, -40.0])
    g, a, m = sc.apply(gyr, acc, mag)
    assert np.allclose(g, gyr - cal.gyro.bias)
    assert np.allclose(a, cal.accel.matrix @ (acc - cal.accel.offset))
    assert np.allclose(m, cal.mag.soft_iron @ (mag - cal.mag.hard_iron))
    assert sc.apply(gyr, acc, None)[2] is None
    # batches broadcast
    G, A, M = sc.apply(np.tile(gyr, (5, 1)), np.tile(acc, (5, 1)), np.tile(mag, (5, 1)))
    assert np.allclose(M[3], m) and np.allclose(A[0], a)
    g0, a0, m0 = SensorCalibration.identity().apply(gyr, acc, mag)
    assert np.array_equal(g0, gyr) and np.array_equal(a0, acc) and np.array_equal(m0, mag)
    with pytest.raises(ValueError):
        SensorCalibration(gyro_bias=[1.0, 2.0])


def test_toml_writer_round_trips_any_values():
    import math
    import tomllib

    from hypothesis import given, settings
    from hypothesis import strategies as st

    from hmcs_daemon.calibration.files import dumps_toml

    scalars = st.one_of(st.floats(allow_nan=False), st.integers(-2**63, 2**63 - 1), st.booleans(),
                        st.text(max_size=20))
    keys = st.text(min_size=1, max_size=10)
    tables = st.dictionaries(keys, st.one_of(scalars, st.lists(st.floats(allow_nan=False), max_size=4)), max_size=5)
    docs = st.dictionaries(keys, st.one_of(scalars, tables), max_size=5)

    @settings(max_examples=100, deadline=None)
    @given(docs)
    def check(d):
        assert tomllib.loads(dumps_toml(d, header="x\ny")) == d

    check()
    assert math.isnan(tomllib.loads(dumps_toml({"v": float("nan")}))["v"])
