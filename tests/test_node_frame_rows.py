"""The compiled node-frame decoder's feed_rows (the read pass's decoder call) against feed(): the same
frames and counters for chunks of up to and beyond the rows it holds on its stack (16), and its counters
written into the stats object as setattr writes them."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.formats import node_frame
from drivers.formats.frames import FrameRows

pytestmark = pytest.mark.skipif(not node_frame.compiled(), reason="the compiled node-frame decoder is not built")


def _frames(n: int) -> list[bytes]:
    from drivers.formats.node_frame import encode_imu_frame

    return [encode_imu_frame(3, (7 + i + (2 if i >= 20 else 0)) & 0xFFFF, 1_000_000 + 10_000 * i,
                             (10 + i, -20, 16000), 300, (1, 2, 3), (40, -50, 60 + i), 1 if i % 3 else 0, 0)
            for i in range(n)]


@pytest.mark.parametrize("n", [1, 15, 16, 17, 33, 200])
def test_feed_rows_equals_feed_for_any_chunk_size(n):
    data = b"".join(_frames(n)) + b"\x00\x01garbage"
    a, b = node_frame.NodeFrameDecoder(), node_frame.NodeFrameDecoder()
    fr = a.feed_rows(data, 12.5, FrameRows)
    samples = b.feed(data, 12.5)
    assert fr.n == len(samples) == n
    assert fr.seq == [s.seq for s in samples] and fr.t_dev == [s.t_dev for s in samples]
    assert np.array_equal(fr.gyr, np.array([s.gyr for s in samples]))
    assert np.array_equal(fr.acc, np.array([s.acc for s in samples]))
    has = [s.mag is not None for s in samples]
    assert list(fr.has_mag) == [int(h) for h in has]
    assert np.array_equal(fr.mag[has], np.array([s.mag for s in samples if s.mag is not None]).reshape(-1, 3))
    assert a.stats.as_dict() == b.stats.as_dict() and a.stats.frames == n
    assert a.stats.seq_gaps == (1 if n > 20 else 0) and a.stats.bytes_in == len(data)
    # the counters are the stats object's own attributes (read back through its __dict__ and getattr)
    assert vars(a.stats)["frames"] == n and vars(a.stats)["bytes_in"] == len(data)
