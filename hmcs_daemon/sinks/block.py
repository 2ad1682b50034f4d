"""One node's fused samples of one read pass, as columns: what the pipeline makes and the outputs get.

The daemon fuses a node's samples of a read pass in one call (:meth:`hmcs_daemon.pipeline.NodePipeline.
process_block`) and hands every output the pass's :class:`NodeBlock` objects in one call
(:meth:`hmcs_daemon.sinks.base.Sink.handle_blocks`). A block holds arrays (orientations, the filter's
states, times); the per-row :class:`~hmcs_daemon.sinks.base.NodeOutput` objects that outputs written
for rows (CSV, LSL, VMC, the exports, the body tracker) read are built from them only when asked for
(:meth:`NodeBlock.rows`), with the same contents as the pipeline's rows always had: the same sample
objects, orientations, internal values and counters, value for value.

A block is not changed after the pipeline made it; its rows are built once (by whichever output asks
first) and shared by every output.
"""

from __future__ import annotations

from typing import Any, Iterator, Sequence

import numpy as np

from hmcs_daemon.sinks.base import NodeOutput

try:  # the compiled read pass's type for a block's per-row counters (its chunks hold them compactly)
    from hmcs_daemon._pass_accel import RowCounters as _RowCounters
except ImportError:  # pragma: no cover - built without the extension: a list
    _RowCounters = list


class NodeBlock:
    """``n`` fused samples of one node, oldest first.

    :param node: the node's configured name. :param segment: its body segment, or ``""``.
    :param samples: the calibrated input samples (SI units), ``n`` :class:`drivers.sample.Sample`; or
        ``None`` with ``frames`` (and ``index``): built from the decoded frames when read.
    :param t_mapped: each sample's device time on the host clock (``extra["t_host_mapped"]`` of its
        row), ``n`` floats, seconds.
    :param t_arrival: host time each sample's bytes arrived, ``n`` floats, seconds.
    :param q_sensor: filter outputs, sensor to ENU earth, ``[w, x, y, z]``, (n, 4) float64.
    :param q_segment: segment orientations after alignment, (n, 4) float64; the same array as
        ``q_sensor`` when the node has no alignment.
    :param states: the filter's state after each sample, (n, N_STATE) float64, when the filter's
        internal values are a :class:`hmcs_daemon.fusion.snapshot.StateInternals` of kind
        ``internals_kind``; else ``None`` and ``internals`` holds one mapping per row.
    :param counters: per row the pipeline's counters (a tuple, in the order of ``counter_keys``); held as
        a sequence of those tuples (``hmcs_daemon._pass_accel.RowCounters``, which the compiled read pass
        makes for its chunks without a tuple per row; a list without the extension).
    :param reinit: the rows (indices) whose counters carry ``reinit = 1`` (the first after the filter
        started over). :param aligned: every row's ``aligned`` counter.
    :param bias_valid: per row the ``bias_valid`` counter, or ``None`` without gyro-bias tracking.
    :param link: the link's health entries added to every row's counters after the pipeline's own.
    """

    __slots__ = ("node", "segment", "_samples", "frames", "index", "t_mapped", "t_arrival", "q_sensor", "q_segment",
                 "states", "internals_kind", "internals", "counter_keys", "counters", "reinit", "aligned", "bias_valid",
                 "link", "_rows", "n")

    def __init__(self, node: str, segment: str, samples: list | None, t_mapped: list, t_arrival: list,
                 q_sensor: np.ndarray, q_segment: np.ndarray, states: np.ndarray | None = None,
                 internals_kind: type | None = None, internals: list | None = None,
                 counter_keys: tuple = (), counters: list | None = None, reinit: list | None = None,
                 aligned: int = 1, bias_valid: list | None = None, link: dict | None = None,
                 frames=None, index: list | None = None) -> None:
        self.node, self.segment = node, segment
        self._samples, self.t_mapped, self.t_arrival = samples, t_mapped, t_arrival
        #: with ``samples=None``: the decoded frames (:class:`drivers.formats.frames.FrameRows`) the rows'
        #: samples come from, and which of them (``index``; ``None``: all)
        self.frames, self.index = frames, index
        self.q_sensor, self.q_segment = q_sensor, q_segment
        self.states, self.internals_kind, self.internals = states, internals_kind, internals
        self.counter_keys, self.counters, self.link = counter_keys, _RowCounters(counters or []), link
        self.reinit, self.aligned, self.bias_valid = reinit or (), aligned, bias_valid
        self._rows: list[NodeOutput] | None = None
        #: the number of rows (``len()``, as a plain attribute for the read pass and the outputs)
        self.n = len(t_mapped)

    @staticmethod
    def from_rows(rows: list[NodeOutput]) -> "NodeBlock":
        """A block of rows that already exist (made one by one): :meth:`rows` gives them back, and the
        columns are built from them when read."""
        if not rows:
            raise ValueError("a block needs at least one row")
        return RowsBlock(rows)

    def __len__(self) -> int:
        return self.n

    @property
    def samples(self) -> list:
        """The rows' input samples (:class:`drivers.sample.Sample`), built from ``frames`` when first read."""
        s = self._samples
        if s is None:
            s = self.frames.samples()
            if self.index is not None:
                s = [s[i] for i in self.index]
            self._samples = s
        return s

    def _pick(self, values):
        """Rows ``index`` of a per-frame sequence or array of ``frames`` (all of it without an index)."""
        return values if self.index is None else (values[self.index] if isinstance(values, np.ndarray)
                                                  else [values[i] for i in self.index])

    @property
    def t_dev(self) -> np.ndarray:
        """Each row's device time, (n,) float64 seconds."""
        if self.frames is not None and self._samples is None:
            return np.array(self._pick(self.frames.t_dev), dtype=float)
        return np.array([s.t_dev for s in self.samples], dtype=float)

    @property
    def gyr(self) -> np.ndarray:
        """Each row's angular rate as the filter took it, (n, 3) float64 rad/s."""
        if self.frames is not None and self._samples is None:
            return self._pick(self.frames.gyr)
        return np.array([s.gyr for s in self.samples], dtype=float).reshape(len(self), 3)

    @property
    def acc(self) -> np.ndarray:
        """Each row's specific force, (n, 3) float64 m/s^2."""
        if self.frames is not None and self._samples is None:
            return self._pick(self.frames.acc)
        return np.array([s.acc for s in self.samples], dtype=float).reshape(len(self), 3)

    @property
    def has_mag(self) -> np.ndarray:
        """Whether each row has a magnetometer reading, (n,) bool."""
        if self.frames is not None and self._samples is None:
            if self.index is None:  # the decoder's bytes of 0 and 1 as they are (read-only, no copy)
                return np.frombuffer(self.frames.has_mag, dtype=bool)
            return np.frombuffer(bytes(self._pick(self.frames.has_mag)), dtype=np.uint8).astype(bool)
        return np.array([s.mag is not None for s in self.samples], dtype=bool)

    @property
    def mag(self) -> np.ndarray:
        """Each row's magnetic field, (n, 3) float64 uT; a row of NaN where there is no reading."""
        if self.frames is not None and self._samples is None:
            fr = self.frames
            if self.index is None and 0 not in fr.has_mag:  # every row has a reading: the decoder's array
                return fr.mag
            m = np.array(self._pick(fr.mag), dtype=float)
            m[~self.has_mag] = np.nan
            return m
        nan3 = (np.nan, np.nan, np.nan)
        return np.array([nan3 if s.mag is None else s.mag for s in self.samples], dtype=float).reshape(len(self), 3)

    @property
    def temp(self) -> np.ndarray:
        """Each row's die temperature, (n,) float64 deg C (NaN: unknown)."""
        if self.frames is not None and self._samples is None:
            return np.array(self._pick(self.frames.temp), dtype=float)
        return np.array([s.temp for s in self.samples], dtype=float)

    def counters_at(self, i: int) -> dict:
        """Row ``i``'s counters (a new dict; ``i = -1``: the last row's)."""
        if self._rows is not None:
            return self._rows[i].counters
        return self._counters(i % len(self))

    def _counters(self, i: int) -> dict:
        c = dict(zip(self.counter_keys, self.counters[i]))
        c["reinit"] = int(i in self.reinit)
        c["aligned"] = self.aligned
        if self.bias_valid is not None:
            c["bias_valid"] = self.bias_valid[i]
        if self.link is not None:
            c.update(self.link)
        return c

    def internals_at(self, i: int):
        """Row ``i``'s internal values (a mapping)."""
        if self.states is not None:
            return self.internals_kind(self.states[i])
        return self.internals[i]

    def rows(self) -> list[NodeOutput]:
        """The block's rows as :class:`NodeOutput` objects (built on the first call, then kept)."""
        rows = self._rows
        if rows is None:
            node, segment = self.node, self.segment
            qs, qg = self.q_sensor, self.q_segment
            same = qg is qs
            states, kind, internals = self.states, self.internals_kind, self.internals
            counters = self._counters
            rows = []
            append = rows.append
            for i, (s, tm, ta) in enumerate(zip(self.samples, self.t_mapped, self.t_arrival)):
                s.extra["t_host_mapped"] = tm
                q = qs[i]
                append(NodeOutput(node, segment, s, q, q if same else qg[i], None,
                                  kind(states[i]) if states is not None else internals[i], counters(i), ta))
            self._rows = rows
        return rows


class RowsBlock(NodeBlock):
    """A :class:`NodeBlock` of rows made one by one (the pipeline's row-by-row path, taken when an output
    reads rows anyway): nothing is built up front; the columns come from the rows when read."""

    __slots__ = ()

    def __init__(self, rows: list[NodeOutput]) -> None:  # noqa: D107 - see the class
        r0 = rows[0]
        self.node, self.segment = r0.node, r0.segment
        self._rows = rows
        self._samples = None
        self.frames = self.index = None
        self.link = None
        self.n = len(rows)

    @property
    def samples(self) -> list:
        return [r.sample for r in self._rows]

    @property
    def t_mapped(self) -> list:
        return [r.sample.extra.get("t_host_mapped", float("nan")) for r in self._rows]

    @property
    def t_arrival(self) -> list:
        return [r.t_arrival for r in self._rows]

    @property
    def q_sensor(self) -> np.ndarray:
        return np.array([r.q_sensor for r in self._rows], dtype=float)

    @property
    def q_segment(self) -> np.ndarray:
        rows = self._rows
        if all(r.q_segment is r.q_sensor for r in rows):
            return self.q_sensor
        return np.array([r.q_segment for r in rows], dtype=float)

    @property
    def states(self):
        return None

    @property
    def internals_kind(self):
        return None

    @property
    def internals(self) -> list:
        return [r.internals for r in self._rows]

    def rows(self) -> list[NodeOutput]:
        return self._rows


class BlockRows(Sequence):
    """The rows of several blocks as one sequence, built block by block as they are read (an output's
    thread builds them, not the thread that fused them)."""

    __slots__ = ("blocks", "_n", "_flat")

    def __init__(self, blocks: Sequence[NodeBlock]) -> None:
        self.blocks = list(blocks)
        self._n = sum(len(b) for b in self.blocks)
        self._flat: list[NodeOutput] | None = None

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[NodeOutput]:
        for b in self.blocks:
            yield from b.rows()

    def _list(self) -> list[NodeOutput]:
        if self._flat is None:
            self._flat = rows_of(self.blocks)
        return self._flat

    def __getitem__(self, i: Any):
        return self._list()[i]


def rows_of(blocks: Sequence[NodeBlock]) -> list[NodeOutput]:
    """Every row of ``blocks``, in order, as one list."""
    if len(blocks) == 1:
        return list(blocks[0].rows())
    out: list[NodeOutput] = []
    for b in blocks:
        out += b.rows()
    return out
