"""Rerun sink: each row's orientation is logged as soon as the logger has it, the time series wait for
their pass; the fast native route and the public calls write the same file."""

from __future__ import annotations

import threading

import numpy as np

from hmcs_daemon.sinks.rerun_sink import RerunSink, _Writer
from tests.rrd_reader import read_rrd
from tests.test_rerun_sink import _output, _random_quaternions
from tests.waiting import wait_for


class _RecordingStream:
    """Stands in for a RecordingStream: remembers which entities got data, in order."""

    def __init__(self) -> None:
        self.sent: list[str] = []
        self.lock = threading.Lock()

    def log(self, *args, **kwargs) -> None:
        pass

    def send_columns(self, entity, indexes, columns) -> None:
        with self.lock:
            self.sent.append(entity)

    def send_blueprint(self, *args, **kwargs) -> None:
        pass

    def flush(self, timeout_sec: float) -> None:
        pass

    def disconnect(self) -> None:
        pass


def test_orientations_go_out_before_the_series_pass():
    rng = np.random.default_rng(3)
    stream = _RecordingStream()
    # a series pass an hour away: only the orientations can have been sent before close()
    sink = RerunSink(stream=stream, batch_period=3600.0, blueprint=False)
    q = _random_quaternions(rng, 5)
    for i in range(5):
        sink.handle(_output("forearm", i, 0.01 * i, q[i], rng))
    assert wait_for(lambda: stream.sent.count("/world/nodes/forearm") == 5)
    assert sink.latencies().shape == (5,)
    with stream.lock:
        assert set(stream.sent) == {"/world/nodes/forearm"}
    sink.close()
    assert "/nodes/forearm/euler" in stream.sent and "/nodes/forearm/gyr" in stream.sent
    assert sink.stats()["logged"] == 5 and sink.dropped == 0


def test_native_route_and_public_calls_write_the_same_rows(tmp_path):
    rng = np.random.default_rng(4)
    n = 120
    q = _random_quaternions(rng, n)
    rows = [_output("forearm", i, 3.0 + 0.01 * i, q[i], rng) for i in range(n)]
    got = {}
    for fast in (True, False):
        path = tmp_path / f"{'fast' if fast else 'public'}.rrd"
        sink = RerunSink(save=path, blueprint=False, batch_period=0.05)
        assert sink.wait_ready(10)
        if not fast:
            sink._writer.fast = False  # the route a stream without a native layer takes
        assert isinstance(sink._writer, _Writer)
        for o in rows:
            sink.handle(o)
        sink.close()
        rrd = read_rrd(path)
        got[fast] = (rrd.quaternions("/world/nodes/forearm"),
                     rrd.array("/world/nodes/forearm", "Transform3D:translation"),
                     rrd.scalars("/nodes/forearm/euler"), rrd.scalars("/nodes/forearm/filter/errors"),
                     rrd.scalars("/nodes/forearm/mag"))
    for a, b in zip(got[True], got[False]):
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    t, quat = got[True][0]
    np.testing.assert_allclose(t, 3.0 + 0.01 * np.arange(n), atol=1e-9)
    np.testing.assert_allclose(quat, q.astype(np.float32), atol=1e-6)
