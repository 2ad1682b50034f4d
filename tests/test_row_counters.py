"""A compiled chunk's per-row counters (``hmcs_daemon._pass_accel.RowCounters``): the rows the Python loop
makes, tuple for tuple, read by index, iteration, comparison and pickling, with sequence gaps inside
a chunk (the counts that change from row to row)."""

from __future__ import annotations

import pickle

import pytest

from drivers.formats import node_frame
from drivers.formats.frames import FrameRows
from hmcs_daemon import pipeline as pipeline_mod
from hmcs_daemon.fusion import base
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.sinks.block import NodeBlock

pytestmark = pytest.mark.skipif(pipeline_mod._frames_compiled is None or not node_frame.compiled(),
                                reason="the compiled pass loop or node-frame decoder is not built")


def _blocks(compiled: bool) -> list[NodeBlock]:
    """60 chunks of 1-6 frames of node 3, a sequence gap (2 or 5 frames lost) inside some of them."""
    from drivers.formats.node_frame import encode_imu_frame

    dec = node_frame.NodeFrameDecoder()
    pipe = NodePipeline("n3", base.create("ahf", sample_rate=100.0))
    if not compiled:
        pipe.frames_compiled = None
    blocks, seq, t_us, t_arr = [], 100, 1_000_000, 50.0
    for c in range(60):
        data = []
        for j in range(1 + c % 6):
            seq += 1 + (2 if c % 7 == 3 and j == 1 else 0) + (5 if c % 11 == 5 and j == 2 else 0)
            t_us += 10_000
            data.append(encode_imu_frame(3, seq & 0xFFFF, t_us, (10, -20, 16000), 300, (1, 2, 3), (40, -50, 60), 1, 0))
        t_arr += 0.01 * (1 + c % 6)
        cols = dec.feed_rows(b"".join(data), t_arr)
        b = pipe.process_block(FrameRows(cols, t_arr), {"drops": 0})
        if b is not None:
            blocks.append(b)
    return blocks


def test_compiled_counters_are_the_python_loops_row_for_row():
    fast, ref = _blocks(True), _blocks(False)
    assert len(fast) == len(ref) > 50
    RowCounters = pipeline_mod._frames_compiled.RowCounters
    gaps_inside = 0
    for x, y in zip(fast, ref):
        assert type(x.counters) is type(y.counters) is RowCounters
        rows_x, rows_y = list(x.counters), list(y.counters)  # iteration
        assert rows_x == rows_y and all(type(r) is tuple for r in rows_x)
        assert [x.counters[i] for i in range(len(x))] == rows_y  # index
        assert x.counters[-1] == rows_y[-1] and len(x.counters) == len(y.counters) == len(x)
        assert x.counters == y.counters and x.counters == rows_y and rows_y == x.counters  # either side
        assert x.counters == tuple(rows_y) and not (x.counters != rows_y)
        assert [x.counters_at(i) for i in range(len(x))] == [y.counters_at(i) for i in range(len(y))]
        with pytest.raises(IndexError):
            x.counters[len(x)]
        keys = x.counter_keys
        lost = [r[keys.index("lost")] for r in rows_x]
        gaps_inside += lost[0] != lost[-1]
    assert gaps_inside >= 5  # the rows of a chunk differed in their gap counts, not only samples/outputs
    # a differing row makes them unequal; a pickled block's counters come back as the list of its tuples
    x = fast[10]
    changed = list(x.counters)
    changed[-1] = changed[-1][:-1] + (changed[-1][-1] + 1,)
    assert x.counters != changed and not (x.counters == changed)
    assert x.counters != fast[11].counters
    back = pickle.loads(pickle.dumps(x.counters))
    assert type(back) is list and back == list(x.counters)


def test_row_counters_holds_a_list_as_it_is():
    RowCounters = pipeline_mod._frames_compiled.RowCounters
    rows = [(1, 2), (3, 4)]
    rc = RowCounters(rows)
    assert len(rc) == 2 and rc[0] == (1, 2) and rc[-1] == (3, 4) and list(rc) == rows and rc == rows
    assert RowCounters((r for r in rows)) == rc and RowCounters([]) == [] and not RowCounters([])
    assert "RowCounters([(1, 2), (3, 4)])" == repr(rc)
    with pytest.raises(TypeError):
        hash(rc)
