"""The file output's period and its stream's batcher: a node's rows reach the file once per period, and
the static parts, which wait in the batcher for its tick (one per period), are in the file when it is
closed before a tick came."""

from __future__ import annotations

import time

import numpy as np

from hmcs_daemon.sinks.rerun import EntityLayout, RerunSink
from hmcs_daemon.sinks.rerun.sink import FILE_PERIOD_S
from tests.rrd_reader import read_rrd
from tests.test_rerun_sink import _rows


def test_the_default_period_halves_the_chunks_of_ten_seconds():
    assert FILE_PERIOD_S == 20.0
    sink = RerunSink(save=None, stream=_NullStream(), lossless=True, blueprint=False)
    try:
        assert sink.file.series_period == FILE_PERIOD_S and sink.file.pose_period == FILE_PERIOD_S
    finally:
        sink.close()


class _NullStream:
    def log(self, *args, **kwargs) -> None:
        pass

    def send_columns(self, *args, **kwargs) -> None:
        pass

    def flush(self, *args, **kwargs) -> None:
        pass

    def disconnect(self) -> None:
        pass


def test_a_file_closed_before_the_batchers_tick_holds_its_static_parts_and_every_row(tmp_path):
    path = tmp_path / "p.rrd"
    sink = RerunSink(save=path, blueprint=False, file_period=60.0)
    assert sink.wait_ready(20)
    rows = _rows(300)  # forearm, device times 0.01 s apart
    sink.handle_batch(rows)
    time.sleep(0.3)
    sink.close()  # long before the 60 s tick: only the final flush writes the batcher's calls
    assert not sink.failed and sink.dropped == 0
    rrd = read_rrd(path)
    lay = EntityLayout()
    t, q = rrd.quaternions(lay.node_transform("forearm"))
    assert len(t) == 300
    np.testing.assert_allclose(t, [0.01 * i for i in range(300)], atol=1e-9)
    # the static parts logged with rr.log (they go through the batcher), not send_columns
    assert any("Boxes3D" in c for c in rrd.static(lay.node_transform("forearm")))
    assert any("SeriesLines" in c for c in rrd.static(lay.node_series("forearm", "euler")))
    assert lay.node_series("forearm", "euler") in rrd.entities
