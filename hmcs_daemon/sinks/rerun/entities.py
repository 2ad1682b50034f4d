"""Rows to chunks: what a Rerun output writes for each node and body, for one recording stream.

:class:`EntityWriter` keeps what it has seen (which nodes, which filter internals, which joints), logs the
static parts once (boxes, axes, series names and colours), and turns the rows held since its last call
into one chunk per entity: :meth:`EntityWriter.write_poses` the orientations, :meth:`EntityWriter.write_series`
everything else (of every node, or of the nodes named: a file output writes the nodes in turns). Rows
are packed into arrays as they come (:class:`_Packed`), so holding a period's rows costs little memory.
No threads, no queue: :mod:`hmcs_daemon.sinks.rerun.output` calls it.

Entities (paths from :class:`~hmcs_daemon.sinks.rerun.layout.EntityLayout`; ENU world, metres):

- ``world/nodes/<node>``: ``Transform3D`` of ``q_sensor`` per sample, with the node's place in a row
  beside the body; a box the size of a node and axes (static).
- ``world/skeleton/bones`` (``LineStrips3D``) and ``world/skeleton/joints`` (``Points3D``).
- ``joints/<joint>``: the joint's angles, degrees (one entity per joint, e.g. ``elbow`` with
  ``flexion`` and ``pronation``, so a panel per joint has its own scale).
- ``nodes/<node>/rotation``, for a node on a body segment (``neutral``): the segment's rotation away
  from its N-pose orientation as a rotation vector in the body's frame, degrees about the way the body
  faces, its left and up: 0 / 0 / 0 in the N-pose, and no gimbal lock (Euler angles of a forearm
  raised to the horizontal sit at pitch 90 degrees, where roll and yaw spin freely).
- ``nodes/<node>/euler``, for any other node: roll, pitch, yaw of ``q_segment`` in ENU, degrees,
  unwrapped (continuous: a turn past 180 degrees goes on to 181, not to -179).
- ``nodes/<node>/filter/lambda``, ``filter/errors`` (``*_error``), ``filter/flags`` (booleans as 0/1),
  ``filter/values`` (other numbers), ``filter/<key>`` (3-vectors such as ``bias``, rad/s); rows inside a
  stretch where a series holds still are left out (the line through the rest is the same line).
- ``nodes/<node>/gyr`` (rad/s), ``acc`` (m/s^2), ``mag`` (uT, samples with a fresh reading only).
- ``nodes/<node>/counters`` (every health counter, a series each), ``nodes/<node>/rate_hz`` and
  ``nodes/<node>/temp`` (deg C): a row every ``counter_period`` seconds of device time, and when
  nothing changed only every :data:`COUNTER_HOLD_S`.
- ``sink/dropped``, ``sink/queued``: the output's own health (rows not written, rows waiting).

The filter internals and the raw sensor series can be decimated (``diagnostics_every``: every k-th row
of each node); orientations, Euler angles and the skeleton never are.
"""

from __future__ import annotations

import collections
import itertools
import logging
import math
import operator
from dataclasses import dataclass, field
from typing import Any, ClassVar, Sequence

import numpy as np

from hmcs_daemon.fusion import quaternion as Q
from hmcs_daemon.fusion.snapshot import StateInternals
from hmcs_daemon.sinks.base import NodeOutput
from hmcs_daemon.sinks.rerun.columns import ColumnWriter, DeviceTime
from hmcs_daemon.sinks.rerun.layout import EntityLayout
from hmcs_daemon.sinks.rerun.poses import LivePoses

log = logging.getLogger(__name__)

#: half extents of the box drawn for a node, metres (about the size of a node's board)
NODE_HALF_SIZE = (0.04, 0.025, 0.01)
#: where the row of node boxes starts and how far apart they stand, metres ENU
NODE_ROW_ORIGIN = (0.0, -0.6, 1.0)
NODE_ROW_SPACING = 0.25
#: a counter that has not changed is logged again after this many seconds of device time only
COUNTER_HOLD_S = 4.0

#: distinct colours (Okabe-Ito, colour-blind safe, then a few more) for nodes and for series on one plot
PALETTE = [
    (230, 159, 0), (86, 180, 233), (0, 158, 115), (213, 94, 0), (0, 114, 178), (204, 121, 167),
    (240, 228, 66), (120, 120, 120), (148, 103, 189), (140, 86, 75), (23, 190, 207), (188, 189, 34),
]
#: filter internals not plotted because another series already shows them: ``mag_missing`` (the gaps of
#: ``nodes/<node>/mag``) and ``flags`` (the bit mask of the booleans in ``filter/flags``); each toggles
#: nearly every sample and would be most of the file
REDUNDANT_INTERNALS = frozenset({"mag_missing", "flags"})
XYZ_COLORS = [(220, 50, 47), (60, 170, 60), (38, 110, 210)]
EULER = ("roll", "pitch", "yaw")
BODY_AXES = ("forward", "left", "up")


@dataclass
class SkeletonRow:
    """One body's joint positions (m, ENU) and joint angles (deg) at device time ``t_dev`` (s)."""

    t_dev: float
    joints: dict
    angles: dict
    subject: str | None = None
    #: not a node's row (rows are grouped by ``node``)
    node: ClassVar[None] = None


@dataclass
class _Node:
    index: int
    position: np.ndarray
    path: str
    pending: list = field(default_factory=list)  # rows as they came, not packed yet
    blocks: list = field(default_factory=list)  # blocks of rows as they came, not packed yet
    block_rows: int = 0  # rows in them
    poses: list = field(default_factory=list)  # packs whose orientations are not written yet
    series: list = field(default_factory=list)  # packs whose series are not written yet
    euler_last: np.ndarray | None = None  # last written (unwrapped) roll, pitch, yaw, deg
    internal_kinds: dict[str, int] = field(default_factory=dict)  # key -> 0 (not shown), 1 or 3 values
    groups: dict[str, list[str]] = field(default_factory=dict)  # entity suffix -> scalar keys, in order
    counter_keys: set[str] = field(default_factory=set)
    counter_order: list[str] = field(default_factory=list)  # the columns of nodes/<node>/counters
    counter_named: dict[str, int] = field(default_factory=dict)  # entity -> columns named so far
    counter_sent: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)  # entity -> (row, t) last sent
    last_counter_t: float = -math.inf
    rate_t: float = math.nan
    rate_rows: int = 0
    diag_phase: int = 0  # rows seen, for the decimation of diagnostic series
    last_sent: dict[str, np.ndarray] = field(default_factory=dict)  # entity -> last row written (flat series)


class _Packed:
    """Consecutive rows of one node with a finite device time, packed into what the writer needs of
    them: arrays instead of objects, about 250 bytes a row where a row as it came holds about 2 KiB
    (its sample, quaternions, filter state and counters), so a file period's rows take little memory.

    ``t`` (N,) device time s, ``t_arrival`` (N,) s, ``q_sensor`` (N, 4); ``q_segment`` (N, 4) or
    ``euler`` (N, 3) deg when the rows came with their angles; the diagnostic rows (every k-th):
    ``diag`` their indexes (a slice), ``states`` (M, N_STATE) and ``kind`` (a
    :class:`~hmcs_daemon.fusion.snapshot.StateInternals` type) or ``internals`` (M mappings), ``first``
    the first one's internals (a mapping or None), ``gyr``, ``acc`` (M, 3), ``mag`` (K, 3) at ``has_mag`` (K,) of them; the
    rows the counters are written for: ``counter_t`` (C,), ``counter_rows`` (C dicts), ``rates``,
    ``temps`` (C,).
    """

    __slots__ = ("n", "t", "t_arrival", "q_sensor", "q_segment", "euler", "diag", "m", "states", "kind",
                 "internals", "first", "gyr", "acc", "mag", "has_mag", "counter_t", "counter_rows", "rates",
                 "temps")


#: rows of a node kept as they came before they are packed (:class:`_Packed`; at least this many): a
#: pack costs about the same whatever its rows (its arrays are built in a few calls), and rows or blocks
#: as they came take about 1 KiB each (the filter's state is most of it) until then
PACK_ROWS = 256
#: the same for a live view: its rows are packed soon, so the read passes' blocks it holds (about ten
#: objects each that Python's cyclic garbage collector tracks) are freed young. Held up to 256 rows
#: (2.5 s) at 100 nodes, some 70 000 of them were alive at any time and the collector, which runs per
#: 10 000 such objects allocated and not freed, ran about once a second for 5-80 ms each (gen 0) and
#: 40-130 ms (gen 1), holding the interpreter: 1.9 s in 45 s, most of the live view's p99 latency
#: (measured with ``gc.callbacks``, docs/config.md "The live view"). At 32 rows: 0.2 s in 45 s. This is
#: the least; with fewer nodes a live view packs less often (:func:`live_pack_rows`)
LIVE_PACK_ROWS = 32
#: rows of all nodes a live view holds as blocks at most: about three tracked objects a row (a block of
#: about three rows holds about ten), so about 10 000 objects, the collector's first threshold while
#: the daemon runs (``supervisor.GC_THRESHOLD0``)
LIVE_HELD_ROWS = 3_200


def live_pack_rows(nodes: int) -> int:
    """A live view's rows per pack for ``nodes`` nodes: :data:`LIVE_HELD_ROWS` shared among them, between
    :data:`LIVE_PACK_ROWS` and :data:`PACK_ROWS` (17 nodes: 188, 100 nodes: 32)."""
    return max(LIVE_PACK_ROWS, min(PACK_ROWS, LIVE_HELD_ROWS // max(1, nodes)))
#: what the packing takes out of each row (a C loop over the rows with ``map``, not Python code per row)
_EULER_KNOWN = operator.attrgetter("euler_known")
_NODE_CLASS = operator.attrgetter("node", "__class__")
_SAMPLE = operator.attrgetter("sample")
_T_DEV = operator.attrgetter("t_dev")
_T_ARRIVAL = operator.attrgetter("t_arrival")
_Q_SENSOR = operator.attrgetter("q_sensor")
_Q_SEGMENT = operator.attrgetter("q_segment")
_INTERNALS = operator.attrgetter("internals")
_GYR = operator.attrgetter("gyr")
_ACC = operator.attrgetter("acc")
_MAG = operator.attrgetter("mag")
#: what the packing of blocks reads of each (one C call per block)
_BLOCK_PARTS = operator.attrgetter("frames", "index", "t_arrival", "q_sensor", "q_segment", "states", "internals_kind")
#: what the packing reads of each block's decoded frames (one C call per block)
_FRAME_PARTS = operator.attrgetter("n", "t_dev", "gyr", "acc", "mag", "has_mag", "temp")


@dataclass
class _Body:
    rows: list = field(default_factory=list)
    static_done: bool = False
    joint_keys: dict[str, list[str]] = field(default_factory=dict)  # joint -> angle names, in order


class EntityWriter:
    """Writes rows of many nodes and bodies as chunks to one recording stream.

    :param rec: the ``rerun.RecordingStream`` (or a stand-in with ``log`` and ``send_columns``).
    :param layout: entity paths.
    :param nodes: node names known in advance (their order fixes colours and places in the row).
    :param bones: skeleton bones as ``(joint_a, joint_b)`` pairs; ``None`` pairs ``<segment>`` with
        ``<segment>.end`` (the names of ``Skeleton.joint_positions``), else one strip through the joints.
    :param raw_sensors: also write the calibrated gyroscope, accelerometer and magnetometer series.
    :param counter_period: seconds of device time between two written values of the health counters.
    :param diagnostics_every: write the filter internals and raw sensor series of every k-th row only.
    :param neutral: node -> ``(q_neutral, forward)``: the segment-to-ENU orientation (4,) of the node's
        segment in the N-pose and the way the body faces (``"+x"``, ... or a yaw in degrees), for Euler
        angles of 0 / 0 / 0 in the N-pose (see the module text).
    :param pack_rows: rows of a node held as they came before they are packed (:data:`PACK_ROWS`, a
        live view :func:`live_pack_rows`).
    :param live_poses: a live view's layout: the nodes' boxes are drawn by one entity for all of them,
        whose orientations :meth:`write_live_poses` writes after every read pass
        (:mod:`~hmcs_daemon.sinks.rerun.poses`); the per-node ``Transform3D`` rows are still written,
        with no box of their own.
    """

    def __init__(self, rec: Any, layout: EntityLayout, *, nodes: Sequence[str] = (),
                 bones: Sequence[tuple[str, str]] | None = None, raw_sensors: bool = True,
                 counter_period: float = 0.5, diagnostics_every: int = 1,
                 neutral: dict[str, tuple[np.ndarray, Any]] | None = None, live_poses: bool = False,
                 pack_rows: int = PACK_ROWS) -> None:
        if pack_rows < 1:
            raise ValueError(f"pack_rows must be at least 1, got {pack_rows!r}")
        self.rec = rec
        self.layout = layout
        self.cols = ColumnWriter(rec)
        self._hint = list(nodes)
        self._bones = [tuple(b) for b in bones] if bones is not None else None
        self._raw = bool(raw_sensors)
        self._counter_period = float(counter_period)
        self._every = int(diagnostics_every)
        self._neutral = {name: neutral_frame(q, fwd) for name, (q, fwd) in (neutral or {}).items()}
        self.nodes: dict[str, _Node] = {}
        self.bodies: dict[str | None, _Body] = {}
        self.written = 0  # node rows whose series were written
        self.held = 0  # node rows added and not written (nor given up on) yet
        self.not_written = 0  # rows given up on here (no finite device time, a failed chunk)
        self.not_written_by: collections.Counter = collections.Counter()  # node or "skeleton" -> rows
        self.errors = 0
        self._worlds: set[str] = set()
        self.health: dict[str, float] = {}  # sink/<key> values, set by the output
        self._health_static = False
        self._paths: dict[tuple[str, str], str] = {}  # (node, key) -> entity path of its series
        self.poses = LivePoses(rec, self.cols, layout, NODE_HALF_SIZE) if live_poses else None
        self._full: list[str] = []  # nodes whose blocks fill a pack, packed by pack_full()
        self.pack_rows = int(pack_rows)

    # ------------------------------------------------------------------ rows in
    def add(self, items: Sequence[Any], defer_packing: bool = False) -> None:
        """Hold rows (:class:`NodeOutput` or :class:`SkeletonRow`) for the next ``write_*`` calls.

        :param defer_packing: blocks that fill a node's pack (``pack_rows``) are packed by the next
            :meth:`pack_full` instead of here: a live view writes the pass's orientations first (a pack
            takes about 1 ms, and several nodes may fill theirs in the same pass).
        """
        nodes = self.nodes
        if items and all(map(is_block_class, set(map(type, items)))):  # each kind looked at once
            # blocks only (read passes', one per node and pass): grouped by node in their order, then
            # one step per node
            by_node: dict[str, list] = {}
            for b in items:
                run = by_node.get(b.node)
                if run is None:
                    by_node[b.node] = [b]
                else:
                    run.append(b)
            pause = self.cols.pause
            poses = self.poses
            for name, run in by_node.items():
                st = nodes.get(name)
                if st is None:
                    st = self._new_node(name)
                if st.pending:  # rows that came before, in order
                    self._pack(name, st)
                st.blocks += run
                if poses is not None:
                    poses.add(name, run)
                k = sum(map(len, run))
                st.block_rows += k
                self.held += k
                if st.block_rows >= self.pack_rows:
                    if defer_packing:
                        self._full.append(name)
                        continue
                    self._pack_blocks(name, st)
                    if pause is not None:  # as after a chunk: the other threads' turn
                        pause()
            return
        # a pass hands each node's rows one after the other: one step per run of a node's rows (or blocks)
        for (name, cls), run in itertools.groupby(items, _NODE_CLASS):
            if name is None:
                for it in run:
                    body = self.bodies.get(it.subject)
                    if body is None:
                        body = self.bodies[it.subject] = _Body()
                    body.rows.append(it)
                continue
            st = nodes.get(name)
            if st is None:
                st = self._new_node(name)
            if self.poses is not None:
                run = list(run)
                self.poses.add(name, run)
            if is_block_class(cls):
                if st.pending:  # rows that came before, in order
                    self._pack(name, st)
                k = 0
                for b in run:
                    st.blocks.append(b)
                    k += len(b)
                st.block_rows += k
                self.held += k
                full = st.block_rows >= self.pack_rows
            else:
                if st.blocks:
                    self._pack_blocks(name, st)
                pending = st.pending
                k = len(pending)
                pending.extend(run)
                self.held += len(pending) - k
                full = len(pending) >= self.pack_rows
            if full:
                self._pack_held(name, st)
                if self.cols.pause is not None:  # as after a chunk: the other threads' turn
                    self.cols.pause()

    def pack_full(self) -> None:
        """Pack the blocks of the nodes :meth:`add` left with a full pack (``defer_packing``), each
        followed by a pause (as after a chunk)."""
        pause = self.cols.pause
        while self._full:  # a pause may take more rows (and leave more nodes here)
            name = self._full.pop(0)
            st = self.nodes[name]
            if st.block_rows >= self.pack_rows:  # not packed meanwhile (a write of its poses or series packs)
                self._pack_blocks(name, st)
                if pause is not None:
                    pause()

    def discard(self) -> int:
        """Give up on every row held (counted as not written, per node); returns how many node rows."""
        n = 0
        for name, st in self.nodes.items():
            k = len(st.pending) + st.block_rows + sum(p.n for p in st.series)
            st.pending, st.poses, st.series, st.blocks, st.block_rows = [], [], [], [], 0
            self._lost(name, k)
            n += k
        for body in self.bodies.values():
            self._lost("skeleton", len(body.rows))
            body.rows = []
        self.held = 0
        if self.poses is not None:
            self.poses.discard()
        return n

    @property
    def joint_names(self) -> dict[str | None, list[str]]:
        """Subject -> joints with angle series met so far."""
        return {s: list(b.joint_keys) for s, b in self.bodies.items()}

    # ------------------------------------------------------------------ static parts
    def _world(self) -> None:
        import rerun as rr

        path = self.layout.world()
        if path not in self._worlds:
            self._worlds.add(path)
            self.rec.log(path, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _new_node(self, name: str) -> _Node:
        import rerun as rr

        if name in self._hint:
            index = self._hint.index(name)
        else:
            index = len(self._hint) + sum(1 for n in self.nodes if n not in self._hint)
        lay = self.layout
        self._world()
        pos = np.array([NODE_ROW_ORIGIN[0] + NODE_ROW_SPACING * index, NODE_ROW_ORIGIN[1], NODE_ROW_ORIGIN[2]],
                       dtype=np.float32)
        st = _Node(index=index, position=pos, path=lay.node_transform(name))
        color = PALETTE[index % len(PALETTE)]
        rec = self.rec
        if self.poses is not None:  # its box is drawn by the one entity of every node's box (poses.py)
            self.poses.node(name, pos, color)
        else:
            rec.log(st.path, rr.Boxes3D(half_sizes=[NODE_HALF_SIZE], colors=[color], labels=[name], fill_mode="solid"),
                    static=True)
            rec.log(st.path, rr.TransformAxes3D(axis_length=0.12), static=True)
        if name in self._neutral:
            rec.log(lay.node_series(name, "rotation"),
                    rr.SeriesLines(names=[f"{name} about {a}" for a in BODY_AXES], colors=XYZ_COLORS), static=True)
        else:
            rec.log(lay.node_series(name, "euler"),
                    rr.SeriesLines(names=[f"{name} {a}" for a in EULER], colors=XYZ_COLORS), static=True)
        if self._raw:
            for key, unit in (("gyr", "rad/s"), ("acc", "m/s^2"), ("mag", "uT")):
                rec.log(lay.node_series(name, key),
                        rr.SeriesLines(names=[f"{name} {key} {a} ({unit})" for a in "xyz"], colors=XYZ_COLORS),
                        static=True)
        self.nodes[name] = st
        return st

    # ------------------------------------------------------------------ orientations
    def node_names(self, slot: int, slots: int) -> list[str]:
        """The nodes whose place in the row of nodes is ``slot`` modulo ``slots`` (a node's share of the
        steps that spread a period's writes)."""
        return [name for name, st in self.nodes.items() if st.index % slots == slot]

    def _selected(self, names: Sequence[str] | None) -> list[tuple[str, _Node]]:
        """``(name, state)`` of the nodes ``names`` (every node met so far when ``None``)."""
        if names is None:
            return list(self.nodes.items())
        nodes = self.nodes
        return [(n, nodes[n]) for n in names if n in nodes]

    def write_poses(self, names: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One ``Transform3D`` chunk per node (of ``names``, default all) for the rows held since the
        last call; returns the arrival times (s, ``time.monotonic()``) and the device times (s) of the
        rows written, for the output's latency figures."""
        arrivals: list[np.ndarray] = []
        devices: list[np.ndarray] = []
        for name, st in self._selected(names):
            self._pack_held(name, st)
            packs, st.poses = st.poses, []
            if not packs:
                continue
            t = _joined([p.t for p in packs])
            q = _joined([p.q_sensor for p in packs])
            try:
                self.cols.transforms(st.path, np.round(t * 1e9).astype(np.int64), q, st.position)
            except Exception:
                self.errors += 1
                log.exception("Rerun: writing %d orientations of %s failed", len(t), st.path)
                continue
            arrivals.append(_joined([p.t_arrival for p in packs]))
            devices.append(t)
        if not arrivals:
            return np.zeros(0), np.zeros(0)
        return _joined(arrivals), _joined(devices)

    def write_live_poses(self) -> np.ndarray:
        """With ``live_poses``: one row of every node's newest orientation for the rows added since the
        last call; returns the arrival times (s, ``time.monotonic()``) of the rows it carried."""
        try:
            return self.poses.write()
        except Exception:
            self.errors += 1
            log.exception("Rerun: writing the live orientations failed")
            return np.zeros(0)

    def _pack(self, name: str, st: _Node) -> None:
        """Pack the node's pending rows (:class:`_Packed`) for its next writes. Rows without a finite
        device time have no place on the timeline: they are counted as not written here."""
        rows, st.pending = st.pending, []
        samples = list(map(_SAMPLE, rows))
        t = np.fromiter(map(_T_DEV, samples), dtype=float, count=len(rows))
        keep = np.isfinite(t)
        if not keep.all():
            lost = int((~keep).sum())
            self._lost(name, lost)
            self.held -= lost
            rows = [o for o, k in zip(rows, keep) if k]
            samples = [s for s, k in zip(samples, keep) if k]
            t = t[keep]
        n = len(rows)
        if not n:
            return
        p = _Packed()
        p.n, p.t = n, t
        p.t_arrival = np.fromiter(map(_T_ARRIVAL, rows), dtype=float, count=n)
        q_sensor = list(map(_Q_SENSOR, rows))
        p.q_sensor = _stack(q_sensor, 4)
        p.euler = p.q_segment = None
        if name not in self._neutral and any(map(_EULER_KNOWN, rows)):
            p.euler = np.array([o.euler_deg for o in rows], dtype=float).reshape(n, 3)
        else:
            q_segment = list(map(_Q_SEGMENT, rows))
            # a node without alignment hands the same array as both (the same values: no second copy)
            p.q_segment = p.q_sensor if all(map(operator.is_, q_segment, q_sensor)) else _stack(q_segment, 4)
        # diagnostic series: every k-th row of the node, those i with (diag_phase + i) % every == 0
        every = self._every
        if every > 1:
            first = -st.diag_phase % every
            st.diag_phase = (st.diag_phase + n) % every
            p.diag = slice(first, None, every)
            diag = rows[p.diag]
            diag_samples = samples[p.diag]
        else:
            p.diag = slice(None)
            diag = rows
            diag_samples = samples
        p.m = m = len(diag)
        p.states = p.kind = p.internals = p.first = p.gyr = p.acc = p.mag = p.has_mag = None
        if m:
            values = list(map(_INTERNALS, diag))
            p.first = values[0]  # read (built) only when a write starts with this pack
            kind = type(values[0])
            if issubclass(kind, StateInternals) and kind is not StateInternals \
                    and all(map(operator.is_, map(type, values), itertools.repeat(kind))):
                p.kind = kind
                p.states = np.concatenate([v.state for v in values]).reshape(m, -1)
            else:
                p.internals = values
            if self._raw:
                p.gyr = _stack(list(map(_GYR, diag_samples)), 3)
                p.acc = _stack(list(map(_ACC, diag_samples)), 3)
                mags = list(map(_MAG, diag_samples))
                fresh = list(map(operator.is_not, mags, itertools.repeat(None)))
                if all(fresh):
                    p.has_mag = np.arange(m, dtype=np.intp)
                    p.mag = _stack(mags, 3)
                else:
                    p.has_mag = np.flatnonzero(np.array(fresh, dtype=bool)).astype(np.intp)
                    p.mag = _stack(list(itertools.compress(mags, fresh)), 3)
        self._finish_pack(st, p, lambda i: rows[i].counters, lambda i: samples[i].temp)

    def _pack_held(self, name: str, st: _Node) -> None:
        """Pack what the node holds, rows or blocks (one kind at a time: :meth:`add` packs the one before
        the other comes)."""
        if st.pending:
            self._pack(name, st)
        if st.blocks:
            self._pack_blocks(name, st)

    def _pack_blocks(self, name: str, st: _Node) -> None:
        """:meth:`_pack` of the node's blocks: their columns as they are (``t_dev``, ``t_arrival``,
        ``q_sensor``, ``q_segment``, ``states``, ``gyr``, ``acc``, ``mag`` with ``has_mag``, ``temp``),
        the same values as their rows'."""
        blocks, st.blocks, st.block_rows = st.blocks, [], 0
        # the pipeline's blocks whose samples are their chunk's decoded frames, whole: every attribute
        # read in one pass over the blocks and the frames' columns as the decoder made them (lists and
        # arrays), once per pack, instead of a block's properties built per block and column (most
        # blocks hold 1-5 rows)
        frames = parts = None
        try:
            parts = list(map(_BLOCK_PARTS, blocks))
        except AttributeError:  # a stand-in without them: the properties below
            pass
        if parts is not None:
            frames, index, t_arrival, q_sensor, q_segment, states, kinds = zip(*parts)
            if index.count(None) != len(index) or any(map(operator.is_, frames, itertools.repeat(None))):
                frames = None
        else:
            t_arrival = [b.t_arrival for b in blocks]
            q_sensor = [b.q_sensor for b in blocks]
            q_segment = [b.q_segment for b in blocks]
            states = [b.states for b in blocks]
            kinds = [b.internals_kind for b in blocks]
        if frames is not None:
            # the frames' columns, each a tuple with one entry per block (no Python code per block)
            f_n, f_t, f_gyr, f_acc, f_mag, f_has, f_temp = zip(*map(_FRAME_PARTS, frames))
            n = sum(f_n)
            t = np.fromiter(itertools.chain.from_iterable(f_t), dtype=float, count=n)
        else:
            t = _columns([b.t_dev for b in blocks])
            n = len(t)
        if not n or not np.isfinite(t).all():  # rows off the timeline: the rows' path counts them
            st.pending = [o for b in blocks for o in b.rows()]
            if st.pending:
                self._pack(name, st)
            return
        p = _Packed()
        p.n, p.t = n, t
        p.t_arrival = np.fromiter(itertools.chain.from_iterable(t_arrival), dtype=float, count=n)
        p.q_sensor = _columns(q_sensor)
        p.euler = None
        if all(map(operator.is_, q_segment, q_sensor)):
            p.q_segment = p.q_sensor
        else:
            p.q_segment = _columns(q_segment)
        every = self._every
        if every > 1:
            first = -st.diag_phase % every
            st.diag_phase = (st.diag_phase + n) % every
            p.diag = slice(first, None, every)
        else:
            p.diag = slice(None)
        p.m = m = len(range(n)[p.diag])
        p.states = p.kind = p.internals = p.first = p.gyr = p.acc = p.mag = p.has_mag = None
        if m:
            kind = kinds[0]
            if kind is not None and issubclass(kind, StateInternals) and kind is not StateInternals \
                    and not any(map(operator.is_, states, itertools.repeat(None))) \
                    and all(map(operator.is_, kinds, itertools.repeat(kind))):
                p.kind = kind
                p.states = np.ascontiguousarray(_joined(list(states))[p.diag])
                p.first = kind(p.states[0])
            else:
                values = [b.internals_at(i) for b in blocks for i in range(len(b))][p.diag]
                p.first = values[0]
                p.internals = values
            if self._raw:
                if frames is None:
                    p.gyr = _columns([b.gyr for b in blocks])[p.diag]
                    p.acc = _columns([b.acc for b in blocks])[p.diag]
                    has = _columns([b.has_mag for b in blocks], bool)[p.diag]
                    mag = _columns([b.mag for b in blocks])[p.diag]
                else:  # has_mag: the decoder's bytes of 0 and 1; a row without a reading is not read below
                    p.gyr = _columns(f_gyr)[p.diag]
                    p.acc = _columns(f_acc)[p.diag]
                    has = np.frombuffer(b"".join(f_has), dtype=bool)[p.diag]
                    mag = _columns(f_mag)[p.diag]
                p.has_mag = np.flatnonzero(has).astype(np.intp)
                p.mag = mag if len(p.has_mag) == m else mag[has]
        starts = np.cumsum((0,) + f_n) if frames is not None else np.cumsum([0] + [len(b) for b in blocks])

        def counters(i: int) -> dict:
            k = int(np.searchsorted(starts, i, side="right")) - 1
            return blocks[k].counters_at(i - int(starts[k]))

        temps = None

        def temp(i: int) -> float:
            nonlocal temps
            if temps is None:
                temps = _columns([b.temp for b in blocks]) if frames is None else \
                    np.fromiter(itertools.chain.from_iterable(f_temp), dtype=float, count=n)
            return temps[i]

        self._finish_pack(st, p, counters, temp)

    def _finish_pack(self, st: _Node, p: _Packed, counters: Any, temp: Any) -> None:
        """The counters of the rows picked for them (``counters(i)``: row ``i``'s counters, ``temp(i)``
        its temperature); then ``p`` is held for the node's next writes."""
        t = p.t
        # the health counters of the rows `counter_period` apart
        picked, rates = self._counter_rows(st, t)
        p.counter_t = t[picked]
        p.counter_rows, p.rates, p.temps = [], [], []
        for j, i in enumerate(picked):
            row = {key: float(v) for key, v in (counters(i) or {}).items()
                   if type(v) in _PLAIN_NUMBERS or _numeric_kind(v) == 1}
            for key in row:
                if key not in st.counter_keys:
                    st.counter_keys.add(key)
                    st.counter_order.append(key)
            p.counter_rows.append(row)
            p.rates.append(next((v for k, v in row.items() if "rate" in k), rates[j]))
            p.temps.append(float(temp(i)))
        st.poses.append(p)
        st.series.append(p)

    # ------------------------------------------------------------------ series
    def write_series(self, names: Sequence[str] | None = None, bodies: bool = True) -> int:
        """Every other entity's chunk for the rows held since the last call, of the nodes ``names``
        (default all) and, with ``bodies``, of the skeletons; returns node rows written."""
        n_done = 0
        for name, st in self._selected(names):
            self._pack_held(name, st)
            packs, st.series = st.series, []
            if packs:
                self.held -= sum(p.n for p in packs)
                try:
                    n_done += self._node_series(name, st, packs)
                except Exception:
                    n = sum(p.n for p in packs)
                    self.errors += 1
                    self._lost(name, n)
                    log.exception("Rerun: writing the series of %s failed for %d rows", name, n)
        for subject, body in (self.bodies.items() if bodies else ()):
            rows, body.rows = body.rows, []
            if rows:
                try:
                    self._skeleton(subject, body, rows)
                except Exception:
                    self.errors += 1
                    self._lost("skeleton", len(rows))
                    log.exception("Rerun: writing the skeleton failed for %d rows", len(rows))
        self.written += n_done
        return n_done

    def _lost(self, who: str, n: int) -> None:
        if n > 0:
            self.not_written += n
            self.not_written_by[who] += n

    def write_health(self, t_dev: float) -> None:
        """The output's own counters (:attr:`health`) at device time ``t_dev``."""
        import rerun as rr

        if not self.health or not math.isfinite(t_dev):
            return
        if not self._health_static:
            self._health_static = True
            for key in self.health:
                self.rec.log(self.layout.sink_health(key), rr.SeriesLines(names=[f"{key} rows"]), static=True)
        tns = np.array([round(t_dev * 1e9)], dtype=np.int64)
        for key, value in self.health.items():
            self.cols.scalars(self.layout.sink_health(key), tns, np.array([float(value)]))

    def _series_path(self, name: str, key: str) -> str:
        """``layout.node_series(name, key)``, made once per node and key (a write asks for each of a
        node's entities every time)."""
        paths = self._paths
        path = paths.get((name, key))
        if path is None:
            path = paths[(name, key)] = self.layout.node_series(name, key)
        return path

    def _node_series(self, name: str, st: _Node, packs: list[_Packed]) -> int:
        t = _joined([p.t for p in packs])
        n = len(t)
        tns = np.round(t * 1e9).astype(np.int64)
        times = DeviceTime(tns)

        frame = self._neutral.get(name)
        if frame is None:
            if all(p.euler is None for p in packs):
                eul = Q.euler_deg_rows(_joined([p.q_segment for p in packs]))
            else:
                eul = _joined([p.euler if p.euler is not None else Q.euler_deg_rows(p.q_segment) for p in packs])
            eul = self._unwrap(st, eul)
            self.cols.scalars(self._series_path(name, "euler"), times, eul)
        else:
            q = _joined([p.q_segment for p in packs])
            rv = np.degrees(Q.to_rotation_vector(Q.multiply(Q.multiply(frame[0], q), frame[1])))
            self.cols.scalars(self._series_path(name, "rotation"), times, rv)

        # diagnostic series: every k-th row of the node (chosen when packed)
        diag = [p for p in packs if p.m]
        if diag:
            if len(diag) == len(packs) and all(p.m == p.n for p in packs):
                dtns, dtimes = tns, times
            else:
                offsets = np.cumsum([0] + [p.n for p in packs])
                dtns = _joined([tns[o:o + p.n][p.diag] for o, p in zip(offsets, packs) if p.m])
                dtimes = DeviceTime(dtns)
            self._internals(st, name, diag, dtns)
            if self._raw:
                self.cols.scalars(self._series_path(name, "gyr"), dtimes, _joined([p.gyr for p in diag]))
                self.cols.scalars(self._series_path(name, "acc"), dtimes, _joined([p.acc for p in diag]))
                has_mag = _joined([p.has_mag + o for o, p in zip(np.cumsum([0] + [p.m for p in diag]), diag)])
                if len(has_mag):
                    mag = _joined([p.mag for p in diag])
                    self.cols.scalars(self._series_path(name, "mag"), dtns if len(has_mag) == len(dtns)
                                      else dtns[has_mag], mag)
        self._counters(st, name, packs)
        return n

    @staticmethod
    def _unwrap(st: _Node, eul: np.ndarray) -> np.ndarray:
        """Continuous angles: each value moved by a multiple of 360 deg to within 180 of the one before
        (across calls too), so a plot never draws the +-180 wrap as a vertical line."""
        good = np.all(np.isfinite(eul), axis=1)
        if not good.all():
            out = eul.copy()
            if good.any():
                out[good] = EntityWriter._unwrap(st, eul[good])
            return out
        prev = st.euler_last
        stacked = eul if prev is None else np.vstack([prev, eul])
        out = np.unwrap(stacked, period=360.0, axis=0)
        if prev is not None:
            out = out[1:]
        st.euler_last = out[-1].copy()
        return out

    def _classify(self, st: _Node, name: str, internals: dict) -> None:
        """Put keys not met before into their entity: ``filter/lambda``, ``filter/errors`` (``*_error``),
        ``filter/flags`` (booleans as 0/1), ``filter/values`` (other numbers), ``filter/<key>`` (3-vectors)."""
        import rerun as rr

        changed: set[str] = set()
        for key, value in internals.items():
            if key in st.internal_kinds:
                continue
            if key in REDUNDANT_INTERNALS:
                st.internal_kinds[key] = 0
                continue
            kind = _numeric_kind(value)
            if kind == 0 and value is None:
                continue  # not known yet (e.g. a reference not measured so far): look again next time
            st.internal_kinds[key] = kind
            if kind == 3:
                self.rec.log(self._series_path(name, f"filter/{key}"),
                             rr.SeriesLines(names=[f"{name} {key} {a}" for a in "xyz"], colors=XYZ_COLORS),
                             static=True)
            elif kind == 1:
                if key == "lambda":
                    group = "lambda"
                elif key.endswith("_error"):
                    group = "errors"
                elif isinstance(value, (bool, np.bool_)):
                    group = "flags"
                else:
                    group = "values"
                st.groups.setdefault(group, []).append(key)
                changed.add(group)
        for group in changed:
            keys = st.groups[group]
            self.rec.log(self._series_path(name, f"filter/{group}"),
                         rr.SeriesLines(names=[f"{name} {k}" for k in keys],
                                        colors=[PALETTE[i % len(PALETTE)] for i in range(len(keys))]),
                         static=True)

    def _internals(self, st: _Node, name: str, packs: list[_Packed], tns: np.ndarray) -> None:
        """The filter's series of the diagnostic rows of ``packs`` at device times ``tns`` (int64 ns)."""
        first = packs[0].first or {}
        if any(k not in st.internal_kinds for k in first):
            self._classify(st, name, first)
        n = len(tns)
        kind = packs[0].kind
        if kind is not None and all(p.kind is kind for p in packs):
            # the filter's vectorised conversion of the whole chunk (the same values as row by row)
            self._internals_arrays(st, name, kind.many(_joined([p.states for p in packs])), first, tns)
            return
        dicts = [v or {} for p in packs
                 for v in (p.internals if p.kind is None else [p.kind(s) for s in p.states])]
        keys_all = [k for keys in st.groups.values() for k in keys]
        table = None
        if keys_all:
            # every scalar internal of every row in one pass (one itemgetter call per row)
            pick = operator.itemgetter(*keys_all)
            try:
                table = np.array([pick(d) for d in dicts], dtype=float).reshape(n, len(keys_all))
            except (KeyError, TypeError, ValueError):  # a key missing or a value not a number: one by one
                table = np.array([[_as_float(d.get(k)) for k in keys_all] for d in dicts],
                                 dtype=float).reshape(n, len(keys_all))
        col = 0
        for group, keys in st.groups.items():
            vals = table[:, col:col + len(keys)]
            col += len(keys)
            self._flat_aware(st, self._series_path(name, f"filter/{group}"), tns,
                             vals[:, 0] if len(keys) == 1 else vals)
        for key, kind in st.internal_kinds.items():
            if kind != 3 or key not in first:
                continue
            vecs = [d.get(key) for d in dicts]
            try:
                vals = np.array(vecs, dtype=float).reshape(n, 3)
            except (TypeError, ValueError):  # some rows without it
                vals = np.full((n, 3), np.nan)
                for i, v in enumerate(vecs):
                    if v is not None:
                        vals[i] = np.asarray(v, dtype=float).reshape(3)
            self._flat_aware(st, self._series_path(name, f"filter/{key}"), tns, vals)

    def _internals_arrays(self, st: _Node, name: str, arrays: dict[str, np.ndarray], first: Any,
                          tns: np.ndarray) -> None:
        """:meth:`_internals` from one array per name (a row per sample; a missing vector is a row of NaN)."""
        for group, keys in st.groups.items():
            vals = np.column_stack([np.asarray(arrays[k], dtype=float) for k in keys])
            self._flat_aware(st, self._series_path(name, f"filter/{group}"), tns,
                             vals[:, 0] if len(keys) == 1 else vals)
        for key, kind in st.internal_kinds.items():
            if kind != 3 or key not in first:
                continue
            vals = np.asarray(arrays[key], dtype=float).reshape(len(tns), 3)
            self._flat_aware(st, self._series_path(name, f"filter/{key}"), tns, vals)

    def _flat_aware(self, st: _Node, path: str, tns: np.ndarray, vals: np.ndarray) -> None:
        """Write a filter series without the rows inside flat stretches (see :func:`changes_only`): flags
        and references change a few times an hour, and each row would cost as much as a moving one."""
        keep = changes_only(vals, st.last_sent.get(path))
        if len(keep) == 0:
            return
        st.last_sent[path] = vals[keep[-1]].copy() if vals.ndim > 1 else np.array([vals[keep[-1]]])
        self.cols.scalars(path, tns[keep], vals[keep])

    def _counters(self, st: _Node, name: str, packs: list[_Packed]) -> None:
        """The rows that are ``counter_period`` of device time apart; each counter's values in one chunk.
        A counter whose value did not change is sent again only every :data:`COUNTER_HOLD_S`."""
        import rerun as rr

        rows_c = [r for p in packs for r in p.counter_rows]
        if not rows_c:
            return
        counter_keys = st.counter_order
        rate_col = [r for p in packs for r in p.rates]
        temp_col = [r for p in packs for r in p.temps]
        t_picked = _joined([p.counter_t for p in packs])
        tns = np.round(t_picked * 1e9).astype(np.int64)
        t_end = float(t_picked[-1])
        groups = [("counters", counter_keys, np.array([[r.get(k, math.nan) for k in counter_keys] for r in rows_c])),
                  ("rate_hz", ["rate_hz"], np.array(rate_col)[:, None]),
                  ("temp", ["temp"], np.array(temp_col)[:, None])]
        for entity, keys, vals in groups:
            if not keys:
                continue
            keep = ~np.all(np.isnan(vals), axis=1)
            if not keep.any():
                continue
            vals, ttt = vals[keep], tns[keep]
            sent = st.counter_sent.get(entity)
            last = vals[-1]
            if sent is not None and sent[0].shape == last.shape and np.array_equal(
                    np.vstack([vals, sent[0]]).min(axis=0), np.vstack([vals, sent[0]]).max(axis=0), equal_nan=True) \
                    and t_end - sent[1] < COUNTER_HOLD_S:
                continue  # unchanged (most counters are 0 for hours): a chunk costs as much as a busy one
            st.counter_sent[entity] = (last.copy(), t_end)
            path = self._series_path(name, entity)
            if st.counter_named.get(entity) != len(keys):
                st.counter_named[entity] = len(keys)
                self.rec.log(path, rr.SeriesLines(names=[f"{name} {k}" for k in keys],
                                                  colors=[PALETTE[i % len(PALETTE)] for i in range(len(keys))]),
                             static=True)
            self.cols.scalars(path, ttt, vals[:, 0] if len(keys) == 1 else vals)

    def _counter_rows(self, st: _Node, t: np.ndarray) -> tuple[list[int], list[float]]:
        """The rows of device times ``t`` that are ``counter_period`` after the last one picked (the first
        ever is picked), and the rate at each (rows since the one picked before over their span, Hz)."""
        picked: list[int] = []
        rates: list[float] = []
        period = self._counter_period
        n = len(t)
        if n == 0:
            return picked, rates
        if math.isnan(st.rate_t):  # the node's first row: rate counted from here
            st.rate_t, st.rate_rows = float(t[0]), -1
        last = st.last_counter_t
        if n > 1 and period > 0 and bool(np.all(t[1:] >= t[:-1])):
            # rising times (the rule): the next row picked is the first at least `period` after the last
            # picked, found by bisection instead of a look at every row
            i = 0
            while True:
                i += int(np.searchsorted(t[i:], last + period, side="left"))
                # the rule compares t - last >= period, which rounding may decide otherwise than
                # t >= last + period: step to the rows where it holds
                while i < n and t[i] - last < period:
                    i += 1
                while i > 0 and (not picked or i - 1 > picked[-1]) and t[i - 1] - last >= period:
                    i -= 1
                if i >= n:
                    break
                picked.append(i)
                last = float(t[i])
                i += 1
                if i >= n:
                    break
        else:
            for i, ti in enumerate(t.tolist()):
                if ti - last >= period:
                    picked.append(i)
                    last = ti
        prev = -1
        for i in picked:
            ti = float(t[i])
            rows = st.rate_rows + (i - prev)
            span = ti - st.rate_t
            rates.append(round(rows / span, 3) if span > 0 else math.nan)
            st.rate_t, st.rate_rows, prev = ti, 0, i
        st.rate_rows += n - 1 - prev
        st.last_counter_t = last
        return picked, rates

    # ------------------------------------------------------------------ skeleton
    def _skeleton(self, subject: str | None, body: _Body, rows: list[SkeletonRow]) -> None:
        import rerun as rr

        finite = [r for r in rows if math.isfinite(r.t_dev)]
        self._lost("skeleton", len(rows) - len(finite))
        rows = finite
        if not rows:
            return
        names = list(rows[0].joints.keys())
        same = [r for r in rows if list(r.joints.keys()) == names]
        if len(same) != len(rows):  # the joint set changed within one call: keep the first set's rows
            self._lost("skeleton", len(rows) - len(same))
            rows = same
        n = len(rows)
        lay = self.layout
        t = np.array([r.t_dev for r in rows], dtype=float)
        tns = np.round(t * 1e9).astype(np.int64)
        times = DeviceTime(tns)
        pos = np.array([[np.asarray(r.joints[j], dtype=float).reshape(3) for j in names] for r in rows])  # (n, J, 3)
        idx = {j: i for i, j in enumerate(names)}
        bones = self._bones
        if bones is None:
            bones = [(j, j + ".end") for j in names if j + ".end" in idx] or None
        if bones is not None:
            pairs = [(idx[a], idx[b]) for a, b in bones if a in idx and b in idx]
            strips = pos[:, [p for pair in pairs for p in pair], :].reshape(n * len(pairs), 2, 3)
            per_row = len(pairs)
        else:
            strips = pos  # one strip per row through all joints
            per_row = 1
        if not body.static_done:
            body.static_done = True
            self._world()
            self.rec.log(lay.bones(subject), rr.LineStrips3D.from_fields(radii=[0.015], colors=[(200, 200, 200)]),
                         static=True)
            self.rec.log(lay.joints(subject), rr.Points3D.from_fields(radii=[0.025], colors=[(250, 200, 40)]),
                         static=True)
        if per_row:
            self.cols.columns(lay.bones(subject), times,
                              rr.LineStrips3D.columns(strips=strips.astype(np.float32)).partition([per_row] * n))
        self.cols.columns(lay.joints(subject), times,
                          rr.Points3D.columns(positions=pos.reshape(-1, 3).astype(np.float32)).partition([len(names)] * n))
        # joint angles: "elbow.flexion" and "elbow.pronation" go to one entity "joints/elbow"; each
        # joint's columns keep the order they were first met in (an angle met later is added at the end,
        # NaN where a row lacks it), so every chunk of the entity has the same columns
        changed: set[str] = set()
        for r in rows:
            for key in r.angles:
                joint = key.partition(".")[0]
                keys = body.joint_keys.setdefault(joint, [])
                if key not in keys:
                    keys.append(key)
                    changed.add(joint)
        for joint, keys in body.joint_keys.items():
            path = lay.joint_angle(joint, subject)
            if joint in changed:
                labels = [f"{joint} {k.partition('.')[2] or k}" for k in keys]
                self.rec.log(path, rr.SeriesLines(names=labels, colors=[PALETTE[i % len(PALETTE)] for i in range(len(keys))]),
                             static=True)
            has = [i for i, r in enumerate(rows) if any(k in r.angles for k in keys)]  # rows with this joint
            if not has:
                continue
            vals = np.array([[float(rows[i].angles.get(k, np.nan)) for k in keys] for i in has], dtype=float)
            self.cols.scalars(path, tns[has] if len(has) < n else times, vals[:, 0] if len(keys) == 1 else vals)


def neutral_frame(q_neutral: np.ndarray, forward: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(a, b)`` with ``a * q_segment * b`` the rotation of a segment away from its neutral orientation
    ``q_neutral`` (segment to ENU, (4,)), expressed in the frame of a body facing ``forward`` (x the way
    it faces, y its left, z up): ``h^-1 * (q_segment * q_neutral^-1) * h`` with ``h`` the body's heading."""
    from hmcs_daemon.body.skeleton import forward_vector

    f = forward_vector(forward)
    h = Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.atan2(f[1], f[0]))
    return Q.conjugate(h), Q.multiply(Q.conjugate(np.asarray(q_neutral, dtype=float)), h)


def changes_only(vals: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
    """Indexes of the rows of ``vals`` (N,) or (N, k) to keep so that a line through the kept points is
    the same line as through all of them, for series that hold still: a row equal to both neighbours
    (NaN equal to NaN) lies on a flat stretch and is left out; the first and the last row are kept, and
    the first only when it differs from ``prev`` (the last row kept before, or ``None``).
    """
    n = len(vals)
    if n == 0:
        return np.zeros(0, dtype=np.intp)
    v = vals.reshape(n, -1)
    if prev is not None:
        v = np.concatenate((np.asarray(prev, dtype=v.dtype).reshape(1, -1), v))
    same = v[1:] == v[:-1]
    nan = np.isnan(v)
    if nan.any():
        same |= nan[1:] & nan[:-1]
    same = same.all(axis=1)  # same[j]: row j + 1 of v equals row j
    keep = np.ones(n, dtype=bool)
    if prev is not None:  # same[i]: row i of vals equals the one before it (prev for the first)
        keep[:-1] = ~(same[:-1] & same[1:])
    elif n > 2:  # same[i]: row i + 1 equals row i; the first row has none before it
        keep[1:-1] = ~(same[:-1] & same[1:])
    return np.flatnonzero(keep)


_BLOCK_CLASSES: dict[type, bool] = {}


def is_block_class(cls: type) -> bool:
    """True for a block of one node's rows (``hmcs_daemon.sinks.block.NodeBlock``: ``samples``, arrays of
    the orientations and states, ``counters_at(i)``, ``rows()``), False for a row."""
    known = _BLOCK_CLASSES.get(cls)
    if known is None:
        known = _BLOCK_CLASSES[cls] = hasattr(cls, "counters_at") and hasattr(cls, "rows")
    return known


def rows_in(item: Any) -> int:
    """Rows an item handed to an output stands for: a block's rows, else 1."""
    return len(item) if is_block_class(type(item)) else 1


def _device_times(rows: Sequence[NodeOutput]) -> np.ndarray:
    """The rows' device times (N,) s."""
    return np.fromiter([o.sample.t_dev for o in rows], dtype=float, count=len(rows))


def _columns(parts: list, dtype: Any = float) -> np.ndarray:
    """Blocks' columns (arrays of the same width) one after the other, as ``dtype`` (a copy unless one)."""
    if len(parts) == 1:
        return np.asarray(parts[0], dtype=dtype)
    return np.concatenate(parts).astype(dtype, copy=False)


def _joined(arrays: list[np.ndarray]) -> np.ndarray:
    """The arrays one after the other (the one array itself when there is one)."""
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def _stack(vectors: list, k: int) -> np.ndarray:
    """Rows of ``k`` numbers (arrays or sequences) as one float64 array (N, k)."""
    if vectors and type(vectors[0]) is np.ndarray:
        try:
            return np.concatenate(vectors).astype(float, copy=False).reshape(len(vectors), k)
        except ValueError:  # a row of another length or shape: the general path raises the clear error
            pass
    return np.array(vectors, dtype=float).reshape(len(vectors), k)


def _as_float(value: Any) -> float:
    """A scalar internal as float (NaN when missing or not a number)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


#: the types of most counters, for which :func:`_numeric_kind` is 1 (checked first: no call)
_PLAIN_NUMBERS = frozenset({int, float, bool})


def _numeric_kind(value: Any) -> int:
    """1 for a real scalar (bool included), 3 for a 3-vector, 0 for anything else."""
    if isinstance(value, (bool, int, float, np.bool_, np.integer, np.floating)):
        return 1
    if isinstance(value, (list, tuple, np.ndarray)):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            return 0
        if arr.size == 1:
            return 1
        if arr.size == 3:
            return 3
    return 0
