#!/usr/bin/env python3
"""Accuracy of filters started in the middle of a motion: a node that connects, or reconnects, while
worn and moving.

The daemon starts a node's filter afresh at its first sample and again after a link drop
(``NodePipeline.reset``: a device-time gap over ``gap_reset_s`` or an arrival silence over
``SILENCE_RESET_S``); the filter's ``reset()`` forgets everything, so on a node worn and moving its
first sample is taken in motion and no rest has measured the gyroscope's bias (``hmcs fuse`` keeps
the filter across a gap, its step clamped to ``max_dt``, so it meets this only where a recording
starts in motion). This tool makes that case from recordings that move: each is cut at a start time inside its motion and
every filter runs from the cut, as a fresh filter (what ``reset()`` gives), scored over the samples
from ``--window`` seconds after the cut (the scenarios' convergence window; BROAD: its ``movement``
samples from then on). Rows: the AHF with its defaults, ``AHF*`` with ``--ahf`` parameters, GDA, and
VQF when installed.

Example: ``python3 tools/bench_midstart.py --ahf bias_motion_mean=false -o out/midstart``. Writes
``midstart.md`` to the output folder and prints it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hmcs_daemon.simulator import accuracy as acc  # noqa: E402
from hmcs_daemon.simulator import tuning  # noqa: E402
from hmcs_daemon.simulator.scenarios import simulate  # noqa: E402

#: scenario -> start times (s) inside its motion (every scenario moves from its 10 s rest on)
SCENARIO_CUTS = {
    "arm_swing": (15.0, 30.0),
    "running": (30.0, 60.0),
    "running_pocket": (30.0, 60.0),
    "gyro_bias_moving": (30.0, 60.0),
    "magnetic_motion": (30.0,),
}
#: BROAD trial -> start times (s) inside its movement phase (06: 37.6-160.2 s)
BROAD_CUTS = {"06_undisturbed_fast_rotation_A": (60.0, 100.0)}


def _cut(rec: tuning.Recording, at: int, score_from: int) -> tuning.Recording:
    """``rec`` from sample ``at`` on, counting the samples of its mask from ``score_from`` on."""
    mask = rec.mask.copy()
    mask[:score_from] = False
    return tuning.Recording(rec.gyr[at:], rec.acc[at:], rec.mag[at:], rec.rate, rec.q_ref[at:], mask[at:],
                            rec.limits)


def scenario_sets(seeds: list[int], window: float) -> list[acc.DataSet]:
    """One data set per scenario node and start time, one recording per seed."""
    out: dict[str, acc.DataSet] = {}
    for name, cuts in SCENARIO_CUTS.items():
        for seed in seeds:
            res = simulate(name, seed=seed)
            for node, tr in res.nodes.items():
                rec = tuning.Recording(tr.gyr, tr.acc, tr.mag, tr.rate, tr.q, np.ones(tr.t.shape, bool))
                for c in cuts:
                    at = int(np.searchsorted(tr.t, c))
                    key = f"{name}{'' if len(res.nodes) == 1 else '/' + node} from {c:g} s"
                    ds = out.setdefault(key, acc.DataSet(key, name, [], []))
                    ds.recordings.append(_cut(rec, at, int(np.searchsorted(tr.t, c + window))))
                    ds.seeds.append(seed)
    return list(out.values())


def broad_sets(broad_dir: Path, window: float) -> list[acc.DataSet]:
    """The BROAD trials of :data:`BROAD_CUTS` found in ``broad_dir``, cut at each start time."""
    out = []
    for ds in acc.broad_datasets(broad_dir):
        for c in BROAD_CUTS.get(ds.name, ()):
            rec = ds.recordings[0]
            at = int(round(c * rec.rate))
            out.append(acc.DataSet(f"BROAD {ds.name[:2]} from {c:g} s", ds.group,
                                   [_cut(rec, at, int(round((c + window) * rec.rate)))], []))
    return out


def table(runs: list[acc.Run], names: list[str], rows: list[str]) -> str:
    """Total-error RMSE (heading RMSE), deg, per data set (rows) and filter (columns), pooled over seeds."""
    by = {(r.estimator, r.dataset): r for r in runs}
    lines = ["| start | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for d in rows:
        cells = []
        for n in names:
            r = by.get((n, d))
            cells.append("-" if r is None or r.summary is None
                         else f"{r.summary.total_rmse:.2f} ({r.summary.heading_rmse:.2f})")
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_midstart", description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--out", type=Path, default=Path("out/midstart"), help="output folder")
    p.add_argument("--seed", type=int, default=acc.REPORT_SEED, help="first seed (default %(default)s)")
    p.add_argument("--seeds", type=int, default=acc.REPORT_SEEDS, help="number of seeds (default %(default)s)")
    p.add_argument("--window", type=float, default=10.0, help="seconds after the start before errors count")
    p.add_argument("--broad", type=Path, default=Path(__file__).resolve().parents[2] / "shared/datasets/broad",
                   help="folder of BROAD .npz trials (skipped when absent)")
    p.add_argument("--ahf", action="append", default=[], metavar="KEY=VALUE",
                   help="add a row AHF* with these AHF parameters (repeatable)")
    args = p.parse_args(argv)
    if not args.window >= 0 or args.seeds < 1:
        p.error("--window must be >= 0 and --seeds >= 1")
    t0 = time.process_time()
    ests = [acc.hmcs_estimator("ahf", label="AHF")]
    if args.ahf:
        ests.append(acc.hmcs_estimator("ahf", acc.parse_params(args.ahf), label="AHF*"))
    ests += [acc.hmcs_estimator("gda", label="GDA"), acc.vqf_estimator()]
    sets = scenario_sets(list(range(args.seed, args.seed + args.seeds)), args.window)
    if args.broad.is_dir():
        sets += broad_sets(args.broad, args.window)
    else:
        print(f"bench_midstart: no BROAD trials in {args.broad}; scenarios only", file=sys.stderr)
    runs = acc.evaluate_datasets([e for e in ests if e.run is not None], sets, label="mid-start ")
    names = [e.name for e in ests if e.run is not None]
    missing = [f"{e.name}: {e.missing}" for e in ests if e.run is None]
    note = "; ".join(f"{e.name}: {e.note}" for e in ests if e.run is not None and e.note)
    md = (f"# Filters started in motion\n\nTotal-error RMSE (heading RMSE in brackets), deg, seeds {args.seed}-{args.seed + args.seeds - 1} "
          f"pooled, errors from {args.window:g} s after the start; every filter fresh at the start.\n\n"
          + table(runs, names, [d.name for d in sets]) + "\n\n"
          + (f"Rows: {note}.\n" if note else "") + (f"Missing: {'; '.join(missing)}.\n" if missing else "")
          + f"CPU time {time.process_time() - t0:.0f} s.\n")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "midstart.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
