"""Clocks: a device without a clock is timed from its bursty arrivals (every sample, no drift), and a
device clock up to +-0.5 % off nominal is followed by the host mapping."""

from __future__ import annotations

import random

import numpy as np
import pytest

from drivers.sample import HOST_TIME, Sample
from hmcs_daemon.clock import ArrivalClock, ClockMapper
from hmcs_daemon.pipeline import NodePipeline
from tests.test_pipeline import RecordingFilter


def bursty_arrivals(n: int, rate: float, burst_s: float, skew: float = 0.0, seed: int = 0):
    """True sample times of a device ``skew`` off its nominal ``rate`` and their arrival times when a
    link delivers everything produced in each ``burst_s`` at once, plus 2..30 ms of random delay."""
    rng = random.Random(seed)
    t_true = 100.0 + np.arange(n) / (rate * (1.0 + skew))
    arrivals = np.empty(n)
    k = 0
    while k < n:
        end = t_true[k] + burst_s
        j = k
        while j < n and t_true[j] < end:
            j += 1
        arrivals[k:j] = t_true[j - 1] + 0.002 + 0.028 * rng.random()
        k = j
    return t_true, arrivals


@pytest.mark.parametrize("burst_s", [0.1, 1.0])
@pytest.mark.parametrize("skew", [0.0, 0.005, -0.005])
def test_arrival_clock_times_every_sample_of_a_burst_without_drift(burst_s, skew):
    n = 12000  # two minutes at 100 Hz
    t_true, arr = bursty_arrivals(n, 100.0, burst_s, skew, seed=int(burst_s * 10) + int(skew * 1e4))
    ac = ArrivalClock(100.0)
    t = np.array([ac.next(a) for a in arr])
    dt = np.diff(t)
    assert (dt > 0).all()  # nothing stale
    true_dt = 1.0 / (100.0 * (1.0 + skew))
    # once the rate is learnt (after 20 s), each step is the device's real period within 0.1 %
    assert np.abs(dt[2000:] / true_dt - 1).max() < 1e-3, (dt[2000:].min(), dt[2000:].max(), true_dt)
    # and the clock keeps pace with the device: the offset to the true times stays within the burst
    err = (t - t_true) - (t[0] - t_true[0])
    assert np.abs(err).max() < burst_s + 0.05, np.abs(err).max()
    assert np.abs(err[-2000:] - err[-2000:].mean()).max() < 0.01  # no drift at the end
    assert ac.lost == 0


def test_arrival_clock_skips_lost_samples_and_resyncs_after_a_long_silence():
    ac = ArrivalClock(100.0)
    t = [ac.next(10.0 + i * 0.01) for i in range(500)]
    ac.skip(3)  # three rejected lines
    t.append(ac.next(10.0 + 503 * 0.01))
    assert t[-1] - t[-2] == pytest.approx(0.04, abs=1e-6)
    t.append(ac.next(10.0 + 504 * 0.01 + 5.0))  # 5 s of nothing: the device went on
    assert t[-1] - t[-2] == pytest.approx(5.01, abs=0.02) and ac.lost == pytest.approx(500, abs=2)


def test_arrival_clock_rejects_bad_rates():
    for bad in (0.0, -1.0, float("nan"), float("inf"), 1e308):
        with pytest.raises(ValueError):
            ArrivalClock(bad)


def test_pipeline_fuses_every_sample_of_a_clockless_burst_and_counts_stale_apart_from_lost():
    filt = RecordingFilter()
    pipe = NodePipeline("n", filt)
    outs = []
    for i in range(300):  # 3 s of 100 Hz arriving in 1 s bursts
        arrival = 100.0 + (i // 100 + 1) * 1.0
        s = Sample(0, i, arrival, arrival, np.zeros(3), np.array([0, 0, 9.81]), None, flags=HOST_TIME)
        outs.append(pipe.process(s))
    assert all(o is not None for o in outs)
    dts = [c[3] for c in filt.calls[1:]]
    assert min(dts) > 0.009 and max(dts) < 0.011
    assert pipe.counters["stale"] == 0 and pipe.counters["lost"] == 0
    # a node with a device clock sending the same time twice: stale, and not also lost
    pipe2 = NodePipeline("m", RecordingFilter())
    for seq, t in [(0, 1.0), (1, 1.01), (2, 1.01), (3, 1.03)]:
        pipe2.process(Sample(1, seq, t, t, np.zeros(3), np.array([0, 0, 9.81])))
    assert pipe2.counters["stale"] == 1 and pipe2.counters["lost"] == 0


@pytest.mark.parametrize("skew", [0.005, -0.005])
def test_clock_mapper_follows_a_device_clock_half_a_percent_off(skew):
    """The host runs at 1 s per s; the device clock ``skew`` fast or slow. Arrivals come 2..20 ms late;
    the mapping must stay on the true relation (the old 1e-3 clip left a slow clock behind)."""
    rng = random.Random(3)
    m = ClockMapper()
    worst = 0.0
    for i in range(30000):  # five minutes at 100 Hz
        t_host_true = 50.0 + i * 0.01
        t_dev = i * 0.01 * (1.0 + skew)
        mapped = m.update(t_dev, t_host_true + 0.002 + 0.018 * rng.random())
        if i > 6000:
            worst = max(worst, abs(mapped - t_host_true))
    assert abs(m.drift - (1 / (1 + skew) - 1)) < 2e-4
    assert worst < 0.01, worst


def test_a_steady_rate_far_off_nominal_is_not_taken_for_losses():
    """A raw text log replayed at a synthetic byte rate arrives at 87.5 lines/s against a nominal
    100 Hz: steady, no silence, so nothing is counted lost and the times only ever increase."""
    ac = ArrivalClock(100.0)
    t = [ac.next(i / 87.5) for i in range(5000)]
    assert ac.lost == 0 and all(b > a for a, b in zip(t, t[1:]))
