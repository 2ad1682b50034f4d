"""The compiled AHF step agrees with the pure-Python reference (to 1e-9; in practice bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion import accel, ahf
from tests.ahf_backends import run_states, simulated_trace

pytestmark = pytest.mark.skipif(not accel.available(), reason="_ahf_accel not built")


def _pair(**kw):
    return (ahf.AdaptiveHybridFilter(backend="python", **kw), ahf.AdaptiveHybridFilter(backend="c", **kw))


def _assert_same_state(a, b, tol=1e-9):
    sa, sb = a.state, b.state
    for k in sa:
        np.testing.assert_allclose(np.asarray(sa[k]), np.asarray(sb[k]), atol=tol, rtol=0, err_msg=k)


def test_layouts_match():
    mod = accel.module()
    assert mod.N_PARAMS == ahf.N_PARAMS
    assert mod.N_STATE == ahf.N_STATE == sum(n for _, n in ahf.STATE_FIELDS)


def test_a_build_for_another_layout_is_not_used_and_says_so_once(monkeypatch):
    monkeypatch.setattr(accel, "LAYOUT_VERSION", accel.LAYOUT_VERSION + 1000)
    monkeypatch.setattr(accel, "_stale_warned", False)
    with pytest.warns(RuntimeWarning, match="built for state layout .* rebuild"):
        assert accel.module() is None
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert accel.module() is None  # the second look is silent
        assert accel.resolve_backend("auto") == "python"
    with pytest.raises(ValueError, match="not built"):
        accel.resolve_backend("c")


def _garbage_input(n, rng):
    gyr = rng.normal(0, 1.0, (n, 3))
    acc = rng.normal(0, 3.0, (n, 3)) + [0, 0, 9.81]
    mag = rng.normal(0, 10.0, (n, 3)) + [0, 20, -40]
    mag[::7] = np.nan
    acc[5::50] = 0.0
    acc[17::97] = [0.0, 0.0, 200.0]  # saturated
    gyr[3::77] = np.inf
    mag[11::61] = [1e4, 0, 0]
    dt = np.full(n, 0.01)
    dt[::13] = -1.0
    dt[::101] = 3.0
    dt[::37] = np.nan
    return gyr, acc, mag, dt


@pytest.mark.parametrize("kw", [{}, dict(continuous=False), dict(mag_consistency=10.0, mag_tau=0.0),
                                dict(continuous=False, decouple_heading=False, bias_mode="paper", gain=1.0),
                                dict(reject=False, limit_step=False, lambda_min=0.0),
                                dict(acc_tau=1.5, lambda_errors="estimate", correct_predicted=False),
                                dict(acc_tau=0.0, gyr_average=True),
                                dict(acc_raw_angle=0.0, gyr_average=True, rest_bias_rate=0.05)])
def test_long_random_input_agrees(kw):
    rng = np.random.default_rng(11)
    gyr, acc, mag, dt = _garbage_input(15000, rng)
    p, c = _pair(**kw)
    qp = p.update_batch(gyr, acc, mag, dt)
    qc = c.update_batch(gyr, acc, mag, dt)
    assert np.abs(qp - qc).max() < 1e-9
    _assert_same_state(p, c)


def test_per_sample_agrees_for_every_input_type():
    rng = np.random.default_rng(12)
    gyr, acc, mag, dt = _garbage_input(2000, rng)
    p, c = _pair()
    for i in range(len(gyr)):
        m = None if np.isnan(mag[i]).any() else mag[i]
        kind = i % 4
        if kind == 1:
            args = (gyr[i].tolist(), tuple(acc[i]), None if m is None else list(m), float(dt[i]))
        elif kind == 2:
            args = (gyr[i].astype(np.float32), acc[i].astype(np.float32), m, np.float64(dt[i]))
        elif kind == 3:
            args = (np.round(np.nan_to_num(gyr[i], posinf=99.0)).astype(int),
                    np.round(acc[i]).astype(np.int16), m, None)
        else:
            args = (gyr[i], acc[i], m, dt[i])
        qp = p.update(*args)
        qc = c.update(*args)
        assert np.abs(qp - qc).max() < 1e-9, i
        assert p.internals["flags"] == c.internals["flags"], i
    _assert_same_state(p, c)


def test_per_sample_update_reads_strided_rows_and_returns_a_fresh_copy():
    """The compiled call reads (3,) float64 views of any stride (numpy's C API when built with its
    headers) as the Python reference does, bit for bit, and returns a new (4,) array each time."""
    rng = np.random.default_rng(13)
    gyr, acc, mag, dt = _garbage_input(600, rng)
    wide = [np.repeat(a, 2, axis=1)[:, ::2] for a in (gyr, acc, mag)]  # rows with a stride of 16 bytes
    p, c = _pair()
    previous = None
    for i in range(len(gyr)):
        m = None if np.isnan(mag[i]).any() else wide[2][i]
        qp = p.update(wide[0][i], wide[1][i], m, float(dt[i]))
        qc = c.update(wide[0][i], wide[1][i], m, float(dt[i]))
        assert qc.dtype == np.float64 and qc.shape == (4,) and qc.flags["OWNDATA"] and qc.flags["WRITEABLE"]
        assert qp.tobytes() == qc.tobytes(), i
        if previous is not None:
            assert not np.shares_memory(previous, qc)
        previous = qc
    _assert_same_state(p, c)


def test_state_moves_between_backends():
    rng = np.random.default_rng(13)
    gyr, acc, mag, dt = _garbage_input(3000, rng)
    p, c = _pair()
    p.update_batch(gyr[:1500], acc[:1500], mag[:1500], dt[:1500])
    c.state = p.state
    qc = c.update_batch(gyr[1500:], acc[1500:], mag[1500:], dt[1500:])
    qp = p.update_batch(gyr[1500:], acc[1500:], mag[1500:], dt[1500:])
    assert np.abs(qp - qc).max() < 1e-9


@pytest.mark.parametrize("scenario,kw", [("arm_swing", {}), ("static_magnetic", {}), ("sudden", {}),
                                         ("slow_rotation", {}), ("arm_swing", dict(gyr_average=True))])
def test_simulated_motion_agrees(scenario, kw):
    scenarios = pytest.importorskip("hmcs_daemon.simulator.scenarios")
    result = scenarios.simulate(scenario, duration=20.0, seed=3)
    for trace in result.nodes.values():
        p, c = _pair(**kw)
        qp = p.update_batch(trace.gyr, trace.acc, trace.mag)
        qc = c.update_batch(trace.gyr, trace.acc, trace.mag)
        assert np.abs(qp - qc).max() < 1e-9
        _assert_same_state(p, c)


def _states(backend, kw, gyr, acc, mag, dt):
    """q and the full state after every sample from the batch entry point of one backend."""
    return run_states(backend, gyr, acc, mag, dt, **kw)


# the saturation limits of a node with +-250 deg/s, +-2 g (the simulator's default node)
_NODE_RANGES = dict(gyr_range=np.radians(250.0), acc_range=2 * 9.80665, mag_range=800.0)


@pytest.mark.parametrize("kw", [{}, dict(continuous=False), dict(ahf.PAPER_PARAMETERS), _NODE_RANGES,
                                dict(continuous=False, **_NODE_RANGES),
                                dict(continuous=False, decouple_heading=False, bias_mode="adaptive",
                                     reinit_angle=5.0, recovery_time=0.2),
                                dict(gyr_average=True, lambda_errors="reference", mag_consistency=10.0),
                                dict(bias_rest_kalman=False), dict(heading_drift=False), dict(recovery_split=False),
                                dict(recovery_tilt=False),
                                dict(mag_weight_angle=False), dict(heading_field_time=True), dict(heading_field_spread=True),
                                dict(heading_field_spread=True, heading_field_time=True), dict(clip_heading_mix=False),
                                dict(bias_motion_kalman=True),
                                dict(rest_gate_sigma=3.0), dict(rest_gate_sigma=3.0, bias_motion_kalman=True),
                                dict(mag_ref_follow=True), dict(mag_ref_follow=True, rest_gate_sigma=3.0),
                                dict(acc_mean_time=0.05), dict(bias_motion_mean=False),
                                dict(bias_motion_mean=True, bias_motion_kalman=True),
                                dict(bias_motion_mean=True, gait_incl_time=9.0),
                                dict(gait_incl_time=9.0), dict(gait_incl_time=9.0, bias_motion_kalman=True),
                                dict(gait_incl_time=0.0), dict(gait_lever=0.0)])
def test_states_bit_identical(kw):
    """Every state value after every sample is the same double in both backends (not merely close):
    garbage input (invalid, saturated, 6-axis samples, bad dt) then simulated motion."""
    pytest.importorskip("hmcs_daemon.simulator.scenarios")
    gyr, acc, mag, dt = _garbage_input(2000, np.random.default_rng(4))
    trace = simulated_trace("sudden", 20.0, 5)
    gyr = np.vstack((gyr, trace.gyr))
    acc = np.vstack((acc, trace.acc))
    mag = np.vstack((mag, trace.mag))
    dt = np.concatenate((dt, np.full(trace.gyr.shape[0], np.nan)))
    qp, sp = _states("python", kw, gyr, acc, mag, dt)
    qc, sc = _states("c", kw, gyr, acc, mag, dt)
    assert qp.tobytes() == qc.tobytes()
    bad = np.flatnonzero(np.any(sp.view(np.int64) != sc.view(np.int64), axis=1))
    assert bad.size == 0, f"states differ from sample {bad[:1]}"


def _update_states(backend, kw, rows):
    """The full state after every per-sample ``update`` (the daemon's path) of a fresh filter."""
    f = ahf.AdaptiveHybridFilter(backend=backend, **kw)
    states = np.empty((len(rows), ahf.N_STATE))
    for i, (g, a, m, d) in enumerate(rows):
        f.update(g, a, m, d)
        states[i] = f._s
    return states


@pytest.mark.parametrize("kw", [{}, _NODE_RANGES, dict(continuous=False), dict(acc_mean_time=0.05)])
def test_update_states_bit_identical(kw):
    """The per-sample ``update`` (not the batch loop) gives the same doubles in both backends from a
    fresh start: the start-up, an N-pose rest then an arm swing (rest level, the rest bias's first
    update and prediction, recovery), a noisy stillness (the rest level's smooth band), then garbage rows (invalid and saturated readings, 6-axis
    samples, bad dt) given as arrays, lists and tuples."""
    pytest.importorskip("hmcs_daemon.simulator.scenarios")
    trace = simulated_trace("arm_demo", 15.0, 3)
    rows = [(trace.gyr[i], trace.acc[i], trace.mag[i], None) for i in range(trace.gyr.shape[0])]
    # held still with a gyroscope as noisy as the rest threshold: the rest level's smooth band
    rng = np.random.default_rng(8)
    for _ in range(800):
        rows.append((rng.normal(0.0, 0.02, 3), rng.normal(0.0, 0.2, 3) + [0.0, 0.0, 9.81],
                     rng.normal(0.0, 0.3, 3) + [0.0, 20.0, -40.0], 0.01))
    gyr, acc, mag, dt = _garbage_input(600, np.random.default_rng(9))
    for i in range(gyr.shape[0]):
        m = None if np.isnan(mag[i]).any() else (tuple(mag[i]) if i % 4 == 1 else mag[i])
        d = None if np.isnan(dt[i]) else float(dt[i])
        rows.append((list(gyr[i]) if i % 3 == 2 else gyr[i], acc[i], m, d))
    sp = _update_states("python", kw, rows)
    sc = _update_states("c", kw, rows)
    bad = np.flatnonzero(np.any(sp.view(np.int64) != sc.view(np.int64), axis=1))
    assert bad.size == 0, f"states differ from sample {bad[:1]}"
    assert np.any(sp[:, ahf.S_REST_SEEN] > 0.0) and np.all(np.isfinite(sp[:, ahf.S_Q]))


def test_python_update_rereads_the_state_after_other_writers():
    """The plain-Python ``update`` keeps the state's list between samples; every other writer of the
    state (reset, ``state = ...``, the batch, ``update_rows``, a write into the array) must be seen by
    the next ``update``, exactly as the compiled backend sees it."""
    pytest.importorskip("hmcs_daemon.simulator.scenarios")
    tr = simulated_trace("arm_demo", 15.0, 2)
    g, a, m = tr.gyr, tr.acc, tr.mag
    fp, fc = _pair()
    other = ahf.AdaptiveHybridFilter(backend="c")
    other.update_batch(g[:150], a[:150], m[:150])
    snapshot = other.state

    def run(f, lo, hi):
        return np.array([f.update(g[i], a[i], m[i], None) for i in range(lo, hi)])

    writers = [
        lambda f: f.reset(),
        lambda f: setattr(f, "state", snapshot),
        lambda f: f.update_batch(g[300:340], a[300:340], m[300:340]),
        lambda f: f.update_rows(list(g[340:360]), list(a[340:360]), list(m[340:360]), [None] * 20,
                                np.empty((20, 4)), None),
        lambda f: f._s.__setitem__(slice(0, 4), [0.0, 1.0, 0.0, 0.0]),
    ]
    lo = 0
    for write in writers:
        for f in (fp, fc):
            qs = run(f, lo, lo + 50)
            assert np.all(np.isfinite(qs))
        assert fp._s.tobytes() == fc._s.tobytes()
        write(fp)
        write(fc)
        assert fp._s.tobytes() == fc._s.tobytes()
        lo += 50
    assert np.array_equal(run(fp, lo, lo + 100), run(fc, lo, lo + 100))
    assert fp._s.tobytes() == fc._s.tobytes()
