"""Supervisor with fake transports: drops are counted, links reconnect with backoff, others keep going."""

from __future__ import annotations

import random
import threading
import time

import numpy as np
import pytest

from drivers.errors import EndOfData, LinkLostError, PortNotFoundError
from drivers.transports.base import Transport
from drivers.formats.node_frame import NodeFrameDecoder, encode_imu_frame, pack_fs
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.sinks.base import Sink
from hmcs_daemon.supervisor import Backoff, LinkSpec, Supervisor, percentile
from tests.test_pipeline import RecordingFilter
from tests.waiting import wait_for

FS = pack_fs(3, 3, 1)


def frame(node_id: int, seq: int) -> bytes:
    return encode_imu_frame(node_id, seq, seq * 10_000, (0, 0, 2048), 0, (0, 0, 0), (100, 0, -200), 1, FS)


class ScriptedTransport(Transport):
    """Plays a script: bytes are delivered, exceptions raised, ``None`` is a read timeout; after the
    script the link is silent. ``open_errors`` opens fail first."""

    def __init__(self, script, open_errors: int = 0):
        self.script = list(script)
        self.open_errors = open_errors
        self.opens = 0
        self.closes = 0
        self._open = False

    def open(self):
        if self.open_errors:
            self.open_errors -= 1
            raise PortNotFoundError("no such port")
        self.opens += 1
        self._open = True

    def read(self, timeout=0.1):
        if not self.script:
            time.sleep(min(timeout, 0.01))
            return b"", time.monotonic()
        item = self.script.pop(0)
        if isinstance(item, BaseException):
            raise item
        if item is None:
            time.sleep(min(timeout, 0.01))
            return b"", time.monotonic()
        return item, time.monotonic()

    def close(self):
        self.closes += int(self._open)
        self._open = False


class ListSink(Sink):
    def __init__(self, gate: threading.Event | None = None, fail: bool = False):
        self.outputs = []
        self.gate = gate
        self.fail = fail
        self.closed = False

    def handle(self, out):
        if self.gate is not None:
            self.gate.wait()
        if self.fail:
            raise RuntimeError("sink broke")
        self.outputs.append(out)

    def close(self):
        self.closed = True


def make(links_scripts: dict, node_ids: dict | None = None, **kw):
    transports = {url: ScriptedTransport(script) if not isinstance(script, ScriptedTransport) else script
                  for url, script in links_scripts.items()}
    specs, pipes = [], {}
    for url in transports:
        name = url.strip("/").replace("/", "_")
        nid = (node_ids or {}).get(url)
        specs.append(LinkSpec(name=name, url=url, format="hmcs", nodes={nid: name}))
        pipes[name] = NodePipeline(name, RecordingFilter())
    kw.setdefault("backoff_initial_s", 0.01)
    kw.setdefault("backoff_max_s", 0.05)
    sup = Supervisor(specs, pipes, kw.pop("sinks", [ListSink()]), transport_factory=lambda url: transports[url],
                     rng=random.Random(0), **kw)
    return sup, transports


def test_full_queue_drops_are_counted_never_silent():
    gate = threading.Event()
    sink = ListSink(gate)
    data = b"".join(frame(1, i) for i in range(50))
    sup, _ = make({"/dev/a": [data]}, sinks=[sink], queue_size=5, watchdog_s=0)
    sup.start()
    nh = sup.node_health["dev_a"]
    assert wait_for(lambda: nh.queued + nh.drops == 50)
    gate.set()
    sup.stop()
    assert nh.drops > 0
    assert len(sink.outputs) == nh.queued == 50 - nh.drops
    assert sink.closed


def test_link_loss_reconnects_and_other_link_loses_nothing():
    a = [frame(1, i) for i in range(10)] + [LinkLostError("gone")] + [frame(1, i) for i in range(20, 30)]
    b = [frame(2, i) for i in range(40)]
    sink = ListSink()
    sup, tr = make({"/dev/a": a, "/dev/b": b}, sinks=[sink], watchdog_s=0)
    sup.start()
    assert wait_for(lambda: sup.node_health["dev_a"].outputs == 20 and sup.node_health["dev_b"].outputs == 40)
    sup.stop()
    assert tr["/dev/a"].opens == 2 and sup.link_health["dev_a"].reconnects == 1
    assert sup.link_health["dev_a"].link_losses == 1
    last_a = [o for o in sink.outputs if o.node == "dev_a"][-1]
    assert last_a.counters["reconnects"] == 1 and last_a.counters["drops"] == 0
    assert last_a.counters["crc_errors"] == 0 and "resyncs" in last_a.counters
    assert tr["/dev/b"].opens == 1 and sup.link_health["dev_b"].reconnects == 0
    assert sorted(o.sample.seq for o in sink.outputs if o.node == "dev_b") == list(range(40))
    assert tr["/dev/a"].closes == 2


def test_watchdog_reopens_a_silent_link():
    sup, tr = make({"/dev/a": [frame(1, 0)]}, watchdog_s=0.1)
    sup.start()
    assert wait_for(lambda: sup.link_health["dev_a"].watchdog_trips >= 2)
    sup.stop()
    assert tr["/dev/a"].opens >= 2 and sup.link_health["dev_a"].reconnects >= 1


def test_open_failures_retry_with_backoff():
    t = ScriptedTransport([frame(1, 0), frame(1, 1)], open_errors=3)
    sup, _ = make({"/dev/a": t}, watchdog_s=0)
    sup.start()
    assert wait_for(lambda: sup.node_health["dev_a"].outputs == 2)
    sup.stop()
    lh = sup.link_health["dev_a"]
    assert lh.open_failures == 3 and t.opens == 1 and "no such port" in lh.last_error


def test_failing_sink_is_a_failed_output_and_others_still_fed():
    good, bad = ListSink(), ListSink(fail=True)
    sup, _ = make({"/dev/a": [frame(1, i) for i in range(5)]}, sinks=[bad, good], watchdog_s=0)
    with sup:
        assert wait_for(lambda: len(good.outputs) == 5)
        assert sup.node_health["dev_a"].outputs == 5
    assert bad.closed and good.closed
    failed = sup.failed_outputs
    assert [f.name for f in failed] == ["ListSink"] and "sink broke" in failed[0].failure


def test_foreign_node_ids_counted():
    sup, _ = make({"/dev/a": [frame(1, 0), frame(7, 0), frame(1, 1)]}, node_ids={"/dev/a": 1}, watchdog_s=0)
    sup.start()
    assert wait_for(lambda: sup.node_health["dev_a"].outputs == 2)
    sup.stop()
    assert sup.link_health["dev_a"].foreign == 1
    assert sup.status()[0].errors == 1


def test_no_reconnect_mode_ends_links_and_drains_everything():
    data = [frame(1, i) for i in range(300)] + [EndOfData()]
    sink = ListSink()
    sup, _ = make({"/dev/a": data}, sinks=[sink], reconnect=False, lossless=True, queue_size=4)
    sup.start()
    assert sup.wait(5.0)
    sup.stop()
    assert [o.sample.seq for o in sink.outputs] == list(range(300))
    assert sup.node_health["dev_a"].drops == 0


def test_stop_is_idempotent_and_status_lines():
    sup, _ = make({"/dev/a": [frame(1, i) for i in range(5)]}, watchdog_s=0)
    sup.start()
    assert wait_for(lambda: sup.node_health["dev_a"].outputs == 5)
    st = sup.status()[0]
    assert st.name == "dev_a" and st.outputs == 5 and st.state == "up"
    assert st.latency_ms_median >= 0
    sup.stop()
    sup.stop()
    from hmcs_daemon.status import format_block
    line = format_block(sup.status())[0]
    assert line.startswith("dev_a") and "out 5" in line and "drop 0" in line


def test_backoff_doubles_to_cap_with_jitter_and_resets():
    b = Backoff(0.5, 8.0, jitter=0.25, rng=random.Random(1))
    delays = [b.next() for _ in range(7)]
    for d, base in zip(delays, [0.5, 1, 2, 4, 8, 8, 8]):
        assert base <= d <= min(8.0, base * 1.25)
    b.reset()
    assert b.next() < 0.63
    with pytest.raises(ValueError):
        Backoff(2.0, 1.0)


def test_percentile():
    assert percentile([1, 2, 3, 4, 5], 50) == 3
    assert percentile(list(range(101)), 99) == pytest.approx(99)
    with pytest.raises(ValueError):
        percentile([], 50)


def test_status_printer_redraws_on_tty_and_thins_plain_streams():
    import io

    from hmcs_daemon.status import StatusPrinter
    from hmcs_daemon.supervisor import NodeStatus

    st = [NodeStatus("a", "up", 100.0, 5, 0, 0, 0, 0, 0, 0, 0.5, 1.0),
          NodeStatus("bb", "down", 0.0, 0, 0, 0, 0, 0, 1, 0, float("nan"), float("nan"), "port gone")]

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    p = StatusPrinter(tty)
    p.show(st)
    p.show(st)
    assert tty.getvalue().count("\x1b[2F") == 1 and "(port gone)" in tty.getvalue()
    plain = io.StringIO()
    p = StatusPrinter(plain, plain_every=3)
    for _ in range(4):
        p.show(st)
    p.show(st, force=True)
    assert plain.getvalue().count("\n") == 3 * 2 and "\x1b" not in plain.getvalue()


def test_links_from_config_groups_and_passes_i2c_ranges(tmp_path):
    from hmcs_daemon import config
    from hmcs_daemon.supervisor import links_from_config

    p = tmp_path / "c.toml"
    p.write_text('[[nodes]]\nname = "a"\ntransport = "socket://h:1"\nnode_id = 1\naxis_remap = "x,-y,-z"\n'
                 '[[nodes]]\nname = "b"\ntransport = "socket://h:1"\nnode_id = 2\naxis_remap = "x,-y,-z"\n'
                 '[[nodes]]\nname = "c"\ntransport = "i2c:1?accel_g=4"\n[nodes.ranges]\ngyro_dps = 500\n'
                 '[[nodes]]\nname = "d"\ntransport = "sim://node?scenario=static"\n')
    cfg = config.load(p)
    links = links_from_config(cfg, {"d": "/tmp/pty-d"})
    assert [(lk.name, lk.url) for lk in links] == [("a+b", "socket://h:1"), ("c", "i2c:1?accel_g=4"),
                                                   ("d", "/tmp/pty-d")]
    assert links[0].nodes == {1: "a", 2: "b"} and links[0].decoder_options == {"mag_remap": "x,-y,-z"}
    assert links[1].transport_options == {"gyro_dps": 500, "mag_gain": 1}  # accel_g from the URL
    assert links[2].nodes == {None: "d"} and links[2].transport_options == {}


def test_nodes_sharing_a_link_keep_their_own_axis_remap(tmp_path):
    """HMCS frames name their node: two nodes on one link, mounted differently, each keep their own
    magnetometer remap (the second one's was silently the first one's)."""
    from hmcs_daemon import config
    from hmcs_daemon.supervisor import links_from_config

    p = tmp_path / "c.toml"
    p.write_text('[[nodes]]\nname = "a"\ntransport = "socket://h:1"\nnode_id = 1\n'
                 '[[nodes]]\nname = "b"\ntransport = "socket://h:1"\nnode_id = 2\naxis_remap = "x,-y,-z"\n')
    [link] = links_from_config(config.load(p))
    assert link.decoder_options == {"node_mag_remaps": {1: None, 2: "x,-y,-z"}}
    dec = NodeFrameDecoder(**link.decoder_options)
    out = dec.feed(frame(1, 0) + frame(2, 0), 0.0)
    a, b = (o.mag for o in out)
    np.testing.assert_allclose(b, [a[0], -a[1], -a[2]])


def test_nodes_sharing_a_link_with_different_decoder_options_are_refused(tmp_path):
    """A format that cannot tell its nodes apart per option (ranges of a text format) refuses, naming
    the key and both nodes, instead of silently using the first node's."""
    from hmcs_daemon import config
    from hmcs_daemon.errors import ConfigError
    from hmcs_daemon.supervisor import links_from_config

    p = tmp_path / "c.toml"
    p.write_text('[[nodes]]\nname = "a"\ntransport = "socket://h:1"\nnode_id = 1\nformat = "csv"\n'
                 '[[nodes]]\nname = "b"\ntransport = "socket://h:1"\nnode_id = 2\nformat = "csv"\n'
                 '[nodes.ranges]\ngyro_dps = 500\n')
    with pytest.raises(ConfigError) as info:
        links_from_config(config.load(p))
    msg = str(info.value)
    assert "nodes[1].ranges.gyro_dps" in msg and "nodes[0].ranges.gyro_dps" in msg and "socket://h:1" in msg


def test_status_rate_counts_from_the_start_and_keeps_the_last_full_window():
    now = [100.0]
    sup, _ = make({"/dev/a": [frame(1, i) for i in range(5)]}, clock=lambda: now[0])
    sup._started_at = now[0]  # as start() sets it, without running the threads
    nh = sup.node_health["dev_a"]
    now[0] += 2.0
    nh.outputs = 200
    assert sup.status()[0].rate_hz == 100.0  # the first snapshot: since the start, not 0
    now[0] += 0.01  # a snapshot right after (as at exit): two frames are no rate
    nh.outputs = 202
    assert sup.status()[0].rate_hz == 100.0
    now[0] += 1.0  # a full window, counted from the last full one (1.01 s, 50 frames)
    nh.outputs = 250
    assert sup.status()[0].rate_hz == pytest.approx(50.0 / 1.01)


def test_status_rate_after_stop_ends_where_the_reading_ended():
    """The summary at exit: the time the outputs took to close after stop() is not the node's, so a
    100 Hz node reads 100 Hz, not less."""
    now = [100.0]
    sup, _ = make({"/dev/a": [frame(1, i) for i in range(5)]}, clock=lambda: now[0])
    sup._started_at = now[0]
    nh = sup.node_health["dev_a"]
    now[0] += 1.0
    nh.outputs = 100
    assert sup.status()[0].rate_hz == pytest.approx(100.0)
    now[0] += 1.0
    nh.outputs = 200
    sup.stop()  # ends the reading now
    now[0] += 1.5  # the outputs closing
    assert sup.status()[0].rate_hz == pytest.approx(100.0)
