"""The contract every orientation filter keeps, run over every name in the registry.

Motion is generated here from the quaternion helpers with exact ground truth: sensor readings are the
earth references rotated into the body (ENU, specific force Up), plus seeded noise where stated.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion.base import available, create, filter_class

DT = 0.01
RATE = 100.0
G = np.array([0.0, 0.0, 9.80665])  # specific force at rest, ENU
B = np.array([0.0, 24.0, -41.0])  # geomagnetic field, ENU, microtesla (dip about 60 deg)
POSE = quat.from_euler(0.4, -0.3, 2.0)

#: parameters under which each filter estimates a gyroscope bias (GDA only with its zeta)
BIAS_PARAMS = {"gda": {"zeta": 0.015}, "hf": {"zeta": 0.1}, "ekf": {}, "ahf": {}}

NAMES = available()
#: filters whose correction is evaluated at the previous estimate, not at the gyroscope prediction
ONE_SAMPLE_LEAD = {"gda", "ahf"}


def make(name: str, **params):
    """The filter ``name``; skip only while its module does not exist yet."""
    try:
        cls = filter_class(name)
    except ModuleNotFoundError as err:
        if err.name == f"hmcs_daemon.fusion.{name}":
            pytest.skip(f"module of filter {name!r} not written yet")
        raise
    return cls(sample_rate=RATE, **params)


def readings(q: np.ndarray, rng: np.random.Generator | None = None, acc_sd=0.05, mag_sd=0.3):
    """Accelerometer and magnetometer (N, 3) for orientations (N, 4), with optional noise."""
    acc = quat.rotate_inverse(q, G)
    mag = quat.rotate_inverse(q, B)
    if rng is not None:
        acc = acc + rng.normal(0.0, acc_sd, acc.shape)
        mag = mag + rng.normal(0.0, mag_sd, mag.shape)
    return acc, mag


def rotation_path(q0: np.ndarray, rates: np.ndarray) -> np.ndarray:
    """Orientations (N, 4) reached from ``q0`` by body rates (N, 3): sample i applies rate i over DT."""
    out = np.empty((len(rates), 4))
    q = np.asarray(q0, dtype=float)
    for i, w in enumerate(rates):
        if i:
            q = quat.normalize(quat.multiply(q, quat.from_rotation_vector(w * DT)))
        out[i] = q
    return out


def motion(n: int, seed: int = 0):
    """A smooth multi-axis motion: truth (N, 4), gyro (N, 3), acc, mag, with noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    rates = np.stack((1.2 * np.sin(1.3 * t), 0.8 * np.cos(0.7 * t), 1.0 * np.sin(0.4 * t + 1.0)), axis=1)
    q = rotation_path(POSE, rates)
    acc, mag = readings(q, rng)
    gyr = rates + rng.normal(0.0, 0.005, rates.shape)
    return q, gyr, acc, mag


def static(n: int, q=POSE, bias=(0.0, 0.0, 0.0), seed: int = 1, noise: bool = True):
    rng = np.random.default_rng(seed)
    truth = np.tile(q, (n, 1))
    acc, mag = readings(truth, rng if noise else None)
    gyr = np.tile(np.asarray(bias, dtype=float), (n, 1))
    if noise:
        gyr = gyr + rng.normal(0.0, 0.003, gyr.shape)
    return truth, gyr, acc, mag


def err_deg(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.degrees(quat.angle_between(est, truth))


def run(f, gyr, acc, mag):
    return np.array([f.update(g, a, None if m is None else m, DT) for g, a, m in zip(gyr, acc, mag)])


# --------------------------------------------------------------------------------- static & motion
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("axes", [9, 6])
def test_static_pose_is_held(name, axes):
    truth, gyr, acc, mag = static(1500)
    f = make(name)
    est = f.update_batch(gyr, acc, mag if axes == 9 else None, DT)
    e = err_deg(est, truth)
    if axes == 6:
        # without a magnetometer only the inclination is observable: compare the Up axis
        up_est = quat.rotate_inverse(est, [0.0, 0.0, 1.0])
        up_true = quat.rotate_inverse(truth, [0.0, 0.0, 1.0])
        e = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1.0, 1.0)))
    assert e[0] < 2.0  # initialised from the first sample
    assert e.max() < 2.0
    assert e[-500:].mean() < 0.5


@pytest.mark.parametrize("name", NAMES)
def test_tracks_motion(name):
    truth, gyr, acc, mag = motion(2000)
    f = make(name)
    e = err_deg(f.update_batch(gyr, acc, mag, DT), truth)
    assert e.max() < 5.0
    assert e[-1000:].mean() < 2.0


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("angle_deg", [90.0, 180.0])
def test_converges_from_large_initial_error(name, angle_deg):
    """The first sample comes from a pose rotated by ``angle_deg`` (generic axis); the filter must
    find the true pose from the sensors that follow."""
    err = quat.from_axis_angle(np.array([1.0, 2.0, 2.0]) / 3.0, math.radians(angle_deg))
    wrong = quat.multiply(err, POSE)
    truth, gyr, acc, mag = static(6000)
    acc0, mag0 = readings(wrong[None])
    f = make(name)
    q_init = f.update(gyr[0], acc0[0], mag0[0], DT)
    assert err_deg(q_init, POSE) > angle_deg - 5.0
    est = f.update_batch(gyr, acc, mag, DT)
    e = err_deg(est, truth)
    assert e[-100:].max() < 2.0, f"still {e[-1]:.1f} deg off after {len(e) * DT:.0f} s"


@pytest.mark.parametrize("name", NAMES)
def test_constant_rate_integrated_exactly_without_aiding(name):
    """With the accelerometer unusable and no magnetometer, the gyroscope alone is integrated."""
    n = 500
    w = np.array([0.3, -0.8, 0.5])  # rad/s, 0.99 rad/s
    truth = rotation_path(POSE, np.tile(w, (n, 1)))
    acc0, mag0 = readings(POSE[None])
    f = make(name, **({"bias_mode": "off"} if name == "ahf" else {}))
    f.update(np.zeros(3), acc0[0], mag0[0], DT)
    est = np.array([f.update(w, np.zeros(3), None, DT) for _ in range(n - 1)])
    assert f.internals["acc_rejected"] or f.internals.get("acc_invalid")
    # first-order integration loses (|w| dt)^3 / 12 rad per step: under 1e-4 rad over 5 s
    assert np.max(quat.angle_between(est, truth[1:])) < 2e-4


@pytest.mark.parametrize("name", NAMES)
def test_constant_rate_with_consistent_aiding(name):
    n = 1000
    w = np.array([0.0, 0.0, 1.5])
    truth = rotation_path(POSE, np.tile(w, (n, 1)))
    acc, mag = readings(truth)
    f = make(name)
    e = err_deg(f.update_batch(np.tile(w, (n, 1)), acc, mag, DT), truth)
    # filters of Madgwick's form take the gradient at the previous estimate (GDA; the AHF's eqs. 19-20)
    # and settle one sample ahead of a constant rotation (docs/filters.md); the others sit on the truth
    allowance = math.degrees(np.linalg.norm(w) * DT) if name in ONE_SAMPLE_LEAD else 0.0
    assert e.max() < 0.1 + allowance


@pytest.mark.parametrize("name", NAMES)
def test_constant_gyro_bias_is_estimated(name):
    if name not in BIAS_PARAMS:
        pytest.skip(f"{name} does not estimate a bias")
    bias = np.radians([0.6, -0.4, 0.5])  # rad/s, MPU-6050-like
    truth, gyr, acc, mag = static(6000, bias=bias)
    f = make(name, **BIAS_PARAMS[name])
    est = f.update_batch(gyr, acc, mag, DT)
    got = f.internals["bias"]
    assert np.all(np.abs(got - bias) < math.radians(0.1)), np.degrees(got)
    assert err_deg(est[-1], truth[-1]) < 1.0


# ------------------------------------------------------------------------------- state and batch
@pytest.mark.parametrize("name", NAMES)
def test_split_run_equals_one_run(name):
    truth, gyr, acc, mag = motion(600, seed=3)
    gyr = gyr + np.radians([0.5, -0.3, 0.2])
    params = BIAS_PARAMS.get(name, {})
    one = make(name, **params)
    full = run(one, gyr, acc, mag)
    a = make(name, **params)
    first = run(a, gyr[:250], acc[:250], mag[:250])
    b = make(name, **params)
    b.state = a.state
    second = run(b, gyr[250:], acc[250:], mag[250:])
    assert np.array_equal(np.vstack((first, second)), full)
    assert np.array_equal(b.state["q"], one.state["q"])
    # reading the state must not alias the filter's own arrays
    s = one.state
    s["q"][:] = 0.0
    assert np.array_equal(one.quaternion, full[-1])


@pytest.mark.parametrize("name", NAMES)
def test_reset_starts_again(name):
    truth, gyr, acc, mag = motion(200, seed=4)
    f = make(name)
    first = f.update_batch(gyr, acc, mag, DT)
    f.reset()
    again = f.update_batch(gyr, acc, mag, DT)
    np.testing.assert_array_equal(first, again)


@pytest.mark.parametrize("name", NAMES)
def test_update_batch_equals_loop_of_update(name):
    truth, gyr, acc, mag = motion(400, seed=5)
    mag = mag.copy()
    mag[100:150] = np.nan  # 6-axis samples
    rng = np.random.default_rng(6)
    dts = DT * (1.0 + 0.2 * rng.standard_normal(len(gyr)))
    dts[10] = np.nan  # nominal step
    loop = make(name)
    expected = []
    for i in range(len(gyr)):
        m = None if np.isnan(mag[i, 0]) else mag[i]
        d = None if np.isnan(dts[i]) else float(dts[i])
        expected.append(loop.update(gyr[i], acc[i], m, d))
    batch = make(name).update_batch(gyr, acc, mag, dts)
    np.testing.assert_allclose(batch, np.array(expected), rtol=0.0, atol=1e-12)
    scalar_dt = make(name).update_batch(gyr, acc, mag, DT)
    again = make(name)
    np.testing.assert_allclose(
        scalar_dt, [again.update(g, a, None if np.isnan(m[0]) else m, DT) for g, a, m in zip(gyr, acc, mag)],
        rtol=0.0, atol=1e-12,
    )


# ------------------------------------------------------------------------------------ bad inputs
BAD_VECTORS = [
    np.zeros(3),
    np.array([np.nan, 0.0, 1.0]),
    np.array([np.inf, 0.0, 1.0]),
    np.array([0.0, -np.inf, 1.0]),
    np.array([1.0, 2.0]),
    "garbage",
]


@pytest.mark.parametrize("name", NAMES)
def test_bad_inputs_never_crash_nor_poison(name):
    truth, gyr, acc, mag = static(1200, seed=7)
    f = make(name)
    f.update_batch(gyr[:300], acc[:300], mag[:300], DT)
    i = 300
    for bad in BAD_VECTORS + [np.array([0.0, 0.0, 300.0])]:  # 300 m/s^2: saturated
        q = f.update(gyr[i], bad, mag[i], DT)
        assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-9
        it = f.internals
        assert it["acc_rejected"] or it.get("acc_invalid"), repr(bad)
        i += 1
    for bad in BAD_VECTORS + [np.array([0.0, 5000.0, 0.0])]:  # 5000 uT: saturated
        q = f.update(gyr[i], acc[i], bad, DT)
        assert np.all(np.isfinite(q))
        it = f.internals
        assert it["mag_rejected"] or it.get("mag_invalid"), repr(bad)
        i += 1
    for bad in BAD_VECTORS[1:]:  # a zero rate is a valid rate
        q = f.update(bad, acc[i], mag[i], DT)
        assert np.all(np.isfinite(q))
        i += 1
    for bad_dt in (0.0, -0.01, np.nan, np.inf, 1e6, -np.inf):
        q = f.update(gyr[i], acc[i], mag[i], bad_dt)
        assert np.all(np.isfinite(q))
        i += 1
    # everything bad at once
    q = f.update([np.nan] * 3, [np.nan] * 3, [np.nan] * 3, np.nan)
    assert np.all(np.isfinite(q))
    est = f.update_batch(gyr[i:], acc[i:], mag[i:], DT)
    e = err_deg(est, truth[i:])
    assert e.max() < 2.0
    assert np.all(np.isfinite(f.internals["bias"]))
    for v in f.state.values():
        if isinstance(v, np.ndarray):
            assert np.all(np.isfinite(v))


@pytest.mark.parametrize("name", NAMES)
def test_bad_samples_before_initialisation(name):
    truth, gyr, acc, mag = static(300, seed=8)
    f = make(name)
    for _ in range(5):
        q = f.update(gyr[0], np.zeros(3), None, DT)
        assert np.all(np.isfinite(q))
    est = f.update_batch(gyr, acc, mag, DT)
    assert err_deg(est[0], truth[0]) < 2.0


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=25, deadline=None)
@given(
    data=st.lists(
        st.tuples(
            *[st.floats(allow_nan=True, allow_infinity=True, width=64) for _ in range(9)],
            st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_arbitrary_numbers_keep_a_unit_quaternion(name, data):
    f = make(name)
    for row in data:
        g, a, m = np.array(row[0:3]), np.array(row[3:6]), np.array(row[6:9])
        q = f.update(g, a, m, row[9])
        assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-6
    truth, gyr, acc, mag = static(50, seed=9, noise=False)
    assert np.all(np.isfinite(f.update_batch(gyr, acc, mag, DT)))


# ---------------------------------------------------------------------------------------- params
COMMON_BAD = [("sample_rate", 0.0), ("sample_rate", np.nan), ("max_dt", -1.0), ("acc_range", 0.0),
              ("mag_range", "x"), ("no_such_parameter", 1.0)]
SPECIFIC_BAD = {
    "gda": [("beta", -0.1), ("zeta", np.nan), ("q0", [0, 0, 0, 0]), ("bias0", [1, 2]), ("variant", "js")],
    "hf": [("k", 1.5), ("zeta", -1.0), ("rho_a", 0.0), ("iterations", 0), ("q0", [1, 2, 3]),
           ("decouple_heading", 1), ("bias_gate", -1.0), ("bias_max", 0.0)],
    "ekf": [("gyr_noise", 0.0), ("acc_noise", -1.0), ("mag_noise", np.inf), ("mag_ref", [0, 0, 0]),
            ("estimate_bias", "yes"), ("bias_std0", 0.0)],
    "ahf": [("rho_a", -1.0), ("lambda_smoothing", 2.0)],
}


@pytest.mark.parametrize(
    "name,param,value",
    [(n, p, v) for n in NAMES for p, v in COMMON_BAD + SPECIFIC_BAD.get(n, [])],
)
def test_invalid_parameter_raises_value_error_naming_it(name, param, value):
    make(name)  # skips when the module is missing
    with pytest.raises(ValueError, match=param):
        create(name, **({"sample_rate": value} if param == "sample_rate" else {"sample_rate": RATE, param: value}))


@pytest.mark.parametrize("name", NAMES)
def test_internals_expose_flags_and_bias(name):
    truth, gyr, acc, mag = static(10, seed=10)
    f = make(name)
    f.update_batch(gyr, acc, mag, DT)
    it = f.internals
    for key in ("bias", "acc_rejected", "mag_rejected", "acc_error", "mag_error"):
        assert key in it
    assert it["bias"].shape == (3,)
    assert not it["acc_rejected"] and not it["mag_rejected"]
    assert f.quaternion.shape == (4,)
