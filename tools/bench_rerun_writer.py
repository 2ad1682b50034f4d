"""The Rerun file output's own CPU per row in a tight loop: no reading, no threads, no other load.

    python3 tools/bench_rerun_writer.py [--nodes 20] [--repeat 5] [--stub] [--blocks [--frames]]
                                        [--rows-per-block K] [--period S] [--save PATH]

Fuses 60 s of ``--nodes`` simulated nodes with the daemon's pipeline (as ``tools/bench_load.py`` names
and places them, six subjects), then hands the rows to an
:class:`~hmcs_daemon.sinks.rerun.entities.EntityWriter` as the file output does: in read passes of
``--rows-per-block`` rows of every node (5; the daemon's 5 ms passes at 17 nodes hand about 2.5), 10
passes' rows per call, every node written once per ``--period`` seconds of rows (10). Printed per
row (CPU time, ``time.thread_time`` of this thread, and of the whole process for Rerun's own threads):
``add`` (the rows taken and packed into arrays), ``write`` (chunks built and handed to Rerun), and the
process (add + write + Rerun's encoder and file threads). Each run's items are made before its clock
starts and dropped as they are handed over, so the writer frees what it packed, as in the daemon.
``--stub``: a recording stream that drops every call (our Python only); ``--blocks``: the rows handed as
one block per node and pass (the arrays the pipeline's blocks carry) instead of row objects;
``--frames`` with it: the pipeline's own blocks of decoded frames, whose columns are built when read.
The best of ``--repeat`` runs is printed too: on a shared machine the others measure the neighbours.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402


class _Stub:
    """A recording stream that takes every call and does nothing."""

    def log(self, *args, **kwargs) -> None:
        pass

    def send_columns(self, *args, **kwargs) -> None:
        pass


class RowsBlock:
    """The rows of one node and pass as the columns a pipeline block carries, built once (before the
    clock starts, as the pipeline would build them): the writer reads ``t_dev``, ``gyr``, ``acc``,
    ``mag`` (NaN rows where ``has_mag`` is False), ``temp``, the orientations, the filter's states
    (``states=True``) or its per-row mappings (``states=False``), each row's counters and the rows."""

    def __init__(self, rows: list, *, states: bool = True) -> None:
        samples = [r.sample for r in rows]
        self._rows = rows
        self.node, self.segment = rows[0].node, rows[0].segment
        self.t_dev = np.array([s.t_dev for s in samples])
        self.gyr = np.array([s.gyr for s in samples], dtype=float)
        self.acc = np.array([s.acc for s in samples], dtype=float)
        self.has_mag = np.array([s.mag is not None for s in samples])
        self.mag = np.array([s.mag if s.mag is not None else [np.nan] * 3 for s in samples], dtype=float)
        self.temp = np.array([s.temp for s in samples], dtype=float)
        self.t_arrival = [r.t_arrival for r in rows]
        self.q_sensor = np.array([r.q_sensor for r in rows], dtype=float)
        same = all(r.q_segment is r.q_sensor for r in rows)
        self.q_segment = self.q_sensor if same else np.array([r.q_segment for r in rows], dtype=float)
        self.internals_kind = type(rows[0].internals) if states else None
        self.states = np.array([r.internals.state for r in rows]) if states else None
        self.internals = None if states else [r.internals for r in rows]

    def __len__(self) -> int:
        return len(self._rows)

    def counters_at(self, i: int) -> dict:
        return self._rows[i].counters

    def internals_at(self, i: int):
        return self.internals_kind(self.states[i]) if self.states is not None else self.internals[i]

    def rows(self) -> list:
        return self._rows


def frames_block(rows: list):
    """The rows of one node and pass as the pipeline's ``NodeBlock`` of a read pass makes them: its
    samples the decoded frames of its chunk, whole (``frames``, a ``FrameRows``), its columns built when
    read (the block's counters are the rows')."""
    from drivers.formats.frames import FrameRows
    from hmcs_daemon.sinks.block import NodeBlock

    samples = [r.sample for r in rows]
    nan3 = [np.nan] * 3
    cols = (samples[0].node_id, bytes(s.node_id & 0xFF for s in samples), [s.seq for s in samples],
            [s.t_dev for s in samples], np.array([s.gyr for s in samples], dtype=float),
            np.array([s.acc for s in samples], dtype=float),
            np.array([s.mag if s.mag is not None else nan3 for s in samples], dtype=float),
            bytes(int(s.mag is not None) for s in samples), [s.temp for s in samples], [s.flags for s in samples])

    class Block(NodeBlock):
        __slots__ = ()

        def counters_at(self, i: int) -> dict:
            return rows[i].counters

    q_sensor = np.array([r.q_sensor for r in rows], dtype=float)
    same = all(r.q_segment is r.q_sensor for r in rows)
    return Block(rows[0].node, rows[0].segment, None, [np.nan] * len(rows), [r.t_arrival for r in rows], q_sensor,
                 q_sensor if same else np.array([r.q_segment for r in rows], dtype=float),
                 states=np.array([r.internals.state for r in rows]), internals_kind=type(rows[0].internals),
                 frames=FrameRows(cols, samples[0].t_host))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nodes", type=int, default=20, help="simulated nodes (default 20)")
    p.add_argument("--repeat", type=int, default=5, help="runs (default 5); the best is printed too")
    p.add_argument("--stub", action="store_true", help="a recording stream that drops every call")
    p.add_argument("--blocks", action="store_true", help="hand one block per node and pass instead of rows")
    p.add_argument("--frames", action="store_true",
                   help="with --blocks: the pipeline's blocks of decoded frames (columns built when read)")
    p.add_argument("--rows-per-block", type=int, default=5, metavar="K",
                   help="rows of a node in a read pass (one block with --blocks; default 5; the daemon's "
                        "passes at 17 nodes hand about 2.5)")
    p.add_argument("--period", type=float, default=10.0, metavar="S",
                   help="seconds of rows a node's writes hold (the file output's period; default 10)")
    p.add_argument("--save", metavar="PATH", help="keep the last run's .rrd here (default: a temporary file)")
    args = p.parse_args(argv)

    import rerun as rr

    from hmcs_daemon.sinks.rerun import EntityLayout
    from hmcs_daemon.sinks.rerun.entities import EntityWriter
    from hmcs_daemon.sinks.rerun.layout import APPLICATION_ID
    from tools.rerun_mem_probe import fused_rows

    data = fused_rows(args.nodes)
    names = list(data)
    subjects = {n: f"s{i % 6}" for i, n in enumerate(names)}
    n_rows = min(len(r) for r in data.values())
    period, per_pass = int(round(100 * args.period)), args.rows_per_block  # rows of a node in a period and in a pass

    def build_periods() -> list:
        """Each period's items in the order of the read passes (made anew for each run: the writer drops
        them as it packs them, and frees them as the daemon's file output does)."""
        periods = []
        for start in range(0, n_rows - period + 1, period):
            batch: list = []
            for k in range(start, start + period, per_pass):
                for n in names:
                    part = data[n][k:k + per_pass]
                    if args.blocks:
                        batch.append(frames_block(part) if args.frames else RowsBlock(part))
                    else:
                        batch.extend(part)
            periods.append(batch)
        return periods

    periods = build_periods()
    n_periods = len(periods)
    rows_per_run = n_periods * period * len(names)
    step = 10 * len(names) * (1 if args.blocks else per_pass)  # 10 passes' rows per call
    print(f"bench_rerun_writer: {len(names)} nodes x {n_periods * period / 100:g} s ({rows_per_run} rows), "
          f"{('frame blocks' if args.frames else 'blocks') if args.blocks else 'rows'}, {'stub stream' if args.stub else 'a FileSink'}; "
          f"load average {os.getloadavg()[0]:.2f}", flush=True)
    best = None
    tmp = tempfile.TemporaryDirectory(prefix="hmcs-bench-writer-")
    for r in range(args.repeat):
        if args.stub:
            rec = _Stub()
        else:
            rec = rr.RecordingStream(APPLICATION_ID)
            rec.set_log_time_enabled(False)
            path = args.save if args.save and r == args.repeat - 1 else os.path.join(tmp.name, f"w{r}.rrd")
            rec.set_sinks(rr.FileSink(str(path), write_footer=False))
        w = EntityWriter(rec, EntityLayout(subjects=subjects), nodes=names, diagnostics_every=2)
        if r:
            periods = build_periods()
        t_add = t_write = 0.0
        c0 = time.process_time()
        while periods:
            batch = periods.pop(0)  # the writer holds the last reference: it frees what it packed
            t = time.thread_time()
            for i in range(0, len(batch), step):
                w.add(batch[i:i + step])
            del batch
            t_add += time.thread_time() - t
            t = time.thread_time()
            for n in names:
                w.write_poses([n])
                w.write_series([n], bodies=False)
            t_write += time.thread_time() - t
        if not args.stub:
            rec.flush(timeout_sec=60)
            rec.disconnect()
        proc = time.process_time() - c0
        us = (t_add / rows_per_run * 1e6, t_write / rows_per_run * 1e6, proc / rows_per_run * 1e6)
        best = us if best is None or us[2] < best[2] else best
        print(f"  run {r + 1}: add {us[0]:.2f} us/row, write {us[1]:.2f} us/row, process {us[2]:.2f} us/row "
              f"({w.cols.chunks} chunks)", flush=True)
    print(f"  best: add {best[0]:.2f}, write {best[1]:.2f}, process {best[2]:.2f} us/row; "
          f"load average after {os.getloadavg()[0]:.2f}")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
