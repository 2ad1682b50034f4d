"""Body frames: every node-driven segment's orientation at one time, one frame per pace-node sample.

Live, :class:`hmcs_daemon.pipeline.BodyTracker` (``period_s=0``) pairs the segments as outputs arrive
and hands each frame to ``Sink.handle_body``. Offline (``hmcs export``), :class:`FrameCollector` keeps
every aligned output and :meth:`FrameCollector.frames` pairs them afterwards with the same rule as the
tracker: the pace node's samples are the frames, stamped with its device time; every other segment is
interpolated (normalised linear interpolation between its two nearest samples) at the pace sample's
pairing time (the device time mapped to the host clock, ``extra["t_host_mapped"]``, else the device
time), or held at its first / last sample outside its span. Frames start once every segment has an
aligned sample, so no frame mixes aligned and unaligned segments.
"""

from __future__ import annotations

import math
import threading
from array import array
from dataclasses import dataclass

import numpy as np

from hmcs_daemon.sinks.base import NodeOutput, Sink


@dataclass
class BodyFrames:
    """Paired frames of one body.

    :param t: (N,) device time of each frame, s (the pace node's samples).
    :param segments: segment name -> (N, 4) segment-to-ENU orientation ``q_GB`` (node-driven segments only;
        the others follow their parent, :meth:`hmcs_daemon.body.skeleton.Skeleton.resolve`).
    :param rate: the nominal frame rate, Hz.
    """

    t: np.ndarray
    segments: dict[str, np.ndarray]
    rate: float

    def __len__(self) -> int:
        return int(self.t.shape[0])


def interpolate(keys: np.ndarray, qs: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Orientations (len(at), 4) of a segment sampled at ascending ``keys`` (M,) with ``qs`` (M, 4), at times
    ``at``: normalised linear interpolation between the two samples around each time, the end samples
    outside (as :func:`hmcs_daemon.pipeline._at`)."""
    m = len(keys)
    if m == 1:
        return np.repeat(qs[:1], len(at), axis=0)
    i1 = np.clip(np.searchsorted(keys, at, side="right"), 1, m - 1)
    i0 = i1 - 1
    span = keys[i1] - keys[i0]
    f = np.clip(np.where(span > 0, (at - keys[i0]) / np.where(span > 0, span, 1.0), 1.0), 0.0, 1.0)
    q0, q1 = qs[i0], qs[i1]
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0.0, -q1, q1)
    q = q0 + f[:, None] * (q1 - q0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


class FrameCollector(Sink):
    """Keeps every aligned output of the node-driven segments, for :meth:`frames` at the end.

    :param pace_node: the node whose samples become the frames (default: the first node seen with a segment).
    :param rate: nominal rate of the frames, Hz.
    :param nodes: the body's nodes (outputs of other nodes are ignored), or ``None`` for all.
    """

    def __init__(self, pace_node: str | None = None, rate: float = 100.0, nodes=None) -> None:
        self.nodes = frozenset(nodes) if nodes is not None else None
        self.pace_node = pace_node
        self.rate = float(rate)
        # per segment: rows of (pairing time, device time, w, x, y, z), flat: 48 bytes a sample
        self._data: dict[str, array] = {}
        self._pace_segment: str | None = None
        self._lock = threading.Lock()
        self.samples = 0
        #: device times of the pace node's first and latest output (aligned or not), s: for progress
        self.first_t = self.last_t = math.nan

    def handle(self, out: NodeOutput) -> None:
        if self.nodes is not None and out.node not in self.nodes:
            return
        s = out.sample
        if out.node == self.pace_node:
            if math.isnan(self.first_t):
                self.first_t = s.t_dev
            self.last_t = s.t_dev
        if not out.segment or not out.counters.get("aligned", 1):
            return
        key = s.extra.get("t_host_mapped", math.nan) if s.extra else math.nan
        if not math.isfinite(key):
            key = s.t_dev
        self.add(out.node, out.segment, key, s.t_dev, out.q_segment)

    def add(self, node: str, segment: str, key: float, t_dev: float, q: np.ndarray) -> None:
        """One aligned segment orientation ``q`` (4,) with its pairing time ``key`` and device time, s."""
        with self._lock:
            if self.pace_node is None:
                self.pace_node = node
            if node == self.pace_node:
                self._pace_segment = segment
                if math.isnan(self.first_t):
                    self.first_t = t_dev
                self.last_t = t_dev
            rows = self._data.get(segment)
            if rows is None:
                rows = self._data[segment] = array("d")
            w, x, y, z = (float(v) for v in q)
            rows.extend((key, t_dev, w, x, y, z))
            self.samples += 1

    def frames(self) -> BodyFrames:
        """The paired frames (see the module docstring); empty when the pace node gave nothing."""
        with self._lock:
            data = {k: np.frombuffer(v, dtype=float).reshape(-1, 6).copy() for k, v in self._data.items()}
            pace = self._pace_segment
        if pace is None or pace not in data:
            return BodyFrames(np.zeros(0), {}, self.rate)
        arrays = {}
        for seg, rows in data.items():
            rows = rows[np.argsort(rows[:, 0], kind="stable")]  # a restarted clock keeps its order in ties
            arrays[seg] = (rows[:, 0], rows[:, 1], rows[:, 2:6])
        keys, t_dev, q_pace = arrays[pace]
        start = max(a[0][0] for a in arrays.values())
        keep = keys >= start
        keys, t_dev = keys[keep], t_dev[keep]
        out = {pace: q_pace[keep]}
        for seg, (k, _, q) in arrays.items():
            if seg != pace:
                out[seg] = interpolate(k, q, keys)
        return BodyFrames(t_dev, out, self.rate)
