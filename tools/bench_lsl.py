"""LSL benchmark: a full body of simulated nodes through the daemon into LSL, read by another process.

    python3 tools/bench_lsl.py [--nodes 17] [--duration 60] [--out DIR] [--lan]

The simulated nodes run in their own processes and are served on ptys as ``tools/bench_load.py`` does
(each on its own clock, up to 0.5 % off nominal, delivering in bursts);
this process runs the supervisor (serial transport, decoder, one AHF per node) with the LSL output;
a consumer process resolves every node's orientation stream and pulls each in its own thread.

Two phases of ``--duration`` seconds each: without the LSL output, then with it. Printed (and written
to ``DIR/bench_lsl.json``):
- the load average before and after (other work on the machine inflates every CPU figure).
- latency from a sample's arrival in the daemon (``t_host``, when the read that completed its frame
  returned) to its availability in the consumer's inlet (``pull_sample`` returned it): median, p99, max.
- CPU of the LSL output: the daemon process's user+system time with it minus without it, per node as a
  share of one core and per sample; also the output's own thread (``hmcs-out-LslSink``) alone.
- samples pushed per node and received by the consumer: lost = pushed - received (the consumer
  subscribes before the first sample is pushed).

By default every process gets a loopback-only liblsl configuration (``LSLAPICFG``), so nothing is
announced beyond this machine; ``--lan`` keeps the environment's own.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))


def use_loopback_config() -> None:
    """Point LSLAPICFG at a loopback-only configuration (before pylsl loads) for this process and its children."""
    from drivers.lsl import LOOPBACK_CONFIG

    path = Path(tempfile.gettempdir()) / f"hmcs-bench-lsl-{os.getpid()}.cfg"
    path.write_text(LOOPBACK_CONFIG, encoding="utf-8")
    os.environ["LSLAPICFG"] = str(path)


# ------------------------------------------------------------------------------------ consumer
def consume(host: str, nodes: list[str], out_path: str) -> None:
    """Consumer process: subscribe to every node's orientation stream, print "ready", pull each stream in
    its own thread until stdin closes, then save (timestamp, receive time) per node."""
    import numpy as np

    from drivers.lsl import import_pylsl
    from hmcs_daemon.sinks.lsl_api import source_id

    lsl = import_pylsl()
    inlets = {}
    for n in nodes:
        found = lsl.resolve_byprop("source_id", source_id(host, "", n), minimum=1, timeout=30)
        if not found:
            raise SystemExit(f"consumer: stream of {n} not found")
        inlet = lsl.StreamInlet(found[0], max_buflen=120, recover=False)
        inlet.open_stream(timeout=10)
        inlets[n] = inlet
    stop = threading.Event()
    got = {n: ([], []) for n in nodes}

    def pull(n: str) -> None:
        inlet, (ts_list, recv) = inlets[n], got[n]
        clock = lsl.local_clock
        quiet_since = None
        while True:
            try:
                _, ts = inlet.pull_sample(timeout=0.5)
            except Exception:  # the stream ended (LostError): everything sent has been pulled
                return
            if ts is not None:
                recv.append(clock())
                ts_list.append(ts)
                quiet_since = None
            elif stop.is_set():
                quiet_since = quiet_since or time.monotonic()
                if time.monotonic() - quiet_since > 2.0:
                    return

    threads = [threading.Thread(target=pull, args=(n,), daemon=True) for n in nodes]
    for t in threads:
        t.start()
    print("ready", flush=True)
    sys.stdin.read()  # until the daemon side closes it
    stop.set()
    for t in threads:
        t.join()
    np.savez(out_path, **{f"{n}.ts": np.array(got[n][0]) for n in nodes},
             **{f"{n}.recv": np.array(got[n][1]) for n in nodes})


# ------------------------------------------------------------------------------------ daemon side
def arrival_log():
    """A sink keeping every output's (mapped time, arrival time), to join with what the consumer got."""
    from hmcs_daemon.sinks.base import Sink

    class ArrivalLog(Sink):
        lossless = False

        def __init__(self) -> None:
            self.rows: dict[str, list[tuple[float, float]]] = {}

        def handle(self, out) -> None:
            self.rows.setdefault(out.node, []).append((out.sample.extra.get("t_host_mapped", float("nan")),
                                                       out.t_arrival))

    return ArrivalLog()


def phase(cfg, urls, sinks, duration: float, warmup: float):
    """Run the supervisor for ``warmup`` + ``duration`` seconds; returns (process CPU s and per-thread CPU s
    over the measured window, the supervisor, the window's start and end on the monotonic clock)."""
    import psutil

    from hmcs_daemon.pipeline import pipeline_from_config
    from hmcs_daemon.supervisor import Supervisor, links_from_config

    pipes = {n.name: pipeline_from_config(n, cfg) for n in cfg.nodes}
    sup = Supervisor(links_from_config(cfg, urls), pipes, sinks, queue_size=cfg.daemon.queue_size)
    me = psutil.Process()
    sup.start()
    time.sleep(warmup)  # the backlog the nodes wrote before the links opened drains here
    w0 = time.monotonic()
    c0 = me.cpu_times()
    th0 = {t.id: t.user_time + t.system_time for t in me.threads()}
    time.sleep(duration)
    w1 = time.monotonic()
    c1 = me.cpu_times()
    th1 = {t.id: t.user_time + t.system_time for t in me.threads()}
    names = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
    sup.stop()
    per_thread: dict[str, float] = {}
    for tid, v in th1.items():
        name = names.get(tid, "native")
        per_thread[name] = per_thread.get(name, 0.0) + v - th0.get(tid, 0.0)
    return (c1.user + c1.system) - (c0.user + c0.system), per_thread, sup, (w0, w1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nodes", type=int, default=17, help="simulated nodes (default 17, a full body)")
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds per phase (default 60)")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring (default 3)")
    p.add_argument("--out", metavar="DIR", default="bench-out", help="folder for bench_lsl.json (default bench-out)")
    p.add_argument("--lan", action="store_true", help="keep the environment's LSL configuration (may announce "
                   "streams on the network) instead of a loopback-only one")
    p.add_argument("--consume", nargs=3, metavar=("HOST", "NODES", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.consume:
        host, nodes, out = args.consume
        consume(host, nodes.split(","), out)
        return 0
    if not args.lan:
        use_loopback_config()

    import numpy as np

    from bench_load import NODES_PER_SERVER, node_specs, serve_child
    from hmcs_daemon import config
    from hmcs_daemon.sinks.lsl_sink import lsl_sink_from_config

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    # the simulated nodes (bench_load's: each on its own clock, up to 0.5 % off, delivering in bursts),
    # started afresh for each phase so that no backlog from the previous one is waiting in the ptys
    specs = node_specs(args.nodes)
    ctx = mp.get_context("spawn")

    def start_servers():
        servers, urls = [], {}
        for k in range(0, len(specs), NODES_PER_SERVER):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=serve_child, args=(child, specs[k:k + NODES_PER_SERVER], 1 + k), daemon=True)
            proc.start()
            servers.append((proc, parent))
        for _, parent in servers:
            urls.update(parent.recv())
        return servers, urls

    def stop_servers(servers) -> None:
        for proc, parent in servers:
            parent.send("stop")
            proc.join(10)
    text = '[filter]\nname = "ahf"\n' + "".join(
        f'[[nodes]]\nname = "{name}"\ntransport = "sim://{role}?scenario={scenario}"\nnode_id = {node_id}\n'
        for name, node_id, scenario, role in specs)
    cfg = config.loads(text, source="<bench>")
    names = [n.name for n in cfg.nodes]
    host = f"bench{os.getpid()}"
    load0 = os.getloadavg()
    print(f"load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} (2 cores)", flush=True)

    # phase 1: without LSL
    base_log = arrival_log()
    servers, urls = start_servers()
    cpu_base, _, sup_base, _ = phase(cfg, urls, [base_log], args.duration, args.warmup)
    stop_servers(servers)

    # phase 2: with LSL; the consumer subscribes first
    sink = lsl_sink_from_config(cfg, host=host, samples=False, replay=False)
    npz = out_dir / "bench_lsl_consumer.npz"
    cons_log = open(out_dir / "bench_lsl_consumer.log", "w")  # liblsl's own messages
    cons = subprocess.Popen([sys.executable, __file__, "--consume", host, ",".join(names), str(npz)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=cons_log, text=True)
    if cons.stdout.readline().strip() != "ready":
        raise SystemExit("consumer did not start")
    log = arrival_log()
    servers, urls = start_servers()
    cpu_lsl, threads, sup, (w0, w1) = phase(cfg, urls, [sink, log], args.duration, args.warmup)
    cons.stdin.close()
    cons.wait(timeout=60)
    stop_servers(servers)
    shed = sum(o.shed for o in sup.output_status() if o.name == sink.name)
    load1 = os.getloadavg()

    got = np.load(npz)
    lat, lost, pushed_total, received_total = [], {}, 0, 0
    for n in names:
        ts, recv = got[f"{n}.ts"], got[f"{n}.recv"]
        arrival = {sink.clock.to_lsl(tm): ta for tm, ta in log.rows.get(n, [])}
        for t, r in zip(ts, recv):
            ta = arrival.get(float(t))
            if ta is not None and w0 <= ta < w1:  # samples that arrived in the measured window
                lat.append(r - sink.clock.to_lsl(ta))
        pushed = sink.pushed[n]
        lost[n] = pushed - len(ts)
        pushed_total += pushed
        received_total += len(ts)
    lat_ms = np.array(lat) * 1e3
    samples_per_s = sum(1 for v in log.rows.values() for _, ta in v if w0 <= ta < w1) / args.duration
    extra_cpu = (cpu_lsl - cpu_base) / args.duration
    out_thread = threads.get("hmcs-out-LslSink", 0.0) / args.duration
    daemon_losses = {k: nh.drops + int(nh.last_counters.get("lost", 0)) for k, nh in sup.node_health.items()}
    result = {
        "nodes": args.nodes, "duration_s": args.duration, "load_before": load0, "load_after": load1,
        "latency_ms": {"median": float(np.median(lat_ms)), "p99": float(np.percentile(lat_ms, 99)),
                       "max": float(np.max(lat_ms)), "n": int(len(lat_ms))},
        "cpu_share_per_node_total": extra_cpu / args.nodes,
        "cpu_share_per_node_output_thread": out_thread / args.nodes,
        "cpu_us_per_sample": extra_cpu / max(samples_per_s, 1e-9) * 1e6,
        "cpu_share_without_lsl": cpu_base / args.duration, "cpu_share_with_lsl": cpu_lsl / args.duration,
        "pushed": pushed_total, "received": received_total, "lost_in_lsl": int(sum(lost.values())),
        "lost_before_lsl": int(sum(daemon_losses.values())), "output_shed": int(shed),
    }
    (out_dir / "bench_lsl.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    print(f"{args.nodes} nodes, {args.duration:g} s per phase; daemon CPU {cpu_base / args.duration:.1%} of a core "
          f"without LSL, {cpu_lsl / args.duration:.1%} with it")
    print(f"LSL output CPU: {extra_cpu / args.nodes:.2%} of a core per node ({result['cpu_us_per_sample']:.0f} us per "
          f"sample; the output thread alone {out_thread / args.nodes:.2%} per node)")
    print(f"latency arrival -> inlet: median {result['latency_ms']['median']:.2f} ms, p99 "
          f"{result['latency_ms']['p99']:.2f} ms, max {result['latency_ms']['max']:.1f} ms "
          f"({len(lat_ms)} samples)")
    print(f"samples: {pushed_total} pushed, {received_total} received, {result['lost_in_lsl']} lost in LSL; "
          f"{result['lost_before_lsl']} lost before the output (drops, sequence gaps); "
          f"{result['output_shed']} shed by the output")
    top = sorted(threads.items(), key=lambda kv: -kv[1])[:6]
    print("daemon threads with LSL (share of a core): " + ", ".join(f"{k} {v / args.duration:.1%}" for k, v in top))
    result["threads_with_lsl"] = {k: v / args.duration for k, v in threads.items()}
    (out_dir / "bench_lsl.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"written: {out_dir / 'bench_lsl.json'}")
    return 0 if result["lost_in_lsl"] == 0 and shed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
