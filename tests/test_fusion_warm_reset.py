"""A warm re-initialisation (``reset(keep_bias=True, gap=...)``): after a link that dropped and came back
the orientation starts over, the gyroscope bias learned of the chip is kept, trusted less by the gap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sample import Sample
from hmcs_daemon.fusion import ahf, base
from hmcs_daemon.pipeline import NodePipeline
from tests.ahf_backends import BACKENDS, simulated_trace

BIAS = np.radians([0.8, -0.5, 0.6])  # rad/s, within the MPU6050's ZRO tolerance
FIELD = np.array([20.0, 0.0, -40.0])  # uT, ENU at the body's rest pose


def _rest(n: int, rng: np.random.Generator):
    """``n`` samples of a node lying flat with a gyroscope bias: gyr, acc, mag (n, 3)."""
    gyr = BIAS + rng.normal(scale=math.radians(0.05), size=(n, 3))
    acc = np.array([0.0, 0.0, 9.81]) + rng.normal(scale=0.02, size=(n, 3))
    mag = FIELD + rng.normal(scale=0.2, size=(n, 3))
    return gyr, acc, mag


def _rested(backend: str = "python", seconds: float = 8.0) -> ahf.AdaptiveHybridFilter:
    f = ahf.AdaptiveHybridFilter(backend=backend)
    f.update_batch(*_rest(int(seconds * 100), np.random.default_rng(3)))
    return f


@pytest.mark.parametrize("backend", BACKENDS)
def test_warm_reset_keeps_the_bias_and_restarts_the_orientation(backend):
    f = _rested(backend)
    before = f.state
    np.testing.assert_allclose(before["bias"], BIAS, atol=math.radians(0.02))  # the rest measured it
    assert before["bias_rest_time"] > 1.0 and before["rest_seen"] == 1.0
    f.reset(keep_bias=True, gap=3.0)
    after = f.state
    assert after["bias"].tobytes() == before["bias"].tobytes()
    tau = f.params["bias_rest_tau"]
    T = before["bias_rest_time"]
    assert after["bias_rest_time"] == T / (1.0 + 3.0 * T / (tau * tau))
    assert after["rest_gyr_noise"] == before["rest_gyr_noise"] and after["gyr_max"] == before["gyr_max"]
    # everything tied to the orientation starts over, as from a cold reset
    cold = ahf.AdaptiveHybridFilter(backend=backend).state
    kept = {"bias", "bias_rest_time", "rest_gyr_noise", "gyr_max"}
    for name, v in cold.items():
        if name not in kept:
            assert np.array_equal(after[name], v), name
    assert after["initialized"] == 0.0 and after["rest_seen"] == 0.0
    # the next sample initialises the orientation from its readings: tilted 30 deg about x
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    acc = np.array([0.0, 9.81 * s, 9.81 * c])
    q = f.update(BIAS, acc, FIELD)
    assert f.internals["reinit"]
    assert abs(abs(2 * math.degrees(math.atan2(q[1], q[0]))) - 30.0) < 1.0
    assert np.array_equal(f.state["bias"], before["bias"])


@pytest.mark.parametrize("backend", BACKENDS)
def test_cold_reset_is_a_fresh_filter(backend):
    f = _rested(backend)
    f.reset()
    assert f._s.tobytes() == ahf.AdaptiveHybridFilter(backend=backend)._s.tobytes()
    f2 = _rested(backend)
    f2.reset(keep_bias=False, gap=3.0)
    assert f2._s.tobytes() == f._s.tobytes()


def test_a_longer_gap_trusts_the_bias_less():
    f = _rested()
    T0 = f.state["bias_rest_time"]
    tau = f.params["bias_rest_tau"]
    Ts = []
    for gap in (0.0, 3.0, 60.0, 3600.0, math.inf):
        g = _rested()
        g.reset(keep_bias=True, gap=gap)
        Ts.append(g.state["bias_rest_time"])
        assert np.array_equal(g.state["bias"], f.state["bias"])  # the mean of the walk is kept
    assert Ts[0] == T0 and Ts[0] > Ts[1] > Ts[2] > Ts[3] > Ts[4] == 0.0
    # the variance N^2 / T grows linearly with the gap, by N^2 / tau^2 per second (the random walk)
    for gap, T in zip((3.0, 60.0, 3600.0), Ts[1:4]):
        assert 1.0 / T - 1.0 / T0 == pytest.approx(gap / (tau * tau), rel=1e-12)
    # an unknown bias stays unknown (no NaN from 0 * inf)
    h = ahf.AdaptiveHybridFilter()
    h.reset(keep_bias=True, gap=math.inf)
    assert h._s.tobytes() == ahf.AdaptiveHybridFilter()._s.tobytes()
    with pytest.raises(ValueError, match="gap"):
        h.reset(keep_bias=True, gap=-1.0)
    with pytest.raises(ValueError, match="gap"):
        h.reset(keep_bias=True, gap=math.nan)


@pytest.mark.skipif(not ahf.accel.available(), reason="_ahf_accel not built")
def test_backends_bit_identical_across_a_warm_reset():
    tr = simulated_trace("arm_swing", 40.0, 1)
    k, resume = 2500, 2800  # the swing cut at 25 s, 3 s lost
    runs = []
    for backend in ("python", "c"):
        f = ahf.AdaptiveHybridFilter(sample_rate=tr.rate, backend=backend)
        f.update_batch(tr.gyr[:k], tr.acc[:k], tr.mag[:k])
        f.reset(keep_bias=True, gap=3.0)
        q = np.array([f.update(tr.gyr[i], tr.acc[i], tr.mag[i]) for i in range(resume, resume + 300)])
        qb = f.update_batch(tr.gyr[resume + 300:], tr.acc[resume + 300:], tr.mag[resume + 300:])
        runs.append((q.tobytes(), qb.tobytes(), f._s.tobytes()))
    assert runs[0] == runs[1]


@pytest.mark.parametrize("name", base.available())
def test_every_filter_takes_a_warm_reset(name):
    f = base.create(name)
    rng = np.random.default_rng(5)
    f.update_batch(*_rest(600, rng))
    bias = f.state.get("bias")
    f.reset(keep_bias=True, gap=3.0)
    assert not f.state["initialized"]  # the orientation starts over
    if bias is not None:  # a filter with a learned bias keeps it
        np.testing.assert_array_equal(f.state["bias"], bias)
    f.reset()
    q = f.update(BIAS, np.array([0.0, 0.0, 9.81]), FIELD)
    assert np.all(np.isfinite(q))


def _pipeline_stream(gap_s: float, back: bool = False) -> list[Sample]:
    """A node at rest for 8 s, a gap of ``gap_s`` device seconds (or a clock stepped back), then 2 s
    tilted 30 deg about x; arrival times follow the device's."""
    rng = np.random.default_rng(7)
    gyr, acc, mag = _rest(1000, rng)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    rot = np.array([[1, 0, 0], [0, c, s], [0, -s, c]])  # earth to body for the tilted half
    acc[800:] = (rot @ np.array([0.0, 0.0, 9.81])) + rng.normal(scale=0.02, size=(200, 3))
    mag[800:] = (rot @ FIELD) + rng.normal(scale=0.2, size=(200, 3))
    out = []
    for i in range(1000):
        t = 0.01 * i + (0.0 if i < 800 else (-20.0 if back else gap_s))
        out.append(Sample(node_id=1, seq=i, t_dev=t + 30.0, t_host=100.0 + 0.01 * i + (gap_s if i >= 800 else 0.0),
                          gyr=gyr[i], acc=acc[i], mag=mag[i]))
    return out


def _run_pipeline(stream, warm: bool):
    f = ahf.AdaptiveHybridFilter()
    p = NodePipeline("a", f, gap_reset_s=1.0, warm_reset=warm)
    outs = [p.process(s) for s in stream]
    return p, outs


def test_pipeline_restarts_warm_after_a_gap_keeping_the_bias():
    stream = _pipeline_stream(5.0)
    pw, outs = _run_pipeline(stream[:800], True)
    bias = pw.filter.state["bias"].copy()
    T = pw.filter.state["bias_rest_time"]
    assert np.allclose(bias, BIAS, atol=math.radians(0.03))
    out = pw.process(stream[800])
    assert out.counters["reinits"] == 1 and out.counters["reinit"] == 1
    st = pw.filter.state
    assert np.array_equal(st["bias"], bias)  # kept, and not moved by the first sample (no rest yet)
    tau = pw.filter.params["bias_rest_tau"]
    gap = stream[800].t_dev - stream[799].t_dev  # the device clock's step, 5 s lost
    assert st["bias_rest_time"] == T / (1.0 + gap * T / (tau * tau))
    # the orientation restarted from the tilted readings: 30 deg about x at once, no slewing
    q = out.q_sensor
    assert abs(abs(2 * math.degrees(math.atan2(q[1], q[0]))) - 30.0) < 1.0
    # the cold pipeline (the default) forgets the bias; its first start is cold either way
    pc, outs_c = _run_pipeline(stream[:801], False)
    assert pc.counters["reinits"] == 1
    assert not np.any(pc.filter.state["bias"])
    _, first_w = _run_pipeline(stream[:800], True)
    assert [o.q_sensor.tobytes() for o in first_w] == [o.q_sensor.tobytes() for o in outs_c[:800]]
    # over the 2 s after the gap (still, tilted) the warm filter's bias stays the chip's
    for s in stream[801:]:
        pw.process(s)
    assert np.allclose(pw.filter.state["bias"], BIAS, atol=math.radians(0.03))


def test_pipeline_restarts_cold_after_a_clock_step_back():
    pw, _ = _run_pipeline(_pipeline_stream(0.0, back=True)[:801], True)
    assert pw.counters["reinits"] == 1
    assert not np.any(pw.filter.state["bias"])


def test_pipeline_warm_after_a_silence_uses_its_time():
    """An arrival silence with the device clock continuing: the gap is the device time elapsed."""
    rng = np.random.default_rng(9)
    gyr, acc, mag = _rest(1000, rng)
    f = ahf.AdaptiveHybridFilter()
    p = NodePipeline("a", f, gap_reset_s=1.0, silence_reset_s=2.0, warm_reset=True)
    for i in range(800):
        p.process(Sample(1, i, 30.0 + 0.01 * i, 100.0 + 0.01 * i, gyr[i], acc[i], mag[i]))
    T = f.state["bias_rest_time"]
    # the device's clock moved 0.5 s (within gap_reset_s), the arrivals were silent for 4 s
    out = p.process(Sample(1, 800, 30.0 + 8.49, 100.0 + 7.99 + 4.0, gyr[800], acc[800], mag[800]))
    assert out.counters["reinits"] == 1
    tau = f.params["bias_rest_tau"]
    assert f.state["bias_rest_time"] == pytest.approx(T / (1.0 + 0.5 * T / (tau * tau)), rel=1e-9)
