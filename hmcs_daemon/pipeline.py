"""The per-node pipeline: decoded samples in, fused :class:`NodeOutput` objects out.

One :class:`NodePipeline` per node. It takes the time step from the device timestamps (never from
arrival times: Bluetooth delivers in bursts), handles sequence gaps, maps device time to host time
(:mod:`hmcs_daemon.clock`), applies the node's sensor calibration and sensor-to-segment alignment, and
runs the orientation filter. No threads, no I/O: the supervisor calls :meth:`NodePipeline.process`
from the node's worker thread, and replay and tests call it directly.

Time steps and gaps:

- ``dt = t_dev - t_dev_previous``: across a sequence gap this is the true elapsed device time, so the
  gyroscope integration stays right when frames were lost.
- A sample whose device time does not advance (duplicate, or out of order) is dropped and counted
  (``stale``; it was received, so it is not also counted ``lost``).
- A sample of a format without a device clock (flag :data:`drivers.sample.HOST_TIME`) gets its
  ``t_dev`` from the node's :class:`hmcs_daemon.clock.ArrivalClock` (one real sample period per
  sample, the period estimated from the arrivals; a skipped sequence number is a lost sample whose
  period passes too), so the samples of a burst, which share one arrival time, are all fused.
- A gap longer than ``gap_reset_s``, a device clock that steps backwards, or a long silence in arrival
  time re-initialises the filter and the clock mapping; the next output carries ``reinit = 1`` in
  its counters so sinks can mark the break. With ``warm_reset`` the filter restarts warm after a gap
  or a silence (the link dropped, the chip stayed powered), keeping the gyroscope bias it learned of
  the chip (``filter.reset(keep_bias=True, gap=...)``); after a clock step back (the node restarted)
  always cold. These decisions depend only on the samples, so a replay
  of a recording reproduces them exactly.
"""

from __future__ import annotations

import logging
import math
import threading
from math import isfinite
from collections import deque
from typing import Callable

import numpy as np

from drivers.formats.frames import FrameRows
from drivers.sample import HOST_TIME, Sample
from hmcs_daemon.clock import ArrivalClock, ClockMapper
from hmcs_daemon.fusion.base import OrientationFilter
from hmcs_daemon.fusion.snapshot import StateInternals
from hmcs_daemon.sinks.base import NodeOutput, Sink
from hmcs_daemon.sinks.block import NodeBlock

try:  # the common case of _process_frames, compiled (setup.py builds it; optional)
    from hmcs_daemon import _pass_accel as _frames_compiled
except ImportError:  # not built: the Python loop does every frame
    _frames_compiled = None

log = logging.getLogger(__name__)

#: sensor calibration: a calibrated copy of a sample (SI units in and out)
Corrector = Callable[[Sample], Sample]
#: sensor-to-segment alignment: segment orientation (4,) from the sensor orientation (4,)
Aligner = Callable[[np.ndarray], np.ndarray]

SEQ_MODULUS = 1 << 16
#: default arrival silence that starts a node over: longer than the 1 s bursts a Bluetooth link holds
#: back, and as long as the supervisor's default watchdog, so a reconnect always exceeds it
SILENCE_RESET_S = 3.0


class NodePipeline:
    """Calibration, alignment and fusion of one node.

    :param name: the node's configured name.
    :param filt: the node's orientation filter (its own instance).
    :param segment: body segment the node drives, or ``""``.
    :param corrector: sensor calibration applied to every sample before the filter, or ``None``.
    :param aligner: maps the filter's sensor orientation to the segment orientation, or ``None``.
    :param gap_reset_s: device-time gap (seconds) beyond which the filter is re-initialised.
    :param silence_reset_s: arrival-time silence (seconds) beyond which the node starts over, filter
        and clock mapping (a link that came back has new delays); default the larger of ``gap_reset_s``
        and :data:`SILENCE_RESET_S` (a 1 s Bluetooth burst is no silence). A reconnect
        after the watchdog always exceeds it, so the reset follows from the data and a replay, which
        has no reconnects, resets at the same sample.
    :param clock: the device-to-host clock mapper (a fresh :class:`ClockMapper` by default).
    :param arrival_clock: the device clock of samples flagged ``HOST_TIME`` (a fresh
        :class:`ArrivalClock` at the filter's sample rate by default).
    :param bias_tracker: a :class:`hmcs_daemon.calibration.gyro_bias.RestBiasTracker` fed every
        calibrated sample; its bias (found at start-up while still, tracked at rest) is subtracted from
        the rate before the filter. ``None``: no tracking.
    :param startup_aligner: finds the sensor-to-segment alignment from a pose held at start-up and then
        becomes the aligner; until then outputs carry ``aligned = 0`` in their counters.
    :param warm_reset: after a device-time gap or an arrival silence (the link dropped, the chip stayed
        powered) restart the filter warm, ``filter.reset(keep_bias=True, gap=...)``: the gyroscope bias
        it learned of the chip is kept, trusted less by the time without data. A clock that steps
        back (the node restarted) restarts it cold either way. Default False: every reset is cold
        (docs/ahf.md, Known limits: better on the simulated reconnects, worse on the real ones).
    """

    def __init__(self, name: str, filt: OrientationFilter, *, segment: str = "",
                 corrector: Corrector | None = None, aligner: Aligner | None = None,
                 gap_reset_s: float = 1.0, silence_reset_s: float | None = None,
                 clock: ClockMapper | None = None, startup_aligner: "StartupAligner | None" = None,
                 bias_tracker=None, arrival_clock: ArrivalClock | None = None, warm_reset: bool = False) -> None:
        if not (gap_reset_s > 0):
            raise ValueError(f"gap_reset_s must be a positive number of seconds, got {gap_reset_s!r}")
        self.name = name
        self.segment = segment
        self.filter = filt
        self.corrector = corrector
        self.aligner = aligner
        self.gap_reset_s = float(gap_reset_s)
        self.warm_reset = bool(warm_reset)
        self.silence_reset_s = float(max(gap_reset_s, SILENCE_RESET_S) if silence_reset_s is None else silence_reset_s)
        self.clock = clock if clock is not None else ClockMapper()
        self.arrival_clock = arrival_clock if arrival_clock is not None else ArrivalClock(
            getattr(filt, "sample_rate", 100.0))
        self._arrival_seq: int | None = None
        self.startup_aligner = startup_aligner
        self.bias_tracker = bias_tracker
        self.counters: dict[str, int] = {
            "samples": 0,  # samples offered
            "outputs": 0,  # fused outputs produced
            "seq_gaps": 0,  # forward jumps of the sequence counter
            "lost": 0,  # frames missing according to those jumps
            "stale": 0,  # samples dropped because device time did not advance
            "reinits": 0,  # filter re-initialisations (long gap, clock step, silence)
        }
        self._prev_t_dev = math.nan
        self._prev_t_host = math.nan
        self._prev_seq: int | None = None
        self._pending_reinit = False
        self._kind: tuple | bool | None = None  # (internals kind, state width), False, or None: not yet known
        #: the compiled twin of the common case of the columnar path (``hmcs_daemon._pass_accel``: its
        #: ``chunk`` and ``frames``); ``None``: the Python loop takes every frame (the tests compare the two)
        self.frames_compiled = _frames_compiled

    def reset(self, keep_bias: bool = False, gap: float = math.inf) -> None:
        """Start over: filter, clock mapping and time bookkeeping (counters are kept).

        ``keep_bias=True``: the filter starts warm (:meth:`OrientationFilter.reset`), keeping what it
        learned of the chip's gyroscope bias, trusted less by the ``gap`` seconds without data."""
        self.filter.reset(keep_bias, gap)
        self.clock.reset()
        self._prev_t_dev = math.nan
        self._prev_t_host = math.nan
        self._prev_seq = None

    def process(self, sample: Sample) -> NodeOutput | None:
        """Fuse one sample; returns its output, or ``None`` when the sample was dropped as stale."""
        outs: list[NodeOutput] = []
        self.process_batch((sample,), outs)
        return outs[0] if outs else None

    def process_batch(self, samples, outs: list, link_counters: dict | None = None,
                      on_error: Callable[[Sample], None] | None = None) -> None:
        """Fuse ``samples`` in order, appending their outputs to ``outs`` (stale samples give none): the
        same as :meth:`process` on each, in one loop (what :meth:`process_block` gives as rows).

        :param link_counters: entries added to every output's counters after the pipeline's own (the
            link's health, as the supervisor reports it).
        :param on_error: called (inside the ``except`` block) with a sample whose processing raised,
            and the next sample is processed; ``None``: the exception propagates.
        """
        self._process_rows(samples, outs, link_counters, on_error)

    def process_block(self, samples, link_counters: dict | None = None,
                      on_error: Callable[[Sample], None] | None = None, rows: bool = False) -> NodeBlock | None:
        """Fuse ``samples`` in order (the daemon calls it once per node and read pass); returns their
        outputs as one :class:`~hmcs_daemon.sinks.block.NodeBlock` (``None``: every sample was stale or
        failed), whose rows are what :meth:`process` gives for each sample, value for value.

        The time steps, sequence numbers, clock mapping, calibration and bias tracking go sample by
        sample; the filter then runs over the samples in one call (``update_rows``, where the filter
        has it and its internal values are a state vector; split where the filter is re-initialised),
        and the rows' objects are made only when an output asks for them. A node still finding its
        start-up alignment, or a filter without ``update_rows``, goes row by row.

        :param link_counters: as :meth:`process_batch`. :param on_error: as :meth:`process_batch`.
        :param rows: an output will read the rows: samples go row by row (the rows are then made at once,
            cheaper than a block's columns and rows both; the block wraps them).
        """
        if self._kind is None:
            snap = self.filter.internals_snapshot()
            self._kind = (type(snap), len(snap.state)) if isinstance(snap, StateInternals) else False
        if type(samples) is FrameRows:
            arrays_fn = getattr(self.filter, "update_rows_arrays", None)
            if (arrays_fn is not None and self._kind and self.corrector is None and self.bias_tracker is None
                    and (self.aligner is not None or self.startup_aligner is None)):
                mod, clock = self.frames_compiled, self.clock
                if (mod is not None and self.aligner is None and type(clock) is ClockMapper
                        and type(samples.t_dev) is list and type(samples.t_host) is float):
                    # the whole chunk, filter and block included, in one compiled call when every frame is
                    # the common case (_process_frames' steps); else _process_frames goes on from where it stopped
                    kind, width = self._kind
                    got = mod.chunk(self, clock, samples, arrays_fn, width, kind, tuple(self.counters),
                                    link_counters, np.empty, NodeBlock)
                    if type(got) is NodeBlock:
                        return got
                    return self._process_frames(samples, arrays_fn, link_counters, on_error, got)
                return self._process_frames(samples, arrays_fn, link_counters, on_error)
            samples = samples.samples()
        rows_fn = getattr(self.filter, "update_rows", None)
        if rows or rows_fn is None or not self._kind or (self.startup_aligner is not None and self.aligner is None):
            outs: list[NodeOutput] = []
            self._process_rows(samples, outs, link_counters, on_error)
            return NodeBlock.from_rows(outs) if outs else None
        kind, width = self._kind
        c = self.counters
        keys = tuple(c)
        values = c.values
        advance = self._advance
        corrector = self.corrector
        bt = self.bias_tracker
        gap_reset_s, silence_reset_s = self.gap_reset_s, self.silence_reset_s
        kept: list[Sample] = []  # calibrated samples, one per row
        t_mapped: list[float] = []
        t_arrival: list[float] = []
        counters: list[tuple] = []
        reinit: list[int] = []
        bias_valid: list[int] | None = None if bt is None else []
        dts: list[float | None] = []
        runs: list[tuple[np.ndarray, np.ndarray]] = []  # (q, states) of the rows through the filter
        done = 0  # rows through the filter
        for sample in samples:
            try:
                c["samples"] += 1
                if sample.flags & HOST_TIME:
                    self._time_from_arrivals(sample)
                prev = self._prev_t_dev
                if prev != prev:  # NaN: the first sample after a (re)start
                    dt = None
                else:
                    dt = sample.t_dev - prev
                    gap = sample.t_host - self._prev_t_host
                    if not (0.0 < dt <= gap_reset_s) or gap > silence_reset_s:
                        if len(kept) > done:  # the filter may start over: the rows before go through it first
                            runs.append(self._run_filter(rows_fn, kept[done:], dts[done:], width))
                            done = len(kept)
                        dt = self._time_step(sample)  # stale, a long gap, a step back or a silence
                        if dt is not None and dt <= 0.0:
                            c["stale"] += 1
                            self._count_seq(sample.seq)  # received: not lost
                            continue
                tm = advance(sample.seq, sample.t_dev, sample.t_host)
                s = sample if corrector is None and bt is None else self._calibrated(sample)
                c["outputs"] += 1
                if self._pending_reinit:
                    reinit.append(len(kept))
                    self._pending_reinit = False
                counters.append(tuple(values()))
                if bt is not None:
                    bias_valid.append(int(bt.valid))
                kept.append(s)
                t_mapped.append(tm)
                t_arrival.append(sample.t_host)
                dts.append(dt)
            except Exception:
                if on_error is None:
                    raise
                on_error(sample)
        if len(kept) > done:
            runs.append(self._run_filter(rows_fn, kept[done:], dts[done:], width))
        if not kept:
            return None
        if len(runs) == 1:
            q, states = runs[0]
        else:
            q = np.concatenate([r[0] for r in runs])
            states = np.concatenate([r[1] for r in runs])
        aligner = self.aligner
        q_segment = q if aligner is None else np.array([np.asarray(aligner(x), dtype=float) for x in q])
        return NodeBlock(self.name, self.segment, kept, t_mapped, t_arrival, q, q_segment, states=states,
                         internals_kind=kind, counter_keys=keys, counters=counters, reinit=reinit,
                         bias_valid=bias_valid, link=link_counters)

    def _process_frames(self, fr: FrameRows, arrays_fn, link_counters: dict | None,
                        on_error: Callable[[Sample], None] | None, taken: tuple | None = None) -> NodeBlock | None:
        """:meth:`process_block` of decoded frames held as columns (no calibration, no bias tracking:
        the frames are the filter's input as they are), without a :class:`Sample` per frame unless an
        output asks for the rows. The frames of a node-frame decoder carry device times (their flags
        are the frame's byte, never :data:`HOST_TIME`).

        The compiled loop (:attr:`frames_compiled`) takes the frames of the common case (exactly the
        Python loop's steps for them) and stops at the first it does not handle; :meth:`_frames_loop`
        takes that one and goes on. A chunk the compiled loop takes whole (the usual one) goes through
        the filter in one call here (or, without an aligner, in the compiled ``chunk`` that
        :meth:`process_block` calls; ``taken``: what it did when it stopped short, ``(next, idx,
        t_mapped, counters, dts)``)."""
        kind, width = self._kind
        keys = tuple(self.counters)
        t_devs, seqs = fr.t_dev, fr.seq
        n = fr.n
        idx: list[int] = []  # the frames that become rows
        t_mapped: list[float] = []
        counters: list[tuple] = []
        dts: list[float | None] = []
        clock = self.clock
        mod = self.frames_compiled
        fast = None
        nxt = 0
        if taken is not None:  # the compiled chunk stopped at frame `next`
            fast = mod.frames
            nxt, idx, t_mapped, counters, dts = taken
        elif mod is not None and type(clock) is ClockMapper and type(t_devs) is list and type(fr.t_host) is float:
            fast = mod.frames
            nxt = fast(self, clock, t_devs, seqs, fr.t_host, 0, idx, t_mapped, counters, dts)
        if nxt >= n and n:  # every frame of the common case: one filter call over them all
            states = np.empty((n, width))
            # no separate orientation array: it is the states' first four columns (update_rows_arrays' out=None)
            arrays_fn(fr.gyr, fr.acc, fr.mag, fr.has_mag, dts, None, states)
            q = states[:, :4]
            reinit = []
        else:
            got = self._frames_loop(fr, arrays_fn, on_error, fast, nxt, width, idx, t_mapped, counters, dts)
            if got is None:
                return None
            q, states, reinit = got
        aligner = self.aligner
        q_segment = q if aligner is None else np.array([np.asarray(aligner(x), dtype=float) for x in q])
        return NodeBlock(self.name, self.segment, None, t_mapped, [fr.t_host] * len(idx), q, q_segment, states, kind,
                         None, keys, counters, reinit, 1, None, link_counters, fr,
                         None if len(idx) == n else idx)

    def _frames_loop(self, fr: FrameRows, arrays_fn, on_error, fast, start: int, width: int, idx: list,
                     t_mapped: list, counters: list, dts: list):
        """The per-frame loop of :meth:`_process_frames` from frame ``start`` on (the frames before it
        were taken by the compiled loop ``fast``, which is asked again after each frame this loop takes;
        ``None``: this loop takes every frame). Returns ``(q, states, reinit)`` of every row, or ``None``
        when no frame became a row."""
        c = self.counters
        values = c.values
        advance = self._advance
        gap_reset_s, silence_reset_s = self.gap_reset_s, self.silence_reset_s
        t_host = fr.t_host
        seqs = fr.seq
        t_devs = fr.t_dev
        n = fr.n
        reinit: list[int] = []
        runs: list[tuple[np.ndarray, np.ndarray]] = []
        done = 0
        clock = self.clock
        nxt = start
        for i in range(start, n):
            if i < nxt:
                continue
            if fast is not None and i > start:
                nxt = fast(self, clock, t_devs, seqs, t_host, i, idx, t_mapped, counters, dts)
                if nxt >= n:
                    break
                if nxt > i:
                    continue
            t_dev = t_devs[i]
            try:
                c["samples"] += 1
                prev = self._prev_t_dev
                if prev != prev:  # NaN: the first sample after a (re)start
                    dt = None
                else:
                    dt = t_dev - prev
                    gap = t_host - self._prev_t_host
                    if not (0.0 < dt <= gap_reset_s) or gap > silence_reset_s:
                        if len(idx) > done:  # the filter may start over: the rows before go through it first
                            runs.append(self._run_filter_arrays(arrays_fn, fr, idx[done:], dts[done:], width))
                            done = len(idx)
                        dt = self._time_step_of(t_dev, t_host, fr.flags[i])
                        if dt is not None and dt <= 0.0:
                            c["stale"] += 1
                            self._count_seq(seqs[i])  # received: not lost
                            continue
                tm = advance(seqs[i], t_dev, t_host)
                c["outputs"] += 1
                if self._pending_reinit:
                    reinit.append(len(idx))
                    self._pending_reinit = False
                counters.append(tuple(values()))
                idx.append(i)
                t_mapped.append(tm)
                dts.append(dt)
            except Exception:
                if on_error is None:
                    raise
                on_error(fr.samples()[i])
        if len(idx) > done:
            runs.append(self._run_filter_arrays(arrays_fn, fr, idx[done:], dts[done:], width))
        if not idx:
            return None
        if len(runs) == 1:
            q, states = runs[0]
        else:
            q = np.concatenate([r[0] for r in runs])
            states = np.concatenate([r[1] for r in runs])
        return q, states, reinit

    @staticmethod
    def _run_filter_arrays(arrays_fn, fr: FrameRows, idx: list[int], dts: list, width: int):
        """The filter over frames ``idx`` of ``fr``; returns ``(q (n, 4), states (n, width))``."""
        n = len(idx)
        states = np.empty((n, width))
        a = idx[0]
        # no separate orientation array: it is the states' first four columns (update_rows_arrays' out=None)
        if idx[-1] - a + 1 == n:  # consecutive frames (the common case: all of them)
            if n == len(fr):
                arrays_fn(fr.gyr, fr.acc, fr.mag, fr.has_mag, dts, None, states)
            else:
                b = a + n
                arrays_fn(fr.gyr[a:b], fr.acc[a:b], fr.mag[a:b], fr.has_mag[a:b], dts, None, states)
        else:
            has = fr.has_mag
            arrays_fn(fr.gyr[idx], fr.acc[idx], fr.mag[idx], bytes(has[i] for i in idx), dts, None, states)
        return states[:, :4], states

    def _run_filter(self, rows_fn, kept: list, dts: list, width: int):
        """The filter over the rows ``kept`` and their time steps (``None``: none); returns
        ``(q (n, 4), states (n, width))``."""
        n = len(kept)
        q = np.empty((n, 4))
        states = np.empty((n, width))
        rows_fn([s.gyr for s in kept], [s.acc for s in kept], [s.mag for s in kept], dts, q, states)
        return q, states

    def _process_rows(self, samples, outs: list, link_counters: dict | None = None,
                      on_error: Callable[[Sample], None] | None = None) -> None:
        """:meth:`process_block` row by row, appending each row's :class:`NodeOutput` to ``outs``."""
        c = self.counters
        advance = self._advance
        corrector = self.corrector
        bt = self.bias_tracker
        filt = self.filter  # its update is looked up per sample: a filter may rebind it when reset
        sa = self.startup_aligner
        name, segment = self.name, self.segment
        gap_reset_s, silence_reset_s = self.gap_reset_s, self.silence_reset_s
        append = outs.append
        asarray = np.asarray
        for sample in samples:
            try:
                c["samples"] += 1
                if sample.flags & HOST_TIME:
                    self._time_from_arrivals(sample)
                # the time step (_time_step's common case written out: this runs for every sample)
                prev = self._prev_t_dev
                if prev != prev:  # NaN: the first sample after a (re)start
                    dt = None
                else:
                    dt = sample.t_dev - prev
                    gap = sample.t_host - self._prev_t_host
                    if not (0.0 < dt <= gap_reset_s) or gap > silence_reset_s:
                        dt = self._time_step(sample)  # stale, a long gap, a step back or a silence
                        if dt is not None and dt <= 0.0:
                            c["stale"] += 1
                            self._count_seq(sample.seq)  # received: not lost
                            continue
                t_mapped = advance(sample.seq, sample.t_dev, sample.t_host)
                s = sample if corrector is None and bt is None else self._calibrated(sample)
                # the device time expressed on the host clock, for sinks that align nodes in host time
                s.extra["t_host_mapped"] = t_mapped
                q_sensor = filt.update(s.gyr, s.acc, s.mag, dt)
                if sa is not None and self.aligner is None:
                    found = sa.feed(s.t_dev, q_sensor)
                    if found is not None:
                        self.aligner = found.apply
                aligner = self.aligner
                q_segment = asarray(aligner(q_sensor), dtype=float) if aligner is not None else None
                q_sensor = asarray(q_sensor, dtype=float)
                if q_segment is None:
                    q_segment = q_sensor
                c["outputs"] += 1
                counters = dict(c)
                counters["reinit"] = int(self._pending_reinit)
                counters["aligned"] = int(sa is None or aligner is not None)
                if bt is not None:
                    counters["bias_valid"] = int(bt.valid)
                if link_counters is not None:
                    counters.update(link_counters)
                self._pending_reinit = False
                # the Euler angles and the filter's internal values are built only when an output reads them
                append(NodeOutput(name, segment, s, q_sensor, q_segment, None, filt.internals_snapshot(), counters,
                                  sample.t_host))
            except Exception:
                if on_error is None:
                    raise
                on_error(sample)

    def _advance(self, seq: int, t_dev: float, t_host: float) -> float:
        """Take a sample as a row: count the numbers skipped before ``seq``, keep its device time and
        (when finite) its arrival time, both in seconds, as the previous ones; returns its device time
        mapped onto the host clock (s)."""
        prev_seq = self._prev_seq
        if prev_seq is not None and (seq - prev_seq) % SEQ_MODULUS > 1:
            self._count_seq(seq)
        self._prev_seq = seq
        self._prev_t_dev = t_dev
        if isfinite(t_host):
            self._prev_t_host = t_host
        return self.clock.update(t_dev, t_host)

    def _calibrated(self, sample: Sample) -> Sample:
        """``sample`` through the calibration and, with a bias tracker, with the gyroscope bias it
        tracks (rad/s) taken off."""
        s = self.corrector(sample) if self.corrector is not None else sample
        bt = self.bias_tracker
        if bt is not None:
            bias = bt.update(s.gyr, s.acc, s.mag)
            s = Sample(s.node_id, s.seq, s.t_dev, s.t_host, s.gyr - bias, s.acc, s.mag, s.temp, s.flags, s.extra)
        return s

    def _time_from_arrivals(self, sample: Sample) -> None:
        """Replace the arrival time in ``sample.t_dev`` with the node's arrival clock."""
        ac = self.arrival_clock
        prev = self._arrival_seq
        if prev is not None:
            step = (sample.seq - prev) % SEQ_MODULUS
            if 1 < step < SEQ_MODULUS // 2:  # numbers skipped by the decoder: lost samples
                ac.skip(step - 1)
        self._arrival_seq = sample.seq
        lost_before = ac.lost
        sample.t_dev = ac.next(sample.t_host)
        if ac.lost != lost_before:  # a long silence: samples lost unseen
            self.counters["lost"] += ac.lost - lost_before
            log.info("%s: %d samples lost in a silence of the link (clock model resynchronised)", self.name,
                     ac.lost - lost_before)

    def _time_step(self, sample: Sample) -> float | None:
        """dt for the filter (``None`` = first sample after a (re)start), or <= 0 for a stale sample."""
        return self._time_step_of(sample.t_dev, sample.t_host, sample.flags)

    def _time_step_of(self, t_dev: float, t_host: float, flags: int) -> float | None:
        """:meth:`_time_step` of a sample's device time, arrival time and flags."""
        prev = self._prev_t_dev
        if prev != prev:  # NaN: the first sample after a (re)start
            return None
        dt = t_dev - prev
        # a silence in arrivals: a link that came back (samples timed from their arrivals see it in
        # their own clock instead, whose model holds over bursts of up to a second); the previous
        # arrival is finite or NaN, so a finite difference means both times are finite
        gap = t_host - self._prev_t_host
        silent = gap > self.silence_reset_s and not flags & HOST_TIME and isfinite(gap)
        backwards = dt < -self.gap_reset_s  # the node restarted: its clock began again
        if dt > self.gap_reset_s or backwards or silent:
            # a gap or a silence: the same chip, powered all along, whose link dropped; with
            # warm_reset the filter keeps its bias, trusted less by the time without data (the
            # device clock's step; without it the silence). A clock that stepped back is a node
            # that restarted: a chip powered up again, started cold.
            if backwards or not self.warm_reset:
                self.reset()
            else:
                elapsed = dt if dt > 0.0 else gap
                self.reset(True, elapsed if isfinite(elapsed) else math.inf)
            self.counters["reinits"] += 1
            self._pending_reinit = True
            return None
        return dt

    def _count_seq(self, seq: int) -> None:
        if self._prev_seq is not None:
            step = (seq - self._prev_seq) % SEQ_MODULUS
            if step > 1:
                self.counters["seq_gaps"] += 1
                self.counters["lost"] += step - 1
        self._prev_seq = seq


def pipeline_from_config(node, cfg, alignment=None) -> NodePipeline:
    """The pipeline of configured node ``node`` (a :class:`hmcs_daemon.config.NodeConfig`) in ``cfg``.

    Creates the node's own filter, loads its calibration file (refused when it was made with other
    full-scale settings or for another node) and takes its sensor-to-segment alignment from
    ``alignment`` (node name -> :class:`hmcs_daemon.body.alignment.NodeAlignment`, as
    :func:`load_alignment_for` gives; optional), else from a start-up pose of the node's body.

    :raises hmcs_daemon.errors.CalibrationError: for an unusable calibration file.
    """
    from hmcs_daemon.config import node_filter_params
    from hmcs_daemon.fusion import base

    # the node's ranges give the filter its saturation limits
    filt = base.create(cfg.filter.name, sample_rate=cfg.filter.sample_rate, **node_filter_params(cfg, node))
    corrector = None
    if node.calibration is not None:
        from hmcs_daemon.calibration.apply import SensorCalibration
        from hmcs_daemon.calibration.files import FullScale, load_calibration

        fs = FullScale(node.ranges.gyro_dps, node.ranges.accel_g, node.ranges.mag_gain)
        cal = SensorCalibration.from_file(load_calibration(node.calibration, full_scale=fs, node=node.name))
        corrector = _corrector(cal)
    aligner = None
    startup = None
    body = cfg.body_of(node.name)
    if alignment is not None and node.name in alignment:
        aligner = alignment[node.name].apply
    elif body is not None and body.align_window_s is not None and node.segment:
        from hmcs_daemon.body.skeleton import load_body

        startup = StartupAligner(node.name, node.segment, load_body(body.model), body.align_window_s,
                                 pose=body.pose, forward=body.forward, subject_yaw_deg=body.subject_yaw_deg)
    tracker = None
    if node.track_gyro_bias:
        from hmcs_daemon.calibration.gyro_bias import RestBiasTracker

        tracker = RestBiasTracker(cfg.filter.sample_rate)
    d = cfg.daemon
    return NodePipeline(node.name, filt, segment=node.segment, corrector=corrector, aligner=aligner,
                        gap_reset_s=d.gap_reset_s, startup_aligner=startup, bias_tracker=tracker,
                        warm_reset=d.warm_reset)


def load_alignment_for(cfg) -> dict:
    """Every body's alignment file, loaded: node name -> ``NodeAlignment`` for the nodes of each body
    (a body's file is only asked for that body's nodes, so two subjects' files may name the same node
    names without mixing). Empty when no body names a file."""
    from hmcs_daemon.body.alignment import load_alignment

    out: dict = {}
    for body in cfg.bodies:
        if body.alignment is None:
            continue
        al = load_alignment(body.alignment)
        out.update({n: al.nodes[n] for n in body.nodes if n in al.nodes})
    return out


def _corrector(cal) -> Corrector:
    def correct(s: Sample) -> Sample:
        gyr, acc, mag = cal.apply(s.gyr, s.acc, s.mag)
        return Sample(s.node_id, s.seq, s.t_dev, s.t_host, gyr, acc, mag, s.temp, s.flags, s.extra)

    return correct


class StartupAligner:
    """Sensor-to-segment alignment from a pose the subject holds at start-up (as SlimeVR's reset).

    The node's orientations between ``window_s[0]`` and ``window_s[1]`` seconds of device time after its
    first sample are averaged and solved with :func:`hmcs_daemon.body.alignment.calibrate_pose` for this
    node alone, so every node decides from its own samples (a replay aligns at the same sample). If the
    node moved during the window, the next window of the same length is tried.

    :param node: node name. :param segment: its segment in ``skeleton``.
    :param skeleton: the body model (:class:`hmcs_daemon.body.skeleton.Skeleton`).
    :param window_s: ``(start, end)`` seconds.
    """

    def __init__(self, node: str, segment: str, skeleton, window_s: tuple[float, float], *,
                 pose: str = "npose", forward: str = "+x", subject_yaw_deg: float | None = None) -> None:
        start, end = window_s
        if not (0 <= start < end):
            raise ValueError(f"window_s must be (start, end) with 0 <= start < end, got {window_s!r}")
        self.node, self.segment, self.skeleton = node, segment, skeleton
        self.window_s = (float(start), float(end))
        self.pose, self.forward, self.subject_yaw_deg = pose, forward, subject_yaw_deg
        self._t0 = math.nan
        self._start, self._end = self.window_s
        self._qs: list[np.ndarray] = []
        self.attempts = 0
        self.alignment = None
        self.last_error = ""

    def feed(self, t_dev: float, q_sensor: np.ndarray):
        """Add one orientation; returns the node's ``NodeAlignment`` once solved, else ``None``."""
        if self.alignment is not None:
            return self.alignment
        if math.isnan(self._t0):
            self._t0 = t_dev
        t = t_dev - self._t0
        if t < self._start:
            return None
        if t <= self._end:
            self._qs.append(np.array(q_sensor, dtype=float))
            return None
        return self._solve(t)

    def _solve(self, t: float):
        from hmcs_daemon.body.alignment import calibrate_pose
        from hmcs_daemon.errors import CalibrationError

        self.attempts += 1
        qs, self._qs = self._qs, []
        heading = "shared" if self.subject_yaw_deg is not None else "per_node"
        try:
            al = calibrate_pose({self.node: np.array(qs)}, {self.node: self.segment}, self.skeleton,
                                pose=self.pose, forward=self.forward, heading=heading,
                                subject_yaw_deg=self.subject_yaw_deg)
        except (CalibrationError, ValueError) as err:
            self.last_error = str(err)
            length = self._end - self._start
            self._start, self._end = t, t + length
            log.warning("%s: start-up alignment failed (%s); trying again over the next %.1f s",
                        self.node, err, length)
            return None
        self.alignment = al.nodes[self.node]
        log.info("%s: aligned to segment %s from the %s held at start-up", self.node, self.segment, self.pose)
        return self.alignment


#: BodyTracker history in live runs, seconds: a Bluetooth link delivers in bursts of up to a second, so
#: a live segment may lag that much and must still be waited for and paired at the pace sample's time
LIVE_HISTORY_S = 2.0
#: BodyTracker history in replays: one node's outputs may run several seconds of device time ahead of
#: another's when a recording is replayed as fast as possible, and every pace sample is still paired
REPLAY_HISTORY_S = 30.0
#: the most any segment keeps while it waits for a lagging pace node, seconds
_MAX_HISTORY_S = 60.0


class BodyTracker(Sink):
    """Collects every node's segment orientation and hands the body's joint positions and joint angles
    to the sinks (``handle_skeleton``), at most every ``period_s`` seconds of the pace node's device time.

    Segments are paired by the moment they were measured, not by when their outputs arrived: one
    fusion worker serves many nodes, so when the pace node's sample is fused the other segments' latest
    outputs may be a few samples older or newer. Each segment keeps its last ``history_s`` seconds of
    ``(time, q_segment)``; the time is the sample's device time mapped to the host clock
    (``extra["t_host_mapped"]``, one time base for all nodes, whose own clocks differ), or the device
    time when no mapping is given. A skeleton is emitted for the latest pace-node sample that every
    live segment has reached, each other segment's orientation interpolated to that sample's time
    between its two nearest samples, and stamped with the pace sample's device time. A segment whose
    newest sample lags the pace node's by more than ``history_s`` (its node stopped) is not waited
    for: its latest orientation is used.

    :param skeleton: the body model. :param sinks: where the skeleton goes.
    :param pace_node: node whose samples trigger an update (default: the first node seen).
    :param forward: world axis the body faces (for segments without a node).
    :param history_s: seconds of samples kept per segment (how late a segment may be and still be
        paired, and how long the tracker waits for it). A replay as fast as possible runs nodes seconds
        of device time apart, so it uses :data:`REPLAY_HISTORY_S`.
    Every sink also gets the paired segment orientations themselves (``handle_body``); with
    ``period_s=0`` that is one frame per pace-node sample, as the exports write them.

    :param time_base: ``"mapped"`` (default) pairs on host-mapped device time, right when every node
        has its own clock; ``"device"`` pairs on the device time itself, for nodes that share one
        clock (several IMUs on one board, or simulated nodes, which tests run faster than real time
        where no host mapping can follow them).
    :param nodes: the nodes of this body (``BodyConfig.nodes``); outputs of other nodes are ignored, so
        one tracker per subject can see every output. ``None``: every node with a segment.
    :param subject: the subject's name, passed to ``handle_skeleton(..., subject=...)`` when not empty
        (several bodies); ``""`` keeps the one-body call.
    """

    def __init__(self, skeleton, sinks, pace_node: str | None = None, period_s: float = 1 / 30,
                 forward: str = "+x", history_s: float = LIVE_HISTORY_S, time_base: str = "mapped",
                 nodes=None, subject: str = "") -> None:
        if time_base not in ("mapped", "device"):
            raise ValueError(f"time_base must be 'mapped' or 'device', got {time_base!r}")
        if not period_s >= 0:
            raise ValueError(f"period_s must be >= 0, got {period_s!r}")
        if not (history_s > 0 and math.isfinite(history_s)):
            raise ValueError(f"history_s must be a positive number of seconds, got {history_s!r}")
        self.skeleton = skeleton
        self.sinks = list(sinks)
        self.pace_node = pace_node
        self.period_s = float(period_s)
        self.forward = forward
        self.history_s = float(history_s)
        self._mapped = time_base == "mapped"
        self.nodes = frozenset(nodes) if nodes is not None else None
        self.subject = subject
        # per segment: (pairing time s, device time s, q_segment (4,)), oldest first
        self._hist: dict[str, deque[tuple[float, float, np.ndarray]]] = {}
        self._pace_segment: str | None = None
        self._last = -math.inf
        self._lock = threading.Lock()
        self.updates = 0
        #: compute joint positions and angles for ``handle_skeleton``; off for trackers that only feed
        #: the exports' ``handle_body`` frames
        self.skeleton_sinks = True

    def bones(self) -> list[tuple[str, str]]:
        """Joint-name pairs of every bone, as :meth:`Skeleton.joint_positions` names the points."""
        out = []
        for s in self.skeleton.segments:
            if s.parent and s.offset is not None and np.linalg.norm(s.offset) > 0:
                out.append((s.parent, s.name))
            out.append((s.name, s.name + ".end"))
        return out

    def handle(self, out: NodeOutput) -> None:
        if not out.segment or not out.counters.get("aligned", 1):
            return
        if self.nodes is not None and out.node not in self.nodes:
            return
        s = out.sample
        key = s.extra.get("t_host_mapped", math.nan) if (self._mapped and s.extra) else math.nan
        if not math.isfinite(key):
            key = s.t_dev
        with self._lock:
            if self.pace_node is None:
                self.pace_node = out.node
            seg = out.segment
            pace = out.node == self.pace_node
            if pace:
                self._pace_segment = seg
            h = self._hist.get(seg)
            if h is None:
                h = self._hist[seg] = deque()
            elif h and key <= h[-1][0]:
                # time went back: the node started over (new clock mapping or a restarted device)
                h.clear()
                if pace:
                    self._last = -math.inf
            h.append((key, s.t_dev, out.q_segment))
            # keep what the pace node still needs: a segment running ahead of a lagging pace node must
            # not trim the samples that the pace node's coming samples pair with
            # (nor before the pace node's first sample, up to a bound on memory)
            ph = self._hist.get(self._pace_segment) if self._pace_segment is not None else None
            ref = key if pace else (min(key, ph[-1][0]) if ph else -math.inf)
            horizon = max(ref - self.history_s, key - _MAX_HISTORY_S)
            while h[0][0] < horizon:
                h.popleft()
            picked = self._pick()
        if picked is None:
            return
        t, qs = picked
        self.updates += 1
        if not self.skeleton_sinks:
            for sink in self.sinks:
                sink.handle_body(t, qs)
            return
        from hmcs_daemon.body.joints import body_angles

        joints = self.skeleton.joint_positions(qs, self.forward)
        angles = body_angles(self.skeleton, qs, self.forward)
        for sink in self.sinks:
            sink.handle_body(t, qs)
        if self.subject:
            for sink in self.sinks:
                sink.handle_skeleton(t, joints, angles, subject=self.subject)
        else:
            for sink in self.sinks:
                sink.handle_skeleton(t, joints, angles)

    def _pick(self) -> tuple[float, dict[str, np.ndarray]] | None:
        """The pace sample to emit now and every segment's orientation at its time, or ``None``.
        Called with the lock held; cheap when nothing is due (the common case)."""
        ph = self._hist.get(self._pace_segment) if self._pace_segment is not None else None
        # (``<=`` too: with period_s = 0 a pace sample is still emitted once)
        if not ph or ph[-1][1] - self._last < self.period_s or ph[-1][1] <= self._last:
            return None
        newest = ph[-1][0]
        stale = newest - self.history_s
        reached = newest
        for seg, h in self._hist.items():
            last = h[-1][0]
            if stale <= last < reached:
                reached = last
        # the newest pace sample every live segment has reached
        i = len(ph) - 1
        while i >= 0 and ph[i][0] > reached:
            i -= 1
        if i < 0:
            return None
        tk, t_dev, q_pace = ph[i]
        if t_dev - self._last < self.period_s or t_dev <= self._last:
            return None
        qs = {}
        for seg, h in self._hist.items():
            qs[seg] = q_pace if seg == self._pace_segment else _at(h, tk)
        self._last = t_dev
        return t_dev, qs


def _at(h: deque, t: float) -> np.ndarray:
    """Orientation of history ``h`` (pairing times ascending) at time ``t``: normalised linear
    interpolation between the two samples around ``t`` (slerp to well under 0.01 deg for samples a few
    degrees apart), or the nearest end sample outside the history."""
    j = len(h) - 1
    if h[j][0] <= t:
        return h[j][2]
    while j > 0 and h[j - 1][0] > t:
        j -= 1
    if j == 0:
        return h[0][2]
    t0, _, q0 = h[j - 1]
    t1, _, q1 = h[j]
    f = (t - t0) / (t1 - t0)
    if float(np.dot(q0, q1)) < 0.0:
        q1 = -q1
    q = q0 + f * (q1 - q0)
    return q / math.sqrt(float(np.dot(q, q)))
