"""The lsl:// node source against real liblsl (loopback only): samples with their device time and
sequence, timestamps corrected onto this host's clock, and a lost stream handled as a lost link."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from drivers.errors import TransportError
from drivers.sample import Sample
from drivers.transports import open_transport
from drivers.transports.lsl import LslSource
from hmcs_daemon.fusion.base import create
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.sinks.base import NodeOutput, Sink
from hmcs_daemon.sinks.lsl_api import source_id
from hmcs_daemon.sinks.lsl_sink import LslNode, LslSink
from hmcs_daemon.supervisor import LinkSpec, Supervisor
from tests.waiting import wait_for


def publish(sink: LslSink, node: str, i0: int, n: int, t0_host: float) -> None:
    for i in range(i0, i0 + n):
        s = Sample(1, i & 0xFFFF, 0.01 * i, np.nan, np.array([0.01, 0.02, 0.03]), np.array([0.0, 0.0, 9.81]),
                   np.array([20.0, 0.0, -40.0]) if i % 3 == 0 else None)
        s.extra["t_host_mapped"] = t0_host + 0.01 * i
        q = np.array([1.0, 0, 0, 0])
        sink.handle(NodeOutput(node, "", s, q, q, np.zeros(3)))


class Keep(Sink):
    def __init__(self):
        self.outs = []

    def handle(self, out):
        self.outs.append(out)


def test_open_transport_picks_the_lsl_source_and_an_absent_stream_fails_clearly(pylsl):
    src = open_transport("lsl://hmcs:nohost::none:samples?resolve_s=0.3")
    assert isinstance(src, LslSource)
    with pytest.raises(TransportError, match="no LSL stream with source_id or name 'hmcs:nohost::none:samples'"):
        src.open()


def test_a_stream_that_is_not_a_samples_stream_is_refused(pylsl):
    host = f"o{os.getpid()}"
    sink = LslSink([LslNode("n")], host=host)  # orientation only
    with pytest.raises(TransportError, match="not an HMCS samples stream"):
        LslSource(f"lsl://{source_id(host, '', 'n')}").open()
    sink.close()


def test_samples_reach_the_pipeline_and_a_lost_stream_reconnects(pylsl):
    host = f"s{os.getpid()}"
    sid = source_id(host, "", "n", "samples")
    t0 = time.monotonic() - 50.0
    sink = LslSink([LslNode("n")], host=host, samples=True)
    keep = Keep()
    pipe = NodePipeline("n", create("ahf", sample_rate=100.0))
    sup = Supervisor([LinkSpec("n", f"lsl://{sid}", "hmcs", {None: "n"})], {"n": pipe}, [keep], watchdog_s=0,
                     backoff_initial_s=0.05, backoff_max_s=0.2)
    sup.start()
    try:
        lh = sup.link_health["n"]
        assert wait_for(lambda: lh.state == "up", 20)
        time.sleep(0.3)  # the inlet subscribes
        publish(sink, "n", 0, 100, t0)
        assert wait_for(lambda: len(keep.outs) >= 100, 20), len(keep.outs)
        s = keep.outs[-1].sample
        assert (s.seq, s.t_dev) == (99, 0.99) and keep.outs[98].sample.mag is None  # 99 % 3 == 0: fresh
        assert np.allclose(s.mag, [20, 0, -40]) and np.allclose(keep.outs[0].sample.mag, [20, 0, -40])
        # the sample's host time is its measurement time (same machine: time correction ~0)
        assert abs(s.t_host - (t0 + 0.99)) < 2e-3
        sink.close()  # the publisher goes away
        del sink
        assert wait_for(lambda: lh.link_losses >= 1, 30), lh.last_error
        sink = LslSink([LslNode("n")], host=host, samples=True)  # ... and comes back under the same id
        assert wait_for(lambda: lh.reconnects >= 1 and lh.state == "up", 30), (lh.state, lh.last_error)
        time.sleep(0.3)
        publish(sink, "n", 100, 50, t0)
        assert wait_for(lambda: len(keep.outs) >= 150, 20), len(keep.outs)
        assert [o.sample.seq for o in keep.outs] == list(range(150))
        assert pipe.counters["lost"] == 0 and lh.samples_in == 150
    finally:
        sup.stop()
    sink.close()
