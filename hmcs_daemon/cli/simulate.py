"""``hmcs simulate SCENARIO``: write a simulated recording with its ground truth, or serve live nodes."""

from __future__ import annotations

import argparse
import math

HELP = "simulate nodes: write a recording + ground truth + fuse CSV, or serve live pseudo-terminals"


#: what one simulated run may ask for: an hour, and a rate up to the MPU6050's 1 kHz output rate
MAX_DURATION_S = 3600.0
MAX_RATE_HZ = 1000.0


def _check(args: argparse.Namespace) -> None:
    """Refuse (ValueError: one line, exit 2) what no run can be made of."""
    if args.duration is not None and not (math.isfinite(args.duration) and 15.0 <= args.duration <= MAX_DURATION_S):
        raise ValueError(f"--duration must be 15..{MAX_DURATION_S:g} seconds, got {args.duration!r}")
    if not (math.isfinite(args.rate) and 1.0 <= args.rate <= MAX_RATE_HZ):
        raise ValueError(f"--rate must be 1..{MAX_RATE_HZ:g} Hz, got {args.rate!r}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hmcs_daemon.simulator.scenarios import SCENARIOS

    parser.add_argument("scenario", choices=sorted(SCENARIOS), help="which experiment to simulate")
    parser.add_argument("-o", "--output", default=".", metavar="DIR", help="folder for the files (default: .)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="seconds (default: the scenario's own, 60)")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    parser.add_argument("--rate", type=float, default=100.0, metavar="HZ",
                        help="sample rate (default 100)")
    parser.add_argument("--serve", action="store_true",
                        help="serve the nodes live (one pseudo-terminal each, looping) until Ctrl-C")
    parser.add_argument("--tcp", action="store_true", help="with --serve: local TCP sockets instead of ptys")


def run(args: argparse.Namespace) -> int:
    from hmcs_daemon.simulator.scenarios import SCENARIOS, simulate

    _check(args)
    if args.serve:
        return _serve(args)
    result = simulate(args.scenario, duration=args.duration, seed=args.seed, rate=args.rate)
    from hmcs_daemon.simulator.recording import write_recording

    paths = write_recording(result, args.output)
    spec = SCENARIOS[args.scenario]
    print(f"{args.scenario}: {spec.description}; {result.duration:g} s at {result.rate:g} Hz, seed {args.seed}; "
          f"errors count after {spec.convergence_s:g} s")
    for node, p in paths.items():
        print(f"  {node}: frames {p['bin']}  recording {p['dump']}  truth {p['truth']}  fuse input {p['csv']}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C or SIGTERM; either way the server stops and removes its pty folder."""
    from hmcs_daemon.cli.run import StopFlag
    from hmcs_daemon.simulator.scenarios import simulate
    from hmcs_daemon.simulator.serve import NodeSpec, SimulatedNodeServer

    names = list(simulate(args.scenario, duration=args.duration or 15.0, seed=args.seed, rate=args.rate).nodes)
    specs = [NodeSpec(name, None, args.scenario) for name in names]
    with StopFlag() as stop:  # SIGTERM ends the wait below instead of killing the process mid-way
        server = SimulatedNodeServer(specs, rate=args.rate, seed=args.seed, duration=args.duration,
                                     transport="tcp" if args.tcp else "pty")
        try:
            urls = server.start()
            for name, url in urls.items():
                print(f"{name}: {url}", flush=True)
            print("serving; Ctrl-C to stop", flush=True)
            stop.event.wait()
        finally:
            server.stop()
    return 0
