"""``hmcs record [CONFIG]``: record every link's raw bytes with arrival times, for ``hmcs replay``.

The nodes are also fused (so the status lines show rates and errors), but nothing else is output.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hmcs_daemon.cli.main import seconds

HELP = "record every node's raw bytes with arrival times (replay them with `hmcs replay DIR`)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", help="config file (TOML); default: the built-in demo")
    p.add_argument("-o", "--out", metavar="DIR",
                   help="recording folder (default: the config's [outputs.recorder] dir / a dated subfolder)")
    p.add_argument("--duration", metavar="S", type=seconds, help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--no-status", action="store_true", help="do not show the per-node status lines")


def run(args: argparse.Namespace) -> int:
    from hmcs_daemon.cli.run import (StopFlag, build_pipelines, finish, live_supervisor, load_config,
                                     run_session, serve_simulated, without_missing_calibrations)
    from hmcs_daemon.sinks.recorder import Recorder
    from hmcs_daemon.supervisor import links_from_config

    err = sys.stderr
    # a recording is often what the first calibration is made from: a file still to be made is no error
    cfg = without_missing_calibrations(load_config(args.config), err)
    out = Path(args.out) if args.out else cfg.outputs.recorder.dir / time.strftime("%Y%m%d-%H%M%S")
    with StopFlag() as stop:
        server, urls = serve_simulated(cfg)
        try:
            links = links_from_config(cfg, urls)
            recorder = Recorder(out, links, config_path=args.config)
            print(f"hmcs: recording {len(links)} link(s) to {out}; Ctrl-C to stop", file=err)
            sup = live_supervisor(cfg, links, build_pipelines(cfg), [], recorder)
            run_session(sup, cfg, duration=args.duration, show_status=not args.no_status, stop=stop, err=err)
        finally:
            if server is not None:
                server.stop()
    code = finish(sup, err)
    if recorder.chunks == 0 and code == 0:
        print("hmcs: error: nothing was recorded (no link delivered a byte)", file=err)
        code = 1
    if code == 0:
        print(f"hmcs: recorded {recorder.chunks} chunks to {out}; replay with: hmcs replay {out}", file=err)
    else:
        print(f"hmcs: {recorder.chunks} chunks recorded to {out}", file=err)
    return code
