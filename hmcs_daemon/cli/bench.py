"""``hmcs bench accuracy``: every filter on the simulated experiments and the BROAD trials.

Needs the bench extras for the peer rows and pictures (``pip install -e ".[bench]"``); without them the
project's own filters are still measured.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "benchmarks: accuracy of every filter on the simulated experiments and the BROAD trials"

#: the checkout this module lives in (docs/ is written there when it exists)
_REPO = Path(__file__).resolve().parents[2]


def _add_accuracy_arguments(p: argparse.ArgumentParser) -> None:
    from hmcs_daemon.simulator.accuracy import HMCS_FILTERS
    from hmcs_daemon.simulator.scenarios import SCENARIOS

    p.add_argument("--quick", action="store_true", help="30 s scenarios, two BROAD trials, no pictures")
    p.add_argument("--broad", default=str(_REPO.parent / "shared" / "datasets" / "broad"), metavar="DIR",
                   help="folder of BROAD .npz trials (default ../shared/datasets/broad; skipped when absent)")
    p.add_argument("--no-broad", action="store_true", help="skip the BROAD trials")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="run every scenario with N seeds from --seed on and aggregate (default 1)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="scenario length (default 60 s)")
    p.add_argument("--filters", default=",".join(HMCS_FILTERS), help="project filters to measure (comma list)")
    p.add_argument("--scenarios", default=",".join(s for s, sc in SCENARIOS.items() if sc.benchmark),
                   help="scenarios to run (comma list)")
    p.add_argument("--no-peers", action="store_true", help="leave out VQF and Fusion")
    p.add_argument("--ahf", action="append", default=[], metavar="KEY=VALUE",
                   help="add a row AHF* with these non-default AHF parameters (repeatable; for tuning)")
    docs = _REPO / "docs"
    p.add_argument("--markdown", default=str(docs / "accuracy.md") if docs.is_dir() else None, metavar="PATH",
                   help="write the tables into this Markdown file (default docs/accuracy.md of the checkout)")
    p.add_argument("--images", default=str(docs / "images") if docs.is_dir() else None, metavar="DIR",
                   help="folder for the accuracy_*.png pictures (default docs/images of the checkout)")
    p.add_argument("--no-plots", action="store_true", help="no pictures")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    acc = sub.add_parser("accuracy", help="Table 1 of the paper on the simulator, and the BROAD trials")
    _add_accuracy_arguments(acc)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "bench", None) != "accuracy":
        print("hmcs bench: choose a benchmark: accuracy", file=sys.stderr)
        return 2
    return run_accuracy(args)


def run_accuracy(args: argparse.Namespace) -> int:
    from hmcs_daemon.simulator import accuracy as acc
    from hmcs_daemon.simulator.scenarios import SCENARIOS

    filters = tuple(f.strip() for f in args.filters.split(",") if f.strip())
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    for s in scenarios:
        if s not in SCENARIOS:
            print(f"hmcs bench accuracy: unknown scenario {s!r}", file=sys.stderr)
            return 2
    duration = args.duration if args.duration is not None else (30.0 if args.quick else None)
    estimators = acc.all_estimators(filters, peers=not args.no_peers)
    if args.ahf:
        try:
            extra = acc.hmcs_estimator("ahf", acc.parse_params(args.ahf), label="AHF*")
        except ValueError as err:
            print(f"hmcs bench accuracy: {err}", file=sys.stderr)
            return 2
        estimators.insert(1 if estimators and estimators[0].name == "AHF" else 0, extra)
    print("checking peers on the static scenario ...", file=sys.stderr)
    peer_check = acc.check_peers(estimators, seed=args.seed)
    print("simulated scenarios:", file=sys.stderr)
    if args.seeds < 1:
        print("hmcs bench accuracy: --seeds must be >= 1", file=sys.stderr)
        return 2
    scen_runs = acc.run_scenarios(estimators, scenarios, seed=args.seed, duration=duration, seeds=args.seeds)
    broad_runs: list = []
    broad_dir = Path(args.broad)
    if not args.no_broad:
        if broad_dir.is_dir() and acc.broad_trials(broad_dir):
            print(f"BROAD trials in {broad_dir}:", file=sys.stderr)
            broad_runs = acc.run_broad(estimators, broad_dir, limit=2 if args.quick else None)
        else:
            print(f"BROAD trials not found in {broad_dir}: skipped", file=sys.stderr)
    report = acc.Report(estimators, scen_runs, broad_runs, peer_check, seed=args.seed, duration=duration,
                        broad_dir=str(broad_dir), seeds=args.seeds,
                        options=([f"--seeds {args.seeds}"] if args.seeds > 1 else [])
                        + [f"--ahf {kv}" for kv in args.ahf])
    if args.images and not (args.no_plots or args.quick):
        img = Path(args.images)
        conv = {s: SCENARIOS[s].convergence_s for s in scenarios}
        report.images = acc.plot_scenarios(scen_runs, img, conv)
        p = acc.plot_broad(broad_runs, img)
        if p is not None:
            report.images.append(p)
    text = report.markdown()
    print(text)
    if args.markdown and not args.quick:
        acc.write_markdown(report, Path(args.markdown))
        print(f"wrote {args.markdown}", file=sys.stderr)
    return 0


def accuracy_main(argv: list[str] | None = None) -> int:
    """Entry of ``tools/bench_accuracy.py``: the ``hmcs bench accuracy`` options."""
    p = argparse.ArgumentParser(prog="bench_accuracy", description=HELP)
    _add_accuracy_arguments(p)
    return run_accuracy(p.parse_args(argv))
