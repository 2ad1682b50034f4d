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

With ``--gap SECONDS`` the tool makes the reconnect instead, as the daemon's pipeline meets it: the
recording runs from its start (its rest included) to the cut, the samples of the next ``--gap``
seconds are lost (a link that dropped), and the rest of the recording starts over, scored from
``--window`` seconds after the gap. Rows: ``AHF warm`` (``reset(keep_bias=True, gap=...)``, what the
pipeline does), ``AHF cold`` (``reset()``: a fresh start, the rows above), GDA warm and VQF fresh.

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
#: --gap: the scenarios cut (at rest only in their first seconds, but gyro_bias_rest: at rest throughout)
GAP_CUTS = {
    "arm_swing": (15.0, 30.0),
    "running": (30.0, 60.0),
    "running_pocket": (30.0, 60.0),
    "gyro_bias_moving": (30.0, 60.0),
    "gyro_bias_rest": (30.0, 60.0),
}
#: BROAD trial -> start times (s) inside its movement phase (06: 37.6-160.2 s)
BROAD_CUTS = {"06_undisturbed_fast_rotation_A": (60.0, 100.0)}
#: --gap: every BROAD trial is also cut at these fractions of its movement phase
BROAD_GAP_FRACTIONS = (0.3, 0.6)


def _cut(rec: tuning.Recording, at: int, score_from: int) -> tuning.Recording:
    """``rec`` from sample ``at`` on, counting the samples of its mask from ``score_from`` on."""
    mask = rec.mask.copy()
    mask[:score_from] = False
    return tuning.Recording(rec.gyr[at:], rec.acc[at:], rec.mag[at:], rec.rate, rec.q_ref[at:], mask[at:],
                            rec.limits)


def _with_gap(rec: tuning.Recording, at: int, resume: int, score_from: int) -> tuning.Recording:
    """``rec`` with its samples ``at`` to ``resume`` lost, a row of NaN in their place (the mark of the
    gap for :func:`gap_run`), counting the samples of its mask from ``score_from`` on."""
    mask = rec.mask.copy()
    mask[:score_from] = False
    keep = np.r_[np.arange(at), at, np.arange(resume, rec.gyr.shape[0])]
    gyr, accel, mag, q = rec.gyr[keep].copy(), rec.acc[keep].copy(), rec.mag[keep].copy(), rec.q_ref[keep]
    gyr[at] = accel[at] = mag[at] = np.nan
    return tuning.Recording(gyr, accel, mag, rec.rate, q, mask[keep], rec.limits)


def gap_run(est: acc.Estimator, gap: float, warm: bool | None, filt: str = "", params: dict | None = None
            ) -> acc.Estimator:
    """``est`` on a recording of :func:`_with_gap`: ``warm`` None runs only the part after the gap
    (a fresh filter); True / False run the registry filter ``filt`` with ``params`` over the part
    before, then its ``reset(keep_bias=warm, gap=gap)`` and the part after."""
    from hmcs_daemon.fusion.base import filter_class

    def run(gyr, accel, mag, rate, limits=None):
        k = int(np.flatnonzero(np.isnan(gyr[:, 0]))[0])
        out = np.empty((gyr.shape[0], 4))
        out[:k + 1] = (1.0, 0.0, 0.0, 0.0)  # not scored
        if warm is None:
            kw = {"limits": limits} if est.takes_limits else {}
            out[k + 1:] = est.run(gyr[k + 1:], accel[k + 1:], mag[k + 1:], rate, **kw)
            return out
        f = filter_class(filt)(sample_rate=rate, **(params or {}))
        f.update_batch(gyr[:k], accel[:k], mag[:k])
        f.reset(keep_bias=warm, gap=gap)
        out[k + 1:] = f.update_batch(gyr[k + 1:], accel[k + 1:], mag[k + 1:])
        return out

    label = {None: "", True: " warm", False: " cold"}[warm]
    return acc.Estimator(est.name + label, run, kind=est.kind, note=est.note, takes_limits=True)


def gap_sets(seeds: list[int], window: float, gap: float, broad_dir: Path) -> list[acc.DataSet]:
    """One data set per scenario node (and BROAD trial) and cut, the ``gap`` seconds after the cut lost."""
    out: dict[str, acc.DataSet] = {}
    for name, label, seed, t, rec, c in _scenario_cuts(GAP_CUTS, seeds):
        at, resume = (int(np.searchsorted(t, v)) for v in (c, c + gap))
        key = f"{label} gap at {c:g} s"
        ds = out.setdefault(key, acc.DataSet(key, name, [], []))
        ds.recordings.append(_with_gap(rec, at, resume, int(np.searchsorted(t, c + gap + window))))
        ds.seeds.append(seed)
    sets = list(out.values())
    if broad_dir.is_dir():
        for ds in acc.broad_datasets(broad_dir):
            rec = ds.recordings[0]
            moving = np.flatnonzero(rec.mask)  # BROAD: its movement phase
            cuts = BROAD_CUTS.get(ds.name, ()) + tuple(
                round((moving[0] + f * (moving[-1] - moving[0])) / rec.rate, 1) for f in BROAD_GAP_FRACTIONS)
            for c in cuts:
                at, resume = int(round(c * rec.rate)), int(round((c + gap) * rec.rate))
                sets.append(acc.DataSet(f"BROAD {ds.name[:2]} gap at {c:g} s", ds.group,
                                        [_with_gap(rec, at, resume, int(round((c + gap + window) * rec.rate)))], []))
    return sets


def scenario_sets(seeds: list[int], window: float) -> list[acc.DataSet]:
    """One data set per scenario node and start time, one recording per seed."""
    out: dict[str, acc.DataSet] = {}
    for name, label, seed, t, rec, c in _scenario_cuts(SCENARIO_CUTS, seeds):
        key = f"{label} from {c:g} s"
        ds = out.setdefault(key, acc.DataSet(key, name, [], []))
        ds.recordings.append(_cut(rec, int(np.searchsorted(t, c)), int(np.searchsorted(t, c + window))))
        ds.seeds.append(seed)
    return list(out.values())


def _scenario_cuts(cuts_by_name: dict, seeds: list[int]):
    """Every (scenario, node label, seed, sample times (N,) s, whole recording, cut time s) of
    ``cuts_by_name`` (scenario: cut times, s) simulated on each seed; the label is the scenario, with
    ``/node`` where it has several nodes."""
    for name, cuts in cuts_by_name.items():
        for seed in seeds:
            res = simulate(name, seed=seed)
            for node, tr in res.nodes.items():
                rec = tuning.Recording(tr.gyr, tr.acc, tr.mag, tr.rate, tr.q, np.ones(tr.t.shape, bool))
                label = name if len(res.nodes) == 1 else f"{name}/{node}"
                for c in cuts:
                    yield name, label, seed, tr.t, rec, c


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
    p.add_argument("--gap", type=float, default=None, metavar="SECONDS",
                   help="a reconnect: the recording from its start, SECONDS lost at each cut, then the "
                        "filter restarted warm or cold (the daemon's silence reset: 3)")
    args = p.parse_args(argv)
    if not args.window >= 0 or args.seeds < 1:
        p.error("--window must be >= 0 and --seeds >= 1")
    if args.gap is not None and not args.gap > 0:
        p.error("--gap must be a positive number of seconds")
    t0 = time.process_time()
    if args.gap is not None:
        return gap_main(args, t0)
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


def gap_main(args: argparse.Namespace, t0: float) -> int:
    """``--gap``: the reconnect table (see the module docstring)."""
    params = acc.parse_params(args.ahf)
    ahf = acc.hmcs_estimator("ahf", params, label="AHF*" if args.ahf else "AHF")
    gda = acc.hmcs_estimator("gda", label="GDA")
    ests = [gap_run(ahf, args.gap, True, "ahf", params), gap_run(ahf, args.gap, False, "ahf", params),
            gap_run(gda, args.gap, True, "gda")]
    vqf = acc.vqf_estimator()
    ests.append(gap_run(vqf, args.gap, None) if vqf.run is not None else vqf)
    sets = gap_sets(list(range(args.seed, args.seed + args.seeds)), args.window, args.gap, args.broad)
    runs = acc.evaluate_datasets([e for e in ests if e.run is not None], sets, label="reconnect ")
    names = [e.name for e in ests if e.run is not None]
    missing = [f"{e.name}: {e.missing}" for e in ests if e.run is None]
    md = (f"# Filters restarted after a {args.gap:g} s gap\n\nTotal-error RMSE (heading RMSE in brackets), deg, "
          f"seeds {args.seed}-{args.seed + args.seeds - 1} pooled, errors from {args.window:g} s after the gap; "
          "warm: the filter reset with keep_bias=True, cold: reset(), VQF fresh after the gap.\n\n"
          + table(runs, names, [d.name for d in sets]) + "\n\n"
          + (f"Missing: {'; '.join(missing)}.\n" if missing else "")
          + f"CPU time {time.process_time() - t0:.0f} s.\n")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "reconnect.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
