"""The live view's 3D orientations: every node in one entity, written after every read pass.

A Rerun SDK call costs about the same whatever its rows (0.1-0.25 ms), so a live view that sends each
node's orientations on their own entity pays per node and per write: 17 nodes written after every
5 ms read pass would be 3 400 calls a second, 100 nodes 20 000. Here every node of the host shares one
entity, ``<world>/node_poses`` (:meth:`~hmcs_daemon.sinks.rerun.layout.EntityLayout.node_poses`): a
``Boxes3D`` with one box per node (its centre, size, colour and label logged static, again whenever a
node joins), whose rotations are written in one ``send_columns`` call per read pass, however many
nodes and subjects there are.

What it shows: at each pass, every node's newest orientation (a node without rows in the pass keeps
its last one). A node whose rows came several at once (a Bluetooth burst read in one pass) shows only
the newest of them in the 3D view: the others are counted (:attr:`LivePoses.behind`) and, like every
row, written to the node's own entity (``world/nodes/<node>``, a ``Transform3D`` per row) and plots,
which the output writes at its slower series period.

Time: the nodes' device clocks differ (each started on its own), so a pass's row stands on the device
clock of the first node met (its device time minus its host time, from its newest row, added to the
newest host time of the pass: ``t_mapped``, the pipeline's mapping of each device clock to
``time.monotonic()``), never before the row written before it. Rows without a host time (data with no
arrival times) stand at their device time.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from hmcs_daemon.fusion.quaternion import wxyz_to_xyzw
from hmcs_daemon.sinks.rerun.columns import ColumnWriter
from hmcs_daemon.sinks.rerun.layout import EntityLayout

#: a box's rotation before its node's first row (Rerun's ``xyzw``): none
_IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)


class LivePoses:
    """Writes every node's newest orientation as one ``Boxes3D`` row per call.

    :param rec: the recording stream (for the static parts).
    :param cols: the :class:`~hmcs_daemon.sinks.rerun.columns.ColumnWriter` the chunks go through.
    :param layout: entity paths.
    :param half_size: a box's half extents, metres.
    """

    def __init__(self, rec: Any, cols: ColumnWriter, layout: EntityLayout, half_size: Sequence[float]) -> None:
        self.rec = rec
        self.cols = cols
        self.path = layout.node_poses()
        self.half_size = tuple(float(v) for v in half_size)
        self.names: list[str] = []  # the boxes, in the order their nodes were met
        self._box: dict[str, int] = {}
        self._centres: list[list[float]] = []
        self._colours: list[tuple] = []
        self._q = np.zeros((0, 4), np.float32)  # (N, 4) each box's newest orientation, xyzw
        self._static_n = 0  # boxes in the static parts logged so far
        self._pieces: list = []  # (box, block or rows) as they came, not written yet
        self._offset = math.nan  # the first node's device time minus its host time, s
        self._t_last = -math.inf  # time of the last row written, s
        self.rows = 0  # node rows whose orientation a call carried
        self.behind = 0  # node rows not drawn: a newer row of their node came in the same pass
        self.calls = 0  # send_columns calls made

    def node(self, name: str, centre: Sequence[float], colour: Sequence[int]) -> None:
        """A node met for the first time: a box at ``centre`` (metres ENU)."""
        self._box[name] = len(self.names)
        self.names.append(name)
        self._centres.append([float(v) for v in centre])
        self._colours.append(tuple(colour))
        self._q = np.vstack([self._q, np.array(_IDENTITY_XYZW, np.float32)])

    def add(self, name: str, items: list) -> None:
        """Hold a node's blocks (``NodeBlock``) or rows (``NodeOutput``), in their order, for :meth:`write`."""
        self._pieces.append((self._box[name], items))

    def discard(self) -> None:
        """Forget what is held (a failed output)."""
        self._pieces = []

    def write(self) -> np.ndarray:
        """One row of every box for the rows held since the last call; returns the arrival times (s,
        ``time.monotonic()``) of the rows it carried (each node's newest), for the latency figures."""
        import rerun as rr

        pieces, self._pieces = self._pieces, []
        newest: dict[int, tuple] = {}  # box -> (t_host or nan, t_dev(), arrival, q (4,) wxyz)
        rows = 0
        for box, items in pieces:
            item = items[-1]
            for it in items:
                rows += len(it) if hasattr(it, "t_mapped") else 1
            newest[box] = _newest(item)
        if not newest:
            return np.zeros(0)
        first = newest.get(0)
        if first is not None and math.isfinite(first[0]):
            t_dev = first[1]()
            if math.isfinite(t_dev):
                self._offset = t_dev - first[0]
        t = -math.inf
        q = self._q
        arrivals = []
        for box, (t_host, t_dev, arrival, qw) in newest.items():
            ti = t_host + self._offset if math.isfinite(t_host) and math.isfinite(self._offset) else t_dev()
            if ti > t:
                t = ti
            q[box] = wxyz_to_xyzw(qw)
            arrivals.append(arrival)
        if not math.isfinite(t):
            t = self._t_last
        t = max(t, self._t_last)
        if not math.isfinite(t):  # no time at all yet: nothing to place it at
            return np.zeros(0)
        self._t_last = t
        n = len(self.names)
        if self._static_n != n:
            self._static_n = n
            self.rec.log(self.path, rr.Boxes3D(half_sizes=[self.half_size] * n, centers=self._centres,
                                               colors=self._colours, labels=self.names, fill_mode="solid"),
                         static=True)
        self.cols.box_rotations(self.path, np.array([round(t * 1e9)], dtype=np.int64), q.reshape(1, n, 4))
        self.calls += 1
        self.rows += len(newest)
        self.behind += rows - len(newest)
        return np.array(arrivals, dtype=float)


def _newest(item: Any) -> tuple[float, Any, float, np.ndarray]:
    """``(t_mapped, t_dev(), t_arrival, q_sensor (4,) wxyz)`` of the newest row of a block, or of a row;
    ``t_dev`` is read only when asked."""
    if hasattr(item, "t_mapped"):  # a block
        tm = float(item.t_mapped[-1])
        return tm, lambda: float(item.t_dev[-1]), float(item.t_arrival[-1]), item.q_sensor[-1]
    s = item.sample
    tm = float((getattr(s, "extra", None) or {}).get("t_host_mapped", math.nan))
    return tm, lambda: float(s.t_dev), float(item.t_arrival), np.asarray(item.q_sensor, dtype=float).reshape(4)
