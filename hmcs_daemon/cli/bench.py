"""``hmcs bench accuracy``: every filter on the simulated experiments and the BROAD trials.

Writes its report (``accuracy.md``, ``readme_accuracy.md``, ``results.json``, pictures) to an output
folder (``-o``, default ``out/accuracy``); the tracked ``docs/accuracy.md``, ``docs/images/accuracy_*.png``
and the README's accuracy tables (between their markers) are rewritten only with ``--update-docs``.
The peer rows and the pictures need the bench extras (``pip install -e ".[bench]"``): they are checked
before anything is computed, and ``--no-peers --no-plots`` runs without them.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import sys
from pathlib import Path

HELP = "benchmarks: accuracy of every filter on the simulated experiments and the BROAD trials"

#: the checkout this module lives in (its docs/ is what --update-docs rewrites)
_REPO = Path(__file__).resolve().parents[2]
DEFAULT_BROAD = _REPO.parent / "shared" / "datasets" / "broad"
DEFAULT_OUT = Path("out") / "accuracy"
PROG = "hmcs bench accuracy"


def _seed_list(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not seeds:
        raise argparse.ArgumentTypeError("need at least one seed")
    return seeds


def _default_scenarios() -> list[str]:
    from hmcs_daemon.simulator.scenarios import SCENARIOS

    return [s for s, sc in SCENARIOS.items() if sc.benchmark]


def _add_accuracy_arguments(p: argparse.ArgumentParser) -> None:
    from hmcs_daemon.simulator.accuracy import HMCS_FILTERS, REPORT_SEED, REPORT_SEEDS, TUNING_SEEDS

    p.add_argument("-o", "--out", default=str(DEFAULT_OUT), metavar="DIR",
                   help=f"folder for accuracy.md, results.json and the pictures (default {DEFAULT_OUT})")
    p.add_argument("--update-docs", action="store_true",
                   help="also rewrite the checkout's docs/accuracy.md (measured section), docs/images and the "
                        "README's accuracy tables")
    p.add_argument("--quick", action="store_true",
                   help="a smoke run: 30 s scenarios, one seed, two BROAD trials, one tuning sweep, no pictures")
    p.add_argument("--broad", default=None, metavar="DIR",
                   help="folder of BROAD .npz trials (default ../shared/datasets/broad beside the checkout, "
                        "skipped when absent; a folder named here must exist)")
    p.add_argument("--no-broad", action="store_true", help="skip the BROAD trials")
    p.add_argument("--no-foreign", action="store_true",
                   help="skip the conditions nobody tuned for (other rates, noise, fields; held-out rows)")
    p.add_argument("--seed", type=int, default=REPORT_SEED, help=f"first report seed (default {REPORT_SEED})")
    p.add_argument("--seeds", type=int, default=REPORT_SEEDS, metavar="N",
                   help=f"report on N seeds from --seed on, aggregated (default {REPORT_SEEDS})")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="length of every scenario (default: each scenario's own)")
    p.add_argument("--filters", default=",".join(HMCS_FILTERS), help="project filters to measure (comma list)")
    p.add_argument("--no-paper", action="store_true", help="leave out the AHF-paper row (every extension off)")
    p.add_argument("--scenarios", default=",".join(_default_scenarios()),
                   help="scenarios to run (comma list; default every benchmark scenario)")
    p.add_argument("--no-peers", action="store_true", help="leave out VQF and Fusion (no vqf / imufusion needed)")
    p.add_argument("--no-plots", action="store_true", help="no pictures (no matplotlib needed)")
    p.add_argument("--node-ranges", action="store_true",
                   help="pass each simulated node's configured full scales to the filters (as the daemon does; "
                        "default: their default limits, as hmcs fuse runs them)")
    p.add_argument("--ahf", action="append", default=[], metavar="KEY=VALUE",
                   help="add a row AHF* with these non-default AHF parameters (repeatable; for tuning)")
    p.add_argument("--loo", action="store_true",
                   help="leave-one-out over scenario families and BROAD trials: tune the AHF's free "
                        "parameters without each, score it, print beside the in-sample error")
    p.add_argument("--tuning-seeds", type=_seed_list, default=TUNING_SEEDS, metavar="A,B",
                   help=f"seeds the tuner simulates (default {','.join(map(str, TUNING_SEEDS))}; "
                        "must differ from the report seeds)")
    p.add_argument("--loo-sweeps", type=int, default=2, metavar="N",
                   help="coordinate-descent sweeps per fold (default 2)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    acc = sub.add_parser("accuracy", help="Table 1 of the paper on the simulator, and the BROAD trials")
    _add_accuracy_arguments(acc)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "bench", None) != "accuracy":
        print("hmcs bench: choose a benchmark: accuracy", file=sys.stderr)
        return 2
    return run_accuracy(args)


def missing_extras(peers: bool, plots: bool) -> list[str]:
    """The bench extras this run needs that cannot be imported."""
    need = (["vqf", "imufusion"] if peers else []) + (["matplotlib"] if plots else [])
    return [m for m in need if importlib.util.find_spec(m) is None]


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _fail(msg: str, code: int = 2) -> int:
    print(f"{PROG}: {msg}", file=sys.stderr)
    return code


def run_accuracy(args: argparse.Namespace) -> int:
    from hmcs_daemon.simulator import accuracy as acc
    from hmcs_daemon.simulator.scenarios import SCENARIOS

    cpu0 = _cpu_s()
    # ---- everything that can be wrong with the request, before any computing
    filters = tuple(f.strip() for f in args.filters.split(",") if f.strip())
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    for s in scenarios:
        if s not in SCENARIOS:
            return _fail(f"unknown scenario {s!r}; choose from {', '.join(SCENARIOS)}")
    if args.seeds < 1:
        return _fail("--seeds must be >= 1")
    if args.loo_sweeps < 1:
        return _fail("--loo-sweeps must be >= 1")
    quick = args.quick
    plots = not (args.no_plots or quick)
    missing = missing_extras(peers=not args.no_peers, plots=plots)
    if missing:
        return _fail(f"needs the bench extras ({', '.join(missing)} not installed): "
                     'pip install -e ".[bench]", or run with --no-peers --no-plots')
    seeds = 1 if quick else args.seeds
    report_seeds = set(range(args.seed, args.seed + seeds))
    if args.loo and report_seeds & set(args.tuning_seeds):
        return _fail(f"--tuning-seeds {','.join(map(str, args.tuning_seeds))} overlap the report seeds "
                     f"{args.seed}-{args.seed + seeds - 1}: errors would not be held out")
    broad_dir = Path(args.broad) if args.broad else DEFAULT_BROAD
    use_broad = not args.no_broad
    if use_broad and not (broad_dir.is_dir() and acc.broad_trials(broad_dir)):
        if args.broad:
            return _fail(f"no BROAD trials (*.npz) in {broad_dir}")
        print(f"BROAD trials not found in {broad_dir}: skipped", file=sys.stderr)
        use_broad = False
    docs = _REPO / "docs"
    if args.update_docs and not docs.is_dir():
        return _fail(f"--update-docs: no docs folder in {_REPO} (an installed copy, not a checkout)")
    duration = args.duration if args.duration is not None else (30.0 if quick else None)
    if duration is not None and not duration >= 15.0:
        return _fail(f"--duration must be at least 15 s, got {duration:g}")
    try:
        estimators = acc.all_estimators(filters, peers=not args.no_peers, paper=not args.no_paper)
    except ValueError as err:  # an unknown filter name
        return _fail(str(err))
    if args.ahf:
        try:
            extra = acc.hmcs_estimator("ahf", acc.parse_params(args.ahf), label="AHF*")
        except ValueError as err:
            return _fail(str(err))
        estimators.insert(1 if estimators and estimators[0].name == "AHF" else 0, extra)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        return _fail(f"cannot write to the output folder {out}: {err.strerror or err}")

    # ---- the measurements
    print("checking peers on the static scenario ...", file=sys.stderr)
    peer_check = acc.check_peers(estimators, seed=args.seed)
    print(f"simulated scenarios (report seeds {min(report_seeds)}-{max(report_seeds)}):", file=sys.stderr)
    report_sets = acc.scenario_datasets(scenarios, sorted(report_seeds), duration, node_ranges=args.node_ranges)
    scen_runs = acc.evaluate_datasets(estimators, report_sets)
    broad_sets = []
    broad_runs: list = []
    if use_broad:
        print(f"BROAD trials in {broad_dir}:", file=sys.stderr)
        broad_sets = acc.broad_datasets(broad_dir, limit=2 if quick else None)
        broad_runs = acc.evaluate_datasets(estimators, broad_sets)
    foreign_runs: list = []
    if not args.no_foreign:
        print(f"conditions nobody tuned for (report seeds {min(report_seeds)}-{max(report_seeds)}):", file=sys.stderr)
        rows = [e for e in estimators if e.name in acc.FOREIGN_ROWS]
        foreign_runs = acc.evaluate_datasets(rows, acc.foreign_datasets(sorted(report_seeds)), label="foreign ")
    loo = None
    if args.loo:
        try:
            loo = acc.run_leave_one_out(scenarios, report_sets, broad_sets, tuple(args.tuning_seeds), duration,
                                        max_sweeps=1 if quick else args.loo_sweeps, node_ranges=args.node_ranges)
        except ValueError as err:
            return _fail(f"leave-one-out: {err}")
    options = ([f"--seed {args.seed}"] if args.seed != acc.REPORT_SEED else []) \
        + ([f"--seeds {args.seeds}"] if args.seeds != acc.REPORT_SEEDS and not quick else []) \
        + (["--quick"] if quick else []) + (["--loo"] if args.loo else []) \
        + ([f"--tuning-seeds {','.join(map(str, args.tuning_seeds))}"]
           if args.loo and tuple(args.tuning_seeds) != acc.TUNING_SEEDS else []) \
        + ([f"--loo-sweeps {args.loo_sweeps}"] if args.loo and args.loo_sweeps != 2 else []) \
        + ([f"--duration {args.duration:g}"] if args.duration is not None else []) \
        + ([f"--filters {args.filters}"] if filters != acc.HMCS_FILTERS else []) \
        + ([f"--scenarios {args.scenarios}"] if scenarios != _default_scenarios() else []) \
        + [flag for flag, on in (("--no-paper", args.no_paper), ("--no-peers", args.no_peers),
                                 ("--no-plots", args.no_plots), ("--no-broad", args.no_broad),
                                 ("--no-foreign", args.no_foreign),
                                 ("--node-ranges", args.node_ranges)) if on] \
        + [f"--ahf {kv}" for kv in args.ahf]
    report = acc.Report(estimators, scen_runs, broad_runs, peer_check, seed=args.seed, duration=duration,
                        broad_dir=str(broad_dir), seeds=seeds, options=options,
                        tuning_seeds=tuple(args.tuning_seeds) if args.loo else (), loo=loo,
                        node_ranges=args.node_ranges, foreign_runs=foreign_runs)

    # ---- the outputs
    try:
        if plots:
            conv = {s: SCENARIOS[s].convergence_s for s in scenarios}
            report.images = acc.plot_scenarios(scen_runs, out / "images", conv)
            p = acc.plot_broad(broad_runs, out / "images")
            if p is not None:
                report.images.append(p)
        report.cpu_s = _cpu_s() - cpu0
        report.load = os.getloadavg()
        text = report.markdown()
        print(text)
        acc.write_markdown(report, out / "accuracy.md")
        readme = acc.readme_markdown(report)
        (out / "readme_accuracy.md").write_text(readme + "\n")
        (out / "results.json").write_text(json.dumps(report.to_json(), indent=1, default=float) + "\n")
        print(f"wrote {out / 'accuracy.md'}, {out / 'results.json'}"
              + (f" and {len(report.images)} pictures in {out / 'images'}" if report.images else ""), file=sys.stderr)
        if args.update_docs:
            if plots:
                (docs / "images").mkdir(exist_ok=True)
                for img in report.images:
                    (docs / "images" / img.name).write_bytes(img.read_bytes())
            acc.write_markdown(report, docs / "accuracy.md")
            print(f"updated {docs / 'accuracy.md'}" + (f" and {len(report.images)} pictures in {docs / 'images'}"
                                                        if report.images else ""), file=sys.stderr)
            readme_path = _REPO / "README.md"
            if readme_path.is_file() and acc.replace_between(readme_path, acc.README_BEGIN, acc.README_END, readme):
                print(f"updated the accuracy tables of {readme_path}", file=sys.stderr)
            else:
                print(f"{readme_path}: no accuracy markers, not updated", file=sys.stderr)
    except OSError as err:
        return _fail(f"cannot write the report: {err}", 1)
    print(f"CPU time {report.cpu_s:.1f} s (user + system); load average "
          + " / ".join(f"{x:.2f}" for x in report.load), file=sys.stderr)
    return 0


def accuracy_main(argv: list[str] | None = None) -> int:
    """Entry of ``tools/bench_accuracy.py``: the ``hmcs bench accuracy`` options."""
    p = argparse.ArgumentParser(prog="bench_accuracy", description=HELP)
    _add_accuracy_arguments(p)
    return run_accuracy(p.parse_args(argv))
