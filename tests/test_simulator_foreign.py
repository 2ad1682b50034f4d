"""The independent arm-swing generator (simulator.foreign) and the AHF on it at other sample rates.

The generator shares no motion or sensor code with the scenarios, so its truth is checked on its own:
the rate integrates to the orientation, the readings at rest are gravity and the field, the noise
follows the datasheet densities. Then the AHF at 50, 100 and 200 Hz: what its time constants do
takes the same seconds at every rate (a constant per sample would not), and a swing loses only what
sampling it more coarsely loses.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion.base import create
from hmcs_daemon.simulator import foreign

QUIET = dict(gyro_density_dps=0.0, accel_density_ug=0.0, mag_noise_ut=0.0, gyro_bias_dps=0.0)


def _rmse_after(q, run, t0=10.0):
    e = np.degrees(metrics.total_error(q, run.q))[run.t >= t0]
    return float(np.sqrt(np.mean(e * e)))


def test_the_rate_integrates_to_the_orientation():
    cfg = foreign.ForeignConfig(rate=1000.0, duration=10.0, gyro_range_dps=2000.0, **QUIET)
    run = foreign.simulate_arm(cfg, seed=1)
    assert np.degrees(np.abs(run.gyr)).max() > 150.0  # a real swing
    q = run.q[0].copy()
    dt = 1.0 / run.rate
    for w0, w1 in zip(run.gyr[:-1], run.gyr[1:]):
        q = quat.multiply(q, quat.from_rotation_vector(0.5 * (w0 + w1) * dt + np.cross(w0, w1) * dt * dt / 12.0))
    # 10 s of a 300 deg/s swing integrated from counts of 0.061 deg/s: the orientation is kept
    assert float(np.degrees(quat.angle_between(q, run.q[-1]))) < 0.2


def test_the_readings_at_rest_are_gravity_and_the_field():
    cfg = foreign.ForeignConfig(duration=5.0, rest_s=10.0, gravity=9.81, field_ut=30.0, dip_deg=20.0, **QUIET)
    run = foreign.simulate_arm(cfg, seed=2)
    up = quat.rotate(run.q, run.acc / np.linalg.norm(run.acc, axis=1, keepdims=True))
    np.testing.assert_allclose(up, np.broadcast_to([0.0, 0.0, 1.0], up.shape), atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(run.acc, axis=1), 9.81, atol=5e-3)  # 8 g range: 2.4 mm/s^2 counts
    b = quat.rotate(run.q, run.mag)
    d = math.radians(20.0)
    np.testing.assert_allclose(b, np.broadcast_to([0.0, 30.0 * math.cos(d), -30.0 * math.sin(d)], b.shape), atol=0.1)
    assert np.all(run.gyr == 0.0)


@pytest.mark.parametrize("rate", [50.0, 200.0])
def test_the_noise_follows_the_datasheet_density(rate):
    cfg = foreign.ForeignConfig(rate=rate, duration=60.0, rest_s=100.0, gyro_bias_dps=0.0)
    run = foreign.simulate_arm(cfg, seed=3)
    band = math.sqrt(rate / 2.0)
    gyr_sd = float(np.degrees(np.std(run.gyr, axis=0)).mean())
    assert gyr_sd == pytest.approx(0.005 * band, rel=0.1)
    acc_sd = float(np.std(run.acc, axis=0).mean())
    assert acc_sd == pytest.approx(400e-6 * 9.80665 * band, rel=0.1)
    assert float(np.std(run.mag, axis=0).mean()) == pytest.approx(0.2, rel=0.1)


def test_the_bias_at_rest_is_learned_in_the_same_seconds_at_50_100_200_hz():
    """A still sensor with a 1 deg/s bias: the time until the bias estimate is within 10 % (2 %) of
    the truth is set by the rest detector's and the bias's time constants, which are in seconds, so it
    is the same at every rate (measured 2.8 s and 6.0 s). Counted in samples instead, a constant would
    move it by its rate ratio (rest_time in samples: 2.2 / 2.8 / 3.9 s at 50 / 100 / 200 Hz)."""
    b = np.radians([1.0, -0.8, 0.6])
    times = {}
    for rate in (50.0, 100.0, 200.0):
        run = foreign.simulate_arm(foreign.ForeignConfig(rate=rate, rest_s=100.0, duration=12.0, gyro_bias_dps=0.0),
                                   seed=3)
        _, iv = create("ahf", sample_rate=rate).update_batch(run.gyr + b, run.acc, run.mag, internals=True)
        err = np.linalg.norm(iv["bias"] - b, axis=1) / np.linalg.norm(b)
        assert err[-1] < 0.02
        times[rate] = (run.t[np.argmax(err < 0.1)], run.t[np.argmax(err < 0.02)])
    for rate in (50.0, 200.0):
        for k in (0, 1):
            assert times[rate][k] == pytest.approx(times[100.0][k], rel=0.1), times


def test_the_same_swing_at_50_100_200_hz_loses_only_what_the_sampling_loses():
    """Swinging at 300 deg/s the error of sampling the rotation grows with the step: at most in
    proportion to dt (measured 1.94 / 0.92 / 0.46 deg at 50 / 100 / 200 Hz), with the highest rate the
    best; still (the arm hanging after the rest), the error is the same at every rate."""
    errs = {}
    for name, kw in (("still", dict(amplitude=0.0, sway_m=0.0)), ("swing", {})):
        for rate in (50.0, 100.0, 200.0):
            run = foreign.simulate_arm(foreign.ForeignConfig(rate=rate, rest_s=10.0, duration=30.0, **kw), seed=3)
            q = create("ahf", sample_rate=rate).update_batch(run.gyr, run.acc, run.mag)
            errs[name, rate] = _rmse_after(q, run)
    still = [errs["still", r] for r in (50.0, 100.0, 200.0)]
    assert max(still) < 0.3 and max(still) < 1.5 * min(still), still
    sw = {r: errs["swing", r] for r in (50.0, 100.0, 200.0)}
    assert sw[200.0] < sw[100.0] < sw[50.0] < 1.3 * 2.0 * sw[100.0], sw
    assert sw[100.0] < 1.5, sw


def test_the_benchmark_rows():
    from hmcs_daemon.simulator import accuracy as acc

    sets = acc.foreign_datasets([100], progress=False)
    names = [d.name for d in sets]
    assert names[:5] == list(foreign.FOREIGN_ARM)
    assert {"arm_swing_low_noise/upper_arm", "arm_swing_25ut_dip0/forearm", "arm_swing_65ut_dip75/forearm",
            "arm_swing_gyro_tolerance/forearm", "fast_spin_gyro_tolerance"} <= set(names)
    # the tolerance rows are their scenario's motion and draws with only the gyroscope's sensitivity changed
    by = {d.name: d.recordings[0] for d in sets}
    plain = acc.scenario_datasets(["fast_spin"], [100], progress=False)[0].recordings[0]
    tol = by["fast_spin_gyro_tolerance"]
    assert np.array_equal(tol.acc, plain.acc) and np.array_equal(tol.q_ref, plain.q_ref)
    assert 0.0 < np.max(np.abs(tol.gyr - plain.gyr)) < 0.05 * np.max(np.abs(plain.gyr))
    rates = {d.name: d.recordings[0].rate for d in sets}
    assert (rates["foreign_arm_50hz"], rates["foreign_arm_200hz"], rates["arm_swing_low_noise/forearm"]) == (50, 200, 100)
    for d in sets:
        rec = d.recordings[0]
        assert d.group == "foreign" and d.seeds == [100]
        assert rec.q_ref.shape == (rec.gyr.shape[0], 4) and not rec.mask[: int(9.9 * rec.rate)].any()
        assert rec.mask[int(10 * rec.rate):].all()
