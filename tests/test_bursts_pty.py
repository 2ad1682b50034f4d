"""Formats without a device clock (WitMotion without time packets, i2cdevlib and CSV text lines)
delivered through pseudo-terminals in the bursts Bluetooth SPP makes (100 ms and 1 s chunks, in real
time): every sample is fused, with the device's period as its time step, nothing counted stale or
lost, and the link is never taken for dead between bursts (default watchdog)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.formats.witmotion import TYPE_ACC, TYPE_ANGLE, TYPE_GYR, TYPE_MAG, encode_packet
from hmcs_daemon.config import DaemonConfig
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.supervisor import LinkSpec, Supervisor
from tests.test_pipeline import RecordingFilter
from tests.test_serial_pty import Pty
from tests.test_supervisor import ListSink
from tests.waiting import wait_for

RATE = 100.0


def witmotion(n: int) -> list[bytes]:
    """``n`` periods of a module that sends no time packet (acc, gyro, angle, mag)."""
    return [encode_packet(TYPE_ACC, (0, 0, 2048, 2500)) + encode_packet(TYPE_GYR, (i % 300, 0, 0, 0))
            + encode_packet(TYPE_ANGLE, (0, 0, 0, 0)) + encode_packet(TYPE_MAG, (200, 0, -400, 0))
            for i in range(n)]


def i2cdevlib(n: int) -> list[bytes]:
    """``n`` i2cdevlib ``a/g:`` lines of the logger variant that appends a field (a time in ms)."""
    return [f"a/g:\t{i % 50}\t2\t16384\t{i % 7}\t-3\t4\t{10 * i}\r\n".encode() for i in range(n)]


def csv_lines(n: int) -> list[bytes]:
    """A header and ``n`` rows without a time column."""
    rows = [f"{0.001 * (i % 9)},0.0,0.0,0.1,0.0,9.81\n".encode() for i in range(n)]
    return [b"gx,gy,gz,ax,ay,az\n" + rows[0]] + rows[1:]


def paced_writer(pty: Pty, units: list[bytes], burst_s: float, t0: float) -> threading.Thread:
    """Write ``units`` (one per 10 ms of device time) in chunks of ``burst_s`` seconds, each chunk
    when its last unit is due, as a link that holds data back and delivers it at once does."""
    per = round(burst_s * RATE)

    def run() -> None:
        import os

        for k in range(0, len(units), per):
            due = t0 + (k + per) / RATE
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            os.write(pty.master, b"".join(units[k:k + per]))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.mark.slow
def test_bursts_of_100_ms_and_1_s_lose_nothing_for_every_clockless_format():
    n = 300  # 3 s per link, all links at once
    streams = {"wit": ("witmotion", witmotion(n)), "i2c": ("i2cdevlib", i2cdevlib(n)), "csv": ("csv", csv_lines(n))}
    ptys, specs, pipes, filters, units = {}, [], {}, {}, {}
    for burst in (0.1, 1.0):
        for key, (fmt, data) in streams.items():
            name = f"{key}_{int(burst * 1000)}ms"
            ptys[name] = Pty()
            units[name] = (data, burst)
            specs.append(LinkSpec(name=name, url=ptys[name].path, format=fmt, nodes={None: name}))
            filters[name] = RecordingFilter(RATE)
            pipes[name] = NodePipeline(name, filters[name])
    sink = ListSink()
    sup = Supervisor(specs, pipes, [sink])  # the daemon's defaults: watchdog, queues, shared I/O
    assert sup.watchdog_s == DaemonConfig().watchdog_s
    try:
        with sup:
            assert wait_for(lambda: all(h.state == "up" for h in sup.link_health.values()), 20.0)
            t0 = time.monotonic() + 0.2
            writers = [paced_writer(ptys[name], data, burst, t0) for name, (data, burst) in units.items()]
            for w in writers:
                w.join(30.0)
            assert wait_for(lambda: all(sup.node_health[name].outputs == n for name in units), 20.0), \
                {name: sup.node_health[name].outputs for name in units}
    finally:
        for p in ptys.values():
            p.close_master()
    for name in units:
        nh, lh = sup.node_health[name], sup.link_health[name]
        c = pipes[name].counters
        assert nh.outputs == n and c["stale"] == 0 and c["lost"] == 0 and c["reinits"] == 0, (name, c)
        assert lh.watchdog_trips == 0 and lh.reconnects == 0, name
        dts = np.array([call[3] for call in filters[name].calls[1:]])
        assert len(dts) == n - 1 and np.abs(dts - 1 / RATE).max() < 1e-3 * (1 / RATE), (name, dts.min(), dts.max())
        t_dev = np.array([o.sample.t_dev for o in sink.outputs if o.node == name])
        assert (np.diff(t_dev) > 0).all(), name
    dec = sup.link_health["i2c_100ms"].decoder
    assert dec.stats.extra_fields == n and dec.stats.bad_frames == 0
