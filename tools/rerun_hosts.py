#!/usr/bin/env python3
"""Apply the merged layout of several hosts to a shared Rerun recording (or save it as a file).

    python3 tools/rerun_hosts.py --hosts lab1,lab2 --connect rerun+http://127.0.0.1:9876/proxy --recording-id session7
    python3 tools/rerun_hosts.py --hosts lab1,lab2 --nodes upper_arm,forearm --save session.rbl

Every daemon of the session runs ``hmcs run ... --connect URL --recording-id ID --host-name HOST``;
this sends the layout that shows every host (a 3D view, joint angles and Euler angles per host) into
that recording, where the viewer makes it active (a collector stores it in its ``.rrd``). ``--save``
writes it as a blueprint file instead, for the viewer's File > Open beside the recording.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hosts", required=True, help="the daemons' --host-name values, comma-separated")
    p.add_argument("--nodes", help="node names (every host has them), comma-separated, for per-node panels")
    p.add_argument("--connect", metavar="URL", help="the viewer or collector the daemons log to")
    p.add_argument("--recording-id", metavar="ID", help="the daemons' shared --recording-id (with --connect)")
    p.add_argument("--save", metavar="PATH", help="write the blueprint to this .rbl file")
    p.add_argument("--window", type=float, default=10.0, help="seconds the time series show (default 10)")
    args = p.parse_args(argv)
    if not (args.connect or args.save):
        p.error("give --connect (with --recording-id) or --save")
    if args.connect and not args.recording_id:
        p.error("--connect needs the daemons' --recording-id")
    from hmcs_daemon.sinks.rerun.hosts import hosts_blueprint, send_hosts_blueprint
    from hmcs_daemon.sinks.rerun.layout import APPLICATION_ID

    hosts = [h for h in args.hosts.split(",") if h]
    nodes = [n for n in (args.nodes or "").split(",") if n]
    try:
        bp = hosts_blueprint(hosts, {h: nodes for h in hosts} if nodes else None, window=args.window)
    except ValueError as err:
        p.error(str(err))
    if args.save:
        bp.save(APPLICATION_ID, args.save)
        print(f"wrote {args.save}")
    if args.connect:
        send_hosts_blueprint(args.connect, args.recording_id, bp)
        print(f"sent the layout of {', '.join(hosts)} to {args.connect} (recording {args.recording_id})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
