"""The outputs policy (``hmcs_daemon.sinks.base``): every output on its own queue and thread; a live
output sheds rows and counts them, a lossless one that cannot keep up or fails is stopped and reported
while the others go on; a replay applies back-pressure; full disks through ``/dev/full``."""

from __future__ import annotations

import os
import threading

import pytest

from drivers.errors import EndOfData
from hmcs_daemon.sinks.base import OutputRunner, Sink
from hmcs_daemon.sinks.csv_sink import CsvSink
from hmcs_daemon.sinks.recorder import Recorder
from tests.test_supervisor import ListSink, frame, make
from tests.waiting import wait_for

needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full on this system")


def test_live_output_sheds_and_counts_when_full():
    gate = threading.Event()
    got = []
    r = OutputRunner("view", lossless=False, queue_size=3)
    r.put(gate.wait)  # the thread is held inside this call
    assert wait_for(lambda: r._done == 1)
    for i in range(10):
        r.put(got.append, i)
    assert r.shed == 7 and r.failure is None
    gate.set()
    r.close()
    assert got == [0, 1, 2] and r.failure is None


def test_lossless_output_fails_instead_of_blocking_a_live_run():
    gate = threading.Event()
    closed = []
    r = OutputRunner("file", lossless=True, queue_size=2, close=lambda: closed.append(1))
    r.put(gate.wait)
    assert wait_for(lambda: r._done == 1)
    r.put(print, "a")
    r.put(print, "b")
    r.put(print, "c")  # returns at once: the output is failed, the caller goes on
    assert r.failure is not None and "cannot keep up" in r.failure
    gate.set()
    r.close()
    assert closed == [1]


def test_replay_waits_for_room_and_loses_nothing():
    got = []
    r = OutputRunner("file", lossless=True, queue_size=2, replay=True)

    def slow(i):
        threading.Event().wait(0.001)
        got.append(i)

    for i in range(200):
        r.put(slow, i)
    r.close()
    assert got == list(range(200)) and r.shed == 0 and r.failure is None


def test_a_raising_call_fails_the_output_once_and_it_is_closed():
    closed = []

    def boom(_):
        raise OSError(28, "No space left on device", "/x/a.dump")

    r = OutputRunner("recorder", lossless=True, close=lambda: closed.append(1))
    for i in range(5):
        r.put(boom, i)
    r.close()
    assert r.failure == "/x/a.dump: No space left on device (errno 28)" and closed == [1] and r.calls == 0


class SlowSink(Sink):
    lossless = False

    def __init__(self, gate):
        self.gate = gate
        self.rows = 0

    def handle(self, out):
        self.gate.wait()
        self.rows += 1


def test_a_stuck_live_sink_never_stops_fusion_or_the_other_outputs():
    gate = threading.Event()
    slow, good = SlowSink(gate), ListSink()
    n = 3000
    script = []  # bursts of 100 frames, a read timeout (10 ms) after each
    for k in range(0, n, 100):
        script += [b"".join(frame(1, i) for i in range(k, k + 100)), None]
    sup, _ = make({"/dev/a": script}, sinks=[slow, good], watchdog_s=0, output_queue_size=1000)
    with sup:
        try:
            assert wait_for(lambda: len(good.outputs) == n)
        finally:
            gate.set()
    st = {o.name: o for o in sup.output_status()}
    # the first burst's 100 rows in hand (an output gets each read pass's rows in one call), a
    # thousand queued, the rest shed and counted row by row
    assert st["SlowSink"].shed == n - 1000 - 100 and st["SlowSink"].failure is None
    assert st["SlowSink"].rows == 1100 and st["ListSink"].rows == n
    assert sup.node_health["dev_a"].drops == 0 and not sup.failed_outputs


@needs_dev_full
def test_csv_on_a_full_disk_fails_alone(tmp_path):
    d = tmp_path / "csv"
    d.mkdir()
    (d / "dev_a.csv").symlink_to("/dev/full")
    full, good = CsvSink(d), ListSink()
    sup, _ = make({"/dev/a": [frame(1, i) for i in range(800)]}, sinks=[full, good], watchdog_s=0)
    with sup:
        assert wait_for(lambda: len(good.outputs) == 800)
    [failed] = sup.failed_outputs
    assert failed.name == "CsvSink" and "No space left on device" in failed.failure
    assert str(d / "dev_a.csv") in failed.failure


@needs_dev_full
def test_recorder_on_a_full_disk_fails_alone_and_acquisition_goes_on(tmp_path):
    from hmcs_daemon.supervisor import LinkSpec

    d = tmp_path / "rec"
    d.mkdir()
    (d / "dev_a.dump").symlink_to("/dev/full")
    good = ListSink()
    rec = Recorder(d, [LinkSpec("dev_a", "/dev/a", "hmcs", {1: "dev_a"})])
    sup, _ = make({"/dev/a": [frame(1, i) for i in range(800)] + [EndOfData()]}, sinks=[good], recorder=rec,
                  watchdog_s=0)
    with sup:
        assert wait_for(lambda: len(good.outputs) == 800)
        assert wait_for(lambda: bool(sup.failed_outputs))
        assert sup.link_health["dev_a"].state in ("up", "done")
    [failed] = sup.failed_outputs
    assert failed.name == "recorder" and f"{d / 'dev_a.dump'}: No space left on device" in failed.failure


def test_status_line_names_failed_and_shedding_outputs():
    from hmcs_daemon.sinks.base import OutputStatus
    from hmcs_daemon.status import format_block, format_outputs

    outs = [OutputStatus("recorder", "lossless", 3, 0, "/r/a.dump: No space left on device (errno 28)"),
            OutputStatus("RerunSink", "live", 9, 12, None), OutputStatus("CsvSink", "lossless", 9, 0, None)]
    line = format_outputs(outs)
    assert line == ("outputs: recorder FAILED (/r/a.dump: No space left on device (errno 28))  "
                    "RerunSink shed 12")
    assert format_outputs(outs[2:]) is None
    assert format_block([], outs)[-1] == line


def test_a_supervisor_stopped_before_it_started_still_closes_its_sinks():
    sink = ListSink()
    sup, _ = make({"/dev/a": []}, sinks=[sink])
    sup.stop()
    assert sink.closed and sup.output_status() == []
