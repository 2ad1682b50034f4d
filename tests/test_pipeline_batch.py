"""NodePipeline.process_batch gives what NodePipeline.process gives, sample for sample, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sample import HOST_TIME, Sample
from hmcs_daemon.fusion.base import create
from hmcs_daemon.pipeline import BATCH_MIN_SAMPLES, NodePipeline

N = 3000


def _samples(host_time: bool = False, nan_mag_at: int | None = None) -> list[Sample]:
    """A moving node with a 2 s gap (restart), a stale sample, a 6-axis sample in four."""
    rng = np.random.default_rng(7)
    out = []
    t = 0.0
    for i in range(N):
        t += 0.01
        if i == 1000:
            t += 2.0  # longer than gap_reset_s: the filter starts over inside a batch
        t_dev = t - 0.02 if i == 1500 else t  # device time going back: stale
        mag = None if i % 4 == 0 else np.array([0.0, 20.0, -40.0]) + rng.normal(0, 1.0, 3)
        if i == nan_mag_at:
            mag = np.array([np.nan, 20.0, -40.0])
        # arrivals in bursts of five, as a Bluetooth link delivers them
        t_host = 1000.0 + 0.05 * (i // 5) + (0.0 if i < 1000 else 2.0)
        out.append(Sample(3, (i + (2 if i > 2000 else 0)) % 65536, t_dev, t_host, rng.normal(0, 0.5, 3),
                          np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.5, 3), mag, 25.0,
                          HOST_TIME if host_time else 0, {}))
    return out


def _pipeline(filter_name: str = "ahf", **kw) -> NodePipeline:
    return NodePipeline("n", create(filter_name, sample_rate=100.0), segment="forearm_l", **kw)


def _same(a, b) -> None:
    assert (a is None) == (b is None)
    if a is None:
        return
    for field in ("q_sensor", "q_segment", "euler_deg"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), field
    assert a.counters == b.counters
    assert list(a.internals) == list(b.internals)
    for key, x in a.internals.items():
        y = b.internals[key]
        assert type(x) is type(y), key
        if isinstance(x, np.ndarray):
            assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), key
        elif isinstance(x, float) and math.isnan(x):
            assert math.isnan(y), key
        else:
            assert x == y, key
    assert a.sample.t_dev == b.sample.t_dev and a.sample.extra == b.sample.extra
    assert np.array_equal(a.sample.gyr, b.sample.gyr) and a.t_arrival == b.t_arrival
    assert a.node == b.node and a.segment == b.segment


def _run_both(make, samples_a, samples_b, sizes) -> tuple[NodePipeline, NodePipeline]:
    pa, pb = make(), make()
    ref = [pa.process(s) for s in samples_a]
    got = []
    k = 0
    for i in range(10 ** 6):
        if k >= len(samples_b):
            break
        m = sizes[i % len(sizes)]
        got += pb.process_batch(samples_b[k:k + m])
        k += m
    assert len(got) == len(ref)
    for a, b in zip(ref, got):
        _same(a, b)
    assert pa.counters == pb.counters
    assert pa.filter.state.keys() == pb.filter.state.keys()
    for key, v in pa.filter.state.items():
        assert np.array_equal(v, pb.filter.state[key]), key
    return pa, pb


# batches below the threshold (per sample), at it, and large ones that a restart splits
SIZES = [1, BATCH_MIN_SAMPLES - 1, BATCH_MIN_SAMPLES, 97, 400, 5, 1200]


def test_batch_equals_per_sample_with_restart_stale_and_gaps():
    pa, _ = _run_both(_pipeline, _samples(), _samples(), SIZES)
    # the stream exercised what it should
    assert pa.counters["reinits"] == 1 and pa.counters["stale"] == 1 and pa.counters["lost"] == 2


def test_batch_equals_per_sample_for_samples_timed_by_arrival():
    _run_both(_pipeline, _samples(host_time=True), _samples(host_time=True), SIZES)


def test_batch_equals_per_sample_with_calibration_and_alignment():
    def corrector(s: Sample) -> Sample:
        return Sample(s.node_id, s.seq, s.t_dev, s.t_host, s.gyr - 0.01, s.acc * 1.002,
                      None if s.mag is None else s.mag + 1.5, s.temp, s.flags, s.extra)

    turn = np.array([math.cos(0.3), 0.0, 0.0, math.sin(0.3)])

    def aligner(q: np.ndarray) -> np.ndarray:
        w, x, y, z = q
        a, _, _, d = turn
        return np.array([w * a - z * d, x * a + y * d, y * a - x * d, z * a + w * d])

    _run_both(lambda: _pipeline(corrector=corrector, aligner=aligner), _samples(), _samples(), SIZES)


def test_magnetometer_reading_with_nan_is_fused_as_update_does():
    _run_both(_pipeline, _samples(nan_mag_at=1800), _samples(nan_mag_at=1800), [1500, 1500])


@pytest.mark.parametrize("name", ["gda", "hf", "ekf"])
def test_batch_equals_per_sample_for_the_baselines(name):
    n = 600
    _run_both(lambda: _pipeline(name), _samples()[:n], _samples()[:n], [BATCH_MIN_SAMPLES, 200])
