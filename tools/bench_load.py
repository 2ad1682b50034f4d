"""Load benchmark: a full body of nodes at 100 Hz through pseudo-terminals into the daemon.

    python3 tools/bench_load.py [--nodes 17] [--duration 60] [--save out.rrd] [--no-rerun]
                                [--fusion-threads N] [--no-shared-io] [--batch-period S]

The simulated nodes run in a separate process (so their cost is not counted) and are served on ptys
exactly as Bluetooth nodes appear on /dev/rfcommN. This process runs the daemon as ``hmcs run`` does:
the serial transport, the HMCS frame decoder, one AHF per node, and the Rerun sink saving an .rrd
(with its defaults unless options say otherwise).

Printed:
- the load average of the machine before and after (other work on it inflates every number below).
- frames: sent by the simulator during the measurement, fused by the daemon, and lost (sequence
  gaps, queue drops, CRC errors, frames the simulator could not write because the reader lagged),
  and the rows the Rerun sink dropped.
- CPU: the daemon process's user+system time over the measured wall time, as a share of one core
  (everything: reading, decoding, fusion, the Rerun sink and Rerun's own encoder and file threads),
  and per thread (threads the Python code did not start, Rerun's own, are "native").
- latency from a frame's arrival (``t_host``: when the read that completed it returned) to:
  ``handed to sinks``, when every sink's ``handle`` has returned for it; and ``logged to Rerun``, when
  the Rerun SDK call that carries its orientation (``Transform3D``) returned in the sink's logger
  thread. After that the row is in Rerun's batcher, which encodes and writes it within its flush tick
  (1 s when saving); the time series follow in passes seconds apart and are not part of this number.
Targets (issue 5): under 25 % of one core, 99th percentile latency under 5 ms. Ratios < 1 meet them.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CPU_TARGET = 0.25  # share of one core
P99_TARGET_MS = 5.0

#: (scenario, role) pairs the nodes cycle through
ROLES = [("arm_swing", "upper_arm"), ("arm_swing", "forearm"), ("slow_rotation", "node"), ("sudden", "node"),
         ("static", "node")]


def node_specs(n: int):
    from hmcs_daemon.simulator.serve import NodeSpec

    return [NodeSpec(f"node{i:02d}", i + 1, *ROLES[i % len(ROLES)]) for i in range(n)]


def serve_child(conn, n: int) -> None:
    """Child process: serve ``n`` nodes on ptys, report URLs, serve until told to stop, report stats."""
    from hmcs_daemon.simulator.serve import SimulatedNodeServer

    server = SimulatedNodeServer(node_specs(n), loop=True)
    conn.send(server.start())
    conn.recv()  # "mark": measurement starts
    conn.send(server.stats())
    conn.recv()  # "end": measurement ends
    conn.send(server.stats())
    conn.recv()  # "stop": the daemon has stopped reading
    server.stop()


def thread_cpu() -> dict[int, float]:
    import psutil

    return {t.id: t.user_time + t.system_time for t in psutil.Process().threads()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nodes", type=int, default=17, help="simulated nodes (default 17, a full body)")
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds (default 60)")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring (default 3)")
    p.add_argument("--batch-period", type=float, default=None,
                   help="Rerun sink's period of time-series passes, s (default: the sink's own, 0.5 when saving)")
    p.add_argument("--max-chunk-rate", type=float, default=None,
                   help="Rerun sink's chunk-rate limit, chunks/s (default: the sink's own); it lengthens the "
                        "batching period when many entities are logged")
    p.add_argument("--pose-period", type=float, default=None,
                   help="Rerun sink's least time between two rounds of orientation logging, s "
                        "(default: the sink's own)")
    p.add_argument("--save", metavar="PATH", help="keep the .rrd here (default: a temporary file)")
    p.add_argument("--no-rerun", action="store_true", help="no Rerun sink (measures acquisition and fusion only)")
    p.add_argument("--fusion-threads", type=int, default=1, help="fusion worker threads (default 1)")
    p.add_argument("--no-shared-io", action="store_true",
                   help="read every link in its own thread instead of the shared I/O thread")
    args = p.parse_args(argv)

    import numpy as np
    import psutil

    from hmcs_daemon import config
    from hmcs_daemon.pipeline import pipeline_from_config
    from hmcs_daemon.supervisor import Supervisor, links_from_config

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=serve_child, args=(child, args.nodes), daemon=True)
    proc.start()
    urls = parent.recv()

    text = '[filter]\nname = "ahf"\n' + "".join(
        f'[[nodes]]\nname = "{s.name}"\ntransport = "sim://{s.role}?scenario={s.scenario}"\nnode_id = {s.node_id}\n'
        for s in node_specs(args.nodes))
    cfg = config.loads(text, source="<bench>")
    pipes = {n.name: pipeline_from_config(n, cfg) for n in cfg.nodes}
    sinks = []
    tmp = None
    if not args.no_rerun:
        from hmcs_daemon.sinks.rerun import RerunSink

        if args.save:
            rrd = Path(args.save)
        else:
            tmp = tempfile.TemporaryDirectory(prefix="hmcs-bench-")
            rrd = Path(tmp.name) / "bench.rrd"
        extra = {} if args.batch_period is None else {"file_period": args.batch_period}
        sinks.append(RerunSink(save=rrd, nodes=list(pipes), **extra))
    sup = Supervisor(links_from_config(cfg, urls), pipes, sinks, queue_size=cfg.daemon.queue_size,
                     fusion_threads=args.fusion_threads, shared_io=not args.no_shared_io)
    load0 = os.getloadavg()
    me = psutil.Process()
    t_start = time.monotonic()
    sup.start()
    time.sleep(args.warmup)

    # measurement window
    for nh in sup.node_health.values():
        nh.latencies.clear()
    parent.send("mark")
    sent0 = parent.recv()
    out0 = {k: nh.outputs for k, nh in sup.node_health.items()}
    lost0 = {k: int(nh.last_counters.get("lost", 0)) for k, nh in sup.node_health.items()}
    drops0 = {k: nh.drops for k, nh in sup.node_health.items()}
    rr_lat0 = len(sinks[0].latencies()) if sinks else 0
    cpu0 = me.cpu_times()
    th0 = thread_cpu()
    w0 = time.monotonic()
    lat_all: list[float] = []
    # the per-node latency windows hold the last 2000 samples; collect them as we go
    while time.monotonic() - w0 < args.duration:
        time.sleep(min(5.0, max(0.0, args.duration - (time.monotonic() - w0))))
        for nh in sup.node_health.values():
            while nh.latencies:
                lat_all.append(nh.latencies.popleft())
    wall = time.monotonic() - w0
    cpu1 = me.cpu_times()
    th1 = thread_cpu()
    out1 = {k: nh.outputs for k, nh in sup.node_health.items()}
    parent.send("end")
    sent1 = parent.recv()
    names = {t.native_id: t.name for t in threading.enumerate()}
    rr_lat = sinks[0].latencies()[rr_lat0:] if sinks else np.array([])
    load1 = os.getloadavg()
    sup.stop()
    rr_stats = sinks[0].stats() if sinks else {}
    parent.send("stop")
    proc.join(10)

    cpu = (cpu1.user - cpu0.user + cpu1.system - cpu0.system) / wall
    sent = sum(sent1[k]["frames"] - sent0[k]["frames"] for k in sent1)
    fused = sum(out1[k] - out0[k] for k in out1)
    lost = sum(int(nh.last_counters.get("lost", 0)) - lost0[k] for k, nh in sup.node_health.items())
    drops = sum(nh.drops - drops0[k] for k, nh in sup.node_health.items())
    crc = sum(lh.decoder_stats.get("crc_errors", 0) for lh in sup.link_health.values())
    sim_dropped = sum(sent1[k]["dropped_frames"] - sent0[k]["dropped_frames"] for k in sent1)
    reconnects = sum(lh.reconnects for lh in sup.link_health.values())

    rr_desc = "off" if args.no_rerun else (
        f"saving .rrd")
    io = "one per link" if args.no_shared_io else "shared"
    print(f"bench_load: {args.nodes} nodes at 100 Hz through ptys, {wall:.1f} s measured (Rerun: {rr_desc}; "
          f"fusion threads {args.fusion_threads}, reader threads {io})")
    print(f"  load average before {load0[0]:.2f}, after {load1[0]:.2f} (1 min; {os.cpu_count()} CPUs)")
    print(f"  frames: sent {sent}, fused {fused} ({fused / wall:.0f}/s), lost {lost}, queue drops {drops}, "
          f"crc errors {crc}, unsent by the simulator (reader lagged) {sim_dropped}, reconnects {reconnects}")
    print(f"  no frame lost: {'yes' if lost == drops == crc == sim_dropped == 0 else 'NO'}")
    if rr_stats:
        print(f"  Rerun sink: rows dropped {rr_stats['dropped']}, errors {rr_stats['errors']}")
    print(f"  CPU: {cpu * 100:.1f} % of one core  (target < {CPU_TARGET * 100:.0f} %, ratio {cpu / CPU_TARGET:.2f})")
    per = {}
    for tid, t1 in th1.items():
        d = t1 - th0.get(tid, 0.0)
        name = names.get(tid, "native (rerun, etc.)")
        key = name.rsplit("-", 1)[0] + "-*" if name.startswith(("hmcs-read-", "hmcs-fuse-")) else name
        per[key] = per.get(key, 0.0) + d
    for key, d in sorted(per.items(), key=lambda kv: -kv[1]):
        if d / wall >= 0.001:
            print(f"    {key:<24} {d / wall * 100:6.1f} %")
    for label, lat in (("handed to sinks", np.array(lat_all)), ("orientation logged to Rerun", np.asarray(rr_lat))):
        if len(lat) == 0:
            continue
        med, p99 = np.median(lat) * 1e3, np.percentile(lat, 99) * 1e3
        print(f"  latency arrival -> {label}: median {med:.2f} ms, p99 {p99:.2f} ms, n={len(lat)}  "
              f"(target p99 < {P99_TARGET_MS:g} ms, ratio {p99 / P99_TARGET_MS:.2f})")
    if not args.no_rerun and rrd.exists():
        size = rrd.stat().st_size
        print(f"  .rrd: {size / 1e6:.1f} MB ({size / 1e3 / (time.monotonic() - t_start):.0f} kB/s over the whole run)")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
