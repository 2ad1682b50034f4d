"""NodePipeline: dt from device time, sequence gaps, re-initialisation; ClockMapper: lower envelope."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sample import Sample
from hmcs_daemon.clock import ClockMapper
from hmcs_daemon.fusion.base import OrientationFilter
from hmcs_daemon.pipeline import NodePipeline


class RecordingFilter(OrientationFilter):
    """Integrates nothing; records every call so the tests see exactly what the pipeline passed."""

    name = "record"

    def __init__(self, sample_rate: float = 100.0) -> None:
        super().__init__(sample_rate)
        self.calls: list[tuple] = []
        self.resets = 0
        self.warm_resets: list[tuple] = []

    def update(self, gyr, acc, mag=None, dt=None):
        self.calls.append((np.array(gyr), np.array(acc), None if mag is None else np.array(mag), dt))
        return np.array([1.0, 0.0, 0.0, 0.0])

    def reset(self, keep_bias=False, gap=float("inf")):
        self.resets += 1
        self.warm_resets.append((keep_bias, gap))

    @property
    def quaternion(self):
        return np.array([1.0, 0.0, 0.0, 0.0])

    @property
    def state(self):
        return {}

    @state.setter
    def state(self, value):
        pass

    @property
    def internals(self):
        return {"calls": len(self.calls)}


def sample(seq: int, t_dev: float, t_host: float | None = None, mag=True) -> Sample:
    return Sample(node_id=1, seq=seq % 65536, t_dev=t_dev, t_host=t_dev + 0.02 if t_host is None else t_host,
                  gyr=np.array([0.1, 0.0, 0.0]), acc=np.array([0.0, 0.0, 9.81]),
                  mag=np.array([20.0, 0.0, -40.0]) if mag else None)


def test_dt_from_device_time_not_arrival():
    f = RecordingFilter()
    p = NodePipeline("a", f)
    # bursty arrivals: three samples arrive at once
    for i, t_host in enumerate([1.0, 1.0, 1.0, 1.05]):
        p.process(sample(i, 0.01 * i, t_host))
    dts = [c[3] for c in f.calls]
    assert dts[0] is None
    assert dts[1:] == pytest.approx([0.01, 0.01, 0.01])


def test_gap_uses_true_elapsed_time_and_counts_lost_frames():
    f = RecordingFilter()
    p = NodePipeline("a", f)
    p.process(sample(10, 0.10))
    out = p.process(sample(15, 0.15))  # frames 11..14 lost
    assert f.calls[-1][3] == pytest.approx(0.05)
    assert out.counters["seq_gaps"] == 1 and out.counters["lost"] == 4
    assert out.counters["reinit"] == 0


def test_sequence_wrap_is_not_a_gap():
    p = NodePipeline("a", RecordingFilter())
    p.process(sample(65535, 1.00))
    out = p.process(sample(65536, 1.01))
    assert out.counters["seq_gaps"] == 0 and out.counters["lost"] == 0


def test_long_gap_reinitialises_filter_and_clock():
    f = RecordingFilter()
    p = NodePipeline("a", f, gap_reset_s=1.0)
    for i in range(5):
        p.process(sample(i, 0.01 * i))
    out = p.process(sample(400, 4.0))
    assert f.resets == 1 and f.calls[-1][3] is None
    assert out.counters["reinits"] == 1 and out.counters["reinit"] == 1
    nxt = p.process(sample(401, 4.01))
    assert nxt.counters["reinit"] == 0 and f.calls[-1][3] == pytest.approx(0.01)


def test_clock_step_backwards_reinitialises():
    f = RecordingFilter()
    p = NodePipeline("a", f)
    for i in range(3):
        p.process(sample(100 + i, 50.0 + 0.01 * i))
    out = p.process(sample(0, 0.0, t_host=60.0))  # node rebooted
    assert out is not None and f.resets == 1 and out.counters["reinits"] == 1


def test_duplicate_device_time_dropped():
    f = RecordingFilter()
    p = NodePipeline("a", f)
    p.process(sample(1, 0.01))
    assert p.process(sample(1, 0.01)) is None
    assert p.process(sample(0, 0.00)) is None
    assert p.counters["stale"] == 2 and len(f.calls) == 1


def test_arrival_silence_resets_clock_mapping():
    f = RecordingFilter()
    p = NodePipeline("a", f, gap_reset_s=1.0, silence_reset_s=0.4)
    p.process(sample(0, 0.00, 10.0))
    p.process(sample(1, 0.01, 10.01))
    out = p.process(sample(2, 0.02, 11.0))  # 1 s silence on the link, device time continuous
    assert out.counters["reinit"] == 1 and p.clock.samples == 1


def test_corrector_and_aligner_applied():
    f = RecordingFilter()
    q_mount = np.array([math.cos(0.25), 0.0, 0.0, math.sin(0.25)])

    def corrector(s: Sample) -> Sample:
        return Sample(s.node_id, s.seq, s.t_dev, s.t_host, s.gyr - np.array([0.1, 0.0, 0.0]), s.acc, s.mag, s.temp, s.flags, s.extra)

    p = NodePipeline("a", f, segment="forearm", corrector=corrector, aligner=lambda q: q_mount)
    out = p.process(sample(0, 0.0))
    assert np.allclose(f.calls[0][0], 0.0)
    assert np.allclose(out.q_segment, q_mount) and np.allclose(out.q_sensor, [1, 0, 0, 0])
    assert out.segment == "forearm" and out.euler_deg[2] == pytest.approx(math.degrees(0.5))


def test_mag_none_passed_through():
    f = RecordingFilter()
    p = NodePipeline("a", f)
    p.process(sample(0, 0.0, mag=False))
    assert f.calls[0][2] is None


def test_bad_arguments():
    with pytest.raises(ValueError):
        NodePipeline("a", RecordingFilter(), gap_reset_s=0)
    with pytest.raises(ValueError):
        ClockMapper(window_s=0)


# ----------------------------------------------------------------------------------------- clock

def test_clock_lower_envelope_recovers_offset_and_drift():
    rng = np.random.default_rng(1)
    offset, drift = 1234.5, 50e-6  # host clock runs 50 ppm fast
    c = ClockMapper(window_s=2.0, n_windows=30)
    errs = []
    for i in range(6000):  # 60 s at 100 Hz
        t_dev = 0.01 * i
        true_host = offset + t_dev * (1 + drift)
        delay = 0.003 + rng.exponential(0.02)  # only ever positive, bursty
        mapped = c.update(t_dev, true_host + delay)
        errs.append(mapped - true_host)
    assert c.drift == pytest.approx(drift, abs=15e-6)
    tail = np.array(errs[-1000:])
    # the envelope sits near the minimum delay, far below the mean delay (0.023 s)
    assert np.all(tail > 0.0) and np.all(tail < 0.006)


def test_clock_never_above_an_observation_and_resets():
    c = ClockMapper()
    c.update(0.0, 10.0)
    c.update(0.01, 10.5)
    assert c.to_host(0.01) <= 10.5
    c.update(0.02, 10.015)  # an early arrival lowers the line immediately
    assert c.to_host(0.02) == pytest.approx(10.015)
    c.reset()
    assert not c.valid and math.isnan(c.to_host(1.0))


def test_clock_deterministic():
    rng = np.random.default_rng(3)
    obs = [(0.01 * i, 5.0 + 0.01 * i + rng.exponential(0.01)) for i in range(3000)]
    a, b = ClockMapper(), ClockMapper()
    assert [a.update(*o) for o in obs] == [b.update(*o) for o in obs]


def test_scalar_euler_matches_quaternion_module():
    from hmcs_daemon.fusion import quaternion as Q

    rng = np.random.default_rng(5)
    qs = rng.normal(size=(500, 4))
    qs[0] = [0.5, 0.5, 0.5, 0.5]  # gimbal lock: pitch +90
    qs[1] = [1.0, 0.0, 0.0, 0.0]
    for q in qs:
        assert np.allclose(Q.euler_deg_one(q), Q.to_euler_deg(q), atol=1e-9)


def test_gyro_bias_tracked_at_rest_and_removed():
    from hmcs_daemon.calibration.gyro_bias import RestBiasTracker

    rng = np.random.default_rng(2)
    bias = np.array([0.02, -0.01, 0.005])
    f = RecordingFilter()
    p = NodePipeline("a", f, bias_tracker=RestBiasTracker(100.0))
    outs = []
    for i in range(400):  # 4 s still
        s = sample(i, 0.01 * i)
        s.gyr = bias + rng.normal(0, 0.001, 3)
        s.acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.01, 3)
        s.mag = np.array([20.0, 0.0, -40.0]) + rng.normal(0, 0.1, 3)
        outs.append(p.process(s))
    assert outs[0].counters["bias_valid"] == 0 and outs[-1].counters["bias_valid"] == 1
    assert np.abs(f.calls[0][0] - bias).max() < 0.005  # nothing subtracted before the estimate
    assert np.abs(np.mean([c[0] for c in f.calls[-100:]], axis=0)).max() < 0.001


def test_outputs_compute_their_euler_angles_and_internals_when_read():
    """The pipeline leaves the Euler angles and the filter's internal values to be built on first read:
    what a reader gets is what computing them at once gave."""
    from hmcs_daemon.fusion import quaternion as Q
    from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter

    pipe = NodePipeline("n", AdaptiveHybridFilter(), segment="forearm")
    rng = np.random.default_rng(2)
    for i in range(50):
        s = Sample(1, i, 0.01 * i, 100.0 + 0.01 * i, rng.normal(size=3) * 0.1,
                   np.array([0.1, 0.2, 9.8]) + rng.normal(size=3) * 0.05, np.array([20.0, 5.0, -40.0]))
        out = pipe.process(s)
        want = dict(pipe.filter.internals)
        assert not out.euler_known
        np.testing.assert_array_equal(out.euler_deg, Q.euler_deg_one(out.q_segment))
        assert out.euler_known
        got = dict(out.internals)
        assert got.keys() == want.keys()
        for k, v in want.items():
            if v is None:
                assert got[k] is None, k
            else:
                np.testing.assert_array_equal(got[k], v, err_msg=k)


def _stream() -> list[Sample]:
    """Samples with a lost frame, a stale repeat, a long gap, a step back and a silence in arrivals."""
    out, t, th, seq = [], 1.0, 100.0, 0
    for k in range(120):
        if k == 20:
            seq += 2  # two frames lost
        if k == 40:
            t += 2.0  # a gap longer than gap_reset_s
        if k == 60:
            t -= 5.0  # the device restarted
        if k == 80:
            th += 10.0  # the link fell silent
        out.append(sample(seq & 0xFFFF, t, th))
        if k == 30:
            out.append(sample(seq & 0xFFFF, t, th))  # stale: the same device time again
        seq, t, th = seq + 1, t + 0.01, th + 0.01
    return out


def _fields(o) -> tuple:
    return (o.node, o.sample.seq, o.sample.t_dev, o.q_sensor.tobytes(), o.q_segment.tobytes(),
            sorted(o.counters.items()), sorted(o.sample.extra.items()), o.t_arrival)


def test_a_batch_gives_what_one_sample_at_a_time_gives():
    one = NodePipeline("n", RecordingFilter())
    by_one = [o for o in map(one.process, _stream()) if o is not None]
    batched = NodePipeline("n", RecordingFilter())
    outs: list = []
    stream = _stream()
    for i in range(0, len(stream), 7):  # passes of several samples, split anywhere
        batched.process_batch(stream[i:i + 7], outs)
    assert [_fields(o) for o in outs] == [_fields(o) for o in by_one]
    assert batched.counters == one.counters and one.counters["stale"] == 1 and one.counters["reinits"] >= 3
    assert [c[3] for c in batched.filter.calls] == [c[3] for c in one.filter.calls]


def test_a_batch_adds_the_link_counters_and_goes_on_after_a_failed_sample():
    class FailingOnce(RecordingFilter):
        def update(self, gyr, acc, mag=None, dt=None):
            if len(self.calls) == 2:
                self.calls.append(None)
                raise RuntimeError("bad sample")
            return super().update(gyr, acc, mag, dt)

    pipe = NodePipeline("n", FailingOnce())
    failed: list = []
    outs: list = []
    pipe.process_batch([sample(k, 1.0 + 0.01 * k, 100.0 + 0.01 * k) for k in range(5)], outs,
                       {"drops": 3, "crc_errors": 1}, failed.append)
    assert [o.sample.seq for o in outs] == [0, 1, 3, 4] and [s.seq for s in failed] == [2]
    assert list(outs[0].counters)[-2:] == ["drops", "crc_errors"] and outs[0].counters["drops"] == 3
    with pytest.raises(RuntimeError):  # without on_error the exception propagates
        NodePipeline("m", FailingOnce()).process_batch([sample(k, 1.0 + 0.01 * k) for k in range(3)], [])
