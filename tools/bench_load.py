"""Load benchmark: many independently clocked nodes at 100 Hz through pseudo-terminals into the daemon.

    python3 tools/bench_load.py [--nodes 17] [--duration 60] [--rerun save|live|off] [--subjects K]
                                [--read-pass-ms MS] [--latency-from-write] [--live-series-period S]
                                [--soak [--rss-every S] [--rss-log FILE] [--file-manifest]
                                        [--mem-log FILE] [--heap-trim-period S] [--trim-every S]]
                                [--out DIR]

The nodes are served by child processes (their cost is not counted) on ptys, as Bluetooth nodes appear
on /dev/rfcommN, and they are not in lock-step: each has its own phase, its own crystal off nominal by
up to +-0.5 % (it sends at 100 / (1 + e) Hz while its device clock counts 10 ms per frame), and its
frames arrive in Bluetooth-like bursts (a write every 5-45 ms, and about once in 50 writes a stall of
0.1-0.3 s). This process runs the daemon as ``hmcs run`` does: the serial transport, the frame decoder,
one AHF per node, the status figures every second, and the Rerun output (``save``: an .rrd file, the
default; ``live``: a gRPC server on 127.0.0.1 with no viewer attached; ``off``: none).
``--read-pass-ms`` sets the shared I/O thread's pass spacing (``[daemon] read_pass_s``, 5 ms).

Printed (and written as JSON to ``--out``, default ``bench-results/``; nothing tracked is rewritten):
- the load average before and after (other work on the machine inflates the latency figures; CPU
  time is that of this process only).
- frames: sent by the nodes, fused, and lost (sequence gaps, queue drops, CRC errors, frames a node
  could not write because the reader lagged); rows the Rerun output did not write.
- CPU: user+system time of this process from /proc over the measured wall time, as a share of one
  core, and per thread (threads Python did not start, Rerun's own, are "native"; with one fusion
  worker, the default, the fusion is in the ``hmcs-io`` line: that thread fuses its passes itself), with
  each thread's voluntary and involuntary context switches a second (/proc/self/task/*/status: the
  wake-ups; the I/O thread's voluntary ones are its passes).
- latency from a frame's arrival (when the read that completed it returned) to "handed to sinks"
  (every sink's ``handle`` returned) and to "sent to Rerun" (the ``send_columns`` call carrying its
  orientation returned: for a file at most its period later; a live view writes every node's newest
  orientation after each read pass, and its figure covers every row it carried in the window). A live
  view also prints, per write, the time from its oldest rows' queueing (the pass handing them over) to
  the call's return: the part of the latency the live output adds, and how many rows were behind a
  newer row of their node in the same pass (in each node's own entity, not drawn in the 3D view).
- ``--latency-from-write``: also from a frame's write by its node (the bytes' arrival in the kernel, so
  the wait for the next pass is in it) to handed to sinks, for the frames of the compiled read pass.
- the .rrd's size per node-minute.
- ``--soak``: the resident memory every ``--rss-every`` seconds (10 s), printed and, with ``--rss-log
  FILE``, appended to FILE as it goes (elapsed s, RSS MiB, 1-minute load average, rows the Rerun file
  output wrote, its chunks so far); its change after the first minute. ``--file-manifest`` saves with
  the SDK's chunk manifest in the footer, whose memory grows with every chunk (the default is without).
  ``--mem-log FILE``: at every sample, where the memory is, appended to FILE (``rerun_mem_probe.mem_detail``:
  resident MiB of glibc's main heap, its per-thread heaps, mimalloc's arenas (the Rerun SDK's), other
  anonymous and file mappings; threads; glibc's bytes in use and free; Python's allocated blocks);
  reading ``/proc/self/smaps`` costs the main thread about 2 MiB of its heap, so compare RSS with and
  without it, not across. ``--heap-trim-period S`` sets the file output's
  (0: never; ``sinks/rerun/heap.py``). ``--trim-every S`` calls glibc's ``malloc_trim(0)`` from the main thread every
  S seconds and prints what it gave back (the file output already does every 10 s:
  ``sinks/rerun/heap.py``).
Targets: 17 nodes saving under 10 % of one core, without Rerun under 5 %, 100 nodes under 50 % with
no frame lost, p99 of arrival to handed to sinks under 10 ms, at most 1.2 MB per node-minute.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import multiprocessing as mp
import os
import random
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TARGETS = {17: 0.10, 100: 0.50}  # share of one core with Rerun saving
NO_RERUN_TARGET = 0.05
P99_TARGET_MS = 10.0
MB_PER_NODE_MINUTE = 1.2
CLOCK_ERROR = 0.005  # +-0.5 %: an Arduino's ceramic resonator
NODES_PER_SERVER = 25

#: (scenario, role) pairs the nodes cycle through
ROLES = [("arm_swing", "upper_arm"), ("arm_swing", "forearm"), ("slow_rotation", "node"), ("sudden", "node"),
         ("static", "node")]


def node_specs(n: int) -> list[tuple[str, int, str, str]]:
    """``(name, node_id, scenario, role)`` of ``n`` nodes."""
    return [(f"node{i:03d}", (i % 250) + 1, *ROLES[i % len(ROLES)]) for i in range(n)]


# ------------------------------------------------------------------------------ the nodes (children)
def serve_child(conn, specs: list, seed: int) -> None:
    """Serve ``specs`` on ptys, each node on its own clock and delivering in bursts; report URLs, then
    stats when asked ("mark", "end"), every frame's write time on "writes", stop on "stop"."""
    import tty
    from array import array
    from collections import deque

    from hmcs_daemon.simulator.recording import encode_frame
    from hmcs_daemon.simulator.scenarios import simulate

    rng = random.Random(seed)
    runs: dict = {}
    nodes = []
    for name, node_id, scenario, role in specs:
        if scenario not in runs:
            runs[scenario] = simulate(scenario, duration=60.0, seed=0, rate=100.0)
        trace = runs[scenario].nodes.get(role) or next(iter(runs[scenario].nodes.values()))
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        nodes.append({
            "name": name, "id": node_id, "trace": trace, "master": master, "slave": slave,
            "url": os.ttyname(slave), "period": 0.01 * (1.0 + rng.uniform(-CLOCK_ERROR, CLOCK_ERROR)),
            "phase": rng.uniform(0.0, 0.01), "k": 0, "pending": bytearray(), "frames": 0, "dropped": 0,
            # frame k's write time (time.monotonic when the write that ended it returned; NaN: never
            # written), and the byte offsets where the frames still pending end
            "written": array("d"), "ends": deque(), "sent": 0, "made": 0,
        })
    conn.send({n["name"]: n["url"] for n in nodes})
    t0 = time.monotonic() + 0.5
    heap = [(t0 + n["phase"], i) for i, n in enumerate(nodes)]
    heapq.heapify(heap)
    stop = threading.Event()

    def control() -> None:
        while True:
            msg = conn.recv()
            if msg == "stop":
                stop.set()
                return
            if msg == "writes":
                conn.send({n["name"]: n["written"].tobytes() for n in nodes})
                continue
            conn.send({n["name"]: {"frames": n["frames"], "dropped_frames": n["dropped"]} for n in nodes})

    threading.Thread(target=control, daemon=True).start()
    while not stop.is_set():
        when, i = heap[0]
        wait = when - time.monotonic()
        if wait > 0:
            stop.wait(min(wait, 0.05))
            continue
        heapq.heappop(heap)
        n = nodes[i]
        now = time.monotonic()
        tr = n["trace"]
        # every frame the node has produced by now (its own, slightly wrong, clock)
        while t0 + n["phase"] + n["k"] * n["period"] <= now:
            k = n["k"]
            data = encode_frame(tr, k % len(tr), seq=k & 0xFFFF, t_dev_us=(int(tr.t_dev_us[0]) + k * 10_000)
                                & 0xFFFFFFFF, node_id=n["id"])
            n["pending"] += data
            n["made"] += len(data)
            n["ends"].append(n["made"])
            n["k"] = k + 1
            n["frames"] += 1
        if n["pending"]:
            try:
                sent = os.write(n["master"], n["pending"])
                del n["pending"][:sent]
                n["sent"] += sent
            except BlockingIOError:
                pass
            t_w = time.monotonic()
            ends = n["ends"]
            while ends and ends[0] <= n["sent"]:
                ends.popleft()
                n["written"].append(t_w)
            if len(n["pending"]) > 64_000:  # a real node's buffer would overflow: count what it loses
                n["dropped"] += len(n["pending"]) // 40
                n["sent"] += len(n["pending"])
                n["pending"].clear()
                while ends and ends[0] <= n["sent"]:
                    ends.popleft()
                    n["written"].append(math.nan)
        gap = rng.uniform(0.1, 0.3) if rng.random() < 0.02 else rng.uniform(0.005, 0.045)
        heapq.heappush(heap, (now + gap, i))
    for n in nodes:
        os.close(n["master"])
        os.close(n["slave"])


# ------------------------------------------------------------------------------ measuring
def proc_cpu() -> float:
    """User + system seconds of this process (all threads), from /proc/self/stat."""
    return sum(proc_cpu_split())


def proc_cpu_split() -> tuple[float, float]:
    """(user, system) seconds of this process (all threads), from /proc/self/stat."""
    fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tick, int(fields[12]) / tick


def thread_cpu() -> dict[int, float]:
    """Thread id -> user + system seconds, from /proc/self/task/*/stat."""
    out = {}
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path("/proc/self/task").iterdir():
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(task.name)] = (int(fields[11]) + int(fields[12])) / tick
    return out


def thread_switches() -> dict[int, tuple[int, int]]:
    """Thread id -> (voluntary, involuntary) context switches, from /proc/self/task/*/status."""
    out = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            text = (task / "status").read_text()
        except OSError:
            continue
        vol = invol = 0
        for line in text.splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                vol = int(line.split()[1])
            elif line.startswith("nonvoluntary_ctxt_switches:"):
                invol = int(line.split()[1])
        out[int(task.name)] = (vol, invol)
    return out


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class LatencyHistogram:
    """Latencies counted in 4 000 log-spaced bins from 1 us to 1000 s (0.5 % wide): fixed memory however
    long the run (a list of every value would grow by about 3 MiB a minute for 17 nodes and show up
    in the soak's figures as if the daemon leaked)."""

    def __init__(self) -> None:
        import numpy as np

        self.edges = np.logspace(-6, 3, 4001)
        self.counts = np.zeros(4000, dtype=np.int64)
        self.n = 0

    def add(self, values) -> None:
        import numpy as np

        v = np.clip(np.asarray(values, dtype=float), 1e-6, 999.0)
        self.counts += np.histogram(v, self.edges)[0]
        self.n += len(v)

    def percentile_ms(self, p: float) -> float:
        import numpy as np

        if self.n == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(self.counts), p / 100.0 * self.n))
        return float(np.sqrt(self.edges[k] * self.edges[min(k + 1, 4000)]) * 1e3)


def percentiles(values) -> tuple[float, float]:
    import numpy as np

    if isinstance(values, LatencyHistogram):
        return values.percentile_ms(50), values.percentile_ms(99)
    if len(values) == 0:
        return float("nan"), float("nan")
    v = np.asarray(values, dtype=float) * 1e3
    return float(np.median(v)), float(np.percentile(v, 99))


class WriteLatencyProbe:
    """Notes, for every chunk the compiled read pass fused, its node, first sequence number, frames and
    when they were handed to the sinks (wrapping ``settle``, the pass's last step); with the nodes'
    write times of every frame that gives the latency from the bytes' arrival in the kernel, which the
    daemon's own figure (from the read that completed a frame) does not see: the wait for the next pass."""

    def __init__(self, sup, names: list[str]) -> None:
        from array import array

        self.index = {name: i for i, name in enumerate(names)}
        self.names = names
        self.node, self.seq0, self.count, self.when = array("i"), array("i"), array("i"), array("d")
        self.active = True
        real = sup.read_pass_compiled
        if real is None:
            print("  (no compiled read pass: --latency-from-write measures nothing)")
            return
        probe = self

        class Wrapped:
            read_pass = real.read_pass
            serve = getattr(real, "serve", None)  # the compiled passes call this class's settle

            @staticmethod
            def settle(done, now):
                real.settle(done, now)
                if now is not None and probe.active:
                    for nh, frames, _ in done:
                        probe.node.append(probe.index[nh.name])
                        probe.seq0.append(frames.seq[0])
                        probe.count.append(frames.n)
                        probe.when.append(now)

        sup.read_pass_compiled = Wrapped

    def latencies(self, written: dict, t0: float, t1: float):
        """Seconds from each frame's write to its hand-over, for hand-overs between ``t0`` and ``t1``."""
        import numpy as np

        node, seq0 = np.frombuffer(self.node, np.int32), np.frombuffer(self.seq0, np.int32)
        count, when = np.frombuffer(self.count, np.int32), np.frombuffer(self.when, np.float64)
        out = []
        for i, name in enumerate(self.names):
            w = np.frombuffer(written.get(name, b""), np.float64)
            sel = node == i
            s0, c, t = seq0[sel], count[sel], when[sel]
            if not len(s0) or not len(w):
                continue
            # the frame index k from the 16-bit sequence number: the chunks come in order, k only grows
            steps = np.diff(s0, prepend=s0[0]) % 65536
            k0 = s0[0] + np.cumsum(steps)
            for kk, cc, tt in zip(k0, c, t):
                if t0 <= tt <= t1:
                    k = np.arange(kk, kk + cc)
                    k = k[k < len(w)]
                    out.append(tt - w[k])
        v = np.concatenate(out) if out else np.zeros(0)
        return v[np.isfinite(v)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nodes", type=int, default=17, help="simulated nodes (default 17, a full body)")
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds (default 60)")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds before measuring (default 5)")
    p.add_argument("--rerun", choices=("save", "live", "off"), default="save",
                   help="the Rerun output: an .rrd file (default), a gRPC server with no viewer, or none")
    p.add_argument("--no-rerun", dest="rerun", action="store_const", const="off", help="same as --rerun off")
    p.add_argument("--read-pass-ms", type=float, default=None,
                   help="least milliseconds between two passes of the shared I/O thread (default: the daemon's)")
    p.add_argument("--subjects", type=int, default=1, help="spread the nodes over this many subjects (paths)")
    p.add_argument("--save", metavar="PATH", help="keep the .rrd here (default: a temporary file)")
    p.add_argument("--fusion-threads", type=int, default=1, help="fusion worker threads (default 1)")
    p.add_argument("--soak", action="store_true", help="report resident memory as it goes (use a long --duration)")
    p.add_argument("--rss-every", type=float, default=10.0, help="seconds between two memory samples (default 10)")
    p.add_argument("--rss-log", metavar="FILE", help="append every memory sample to FILE as it is taken")
    p.add_argument("--mem-log", metavar="FILE",
                   help="append, at every memory sample, where the memory is (mappings by kind, glibc in use / "
                        "free, Python blocks, threads) to FILE")
    p.add_argument("--heap-trim-period", type=float, default=None, metavar="S",
                   help="the file output's least seconds between two returns of free heap pages "
                        "(default: the output's, 10; 0: never, as before)")
    p.add_argument("--trim-every", type=float, default=0.0, metavar="S",
                   help="call glibc's malloc_trim(0) every S seconds (0: never) and print what it gave back")
    p.add_argument("--file-manifest", action="store_true",
                   help="save with the chunk manifest in the footer (memory grows by about 1 KiB per chunk)")
    p.add_argument("--live-series-period", type=float, default=None, metavar="S",
                   help="with --rerun live: seconds between two writes of each node's series (the sink's default, 1 s)")
    p.add_argument("--latency-from-write", action="store_true",
                   help="also measure the latency from the node's write (the bytes' arrival in the kernel) to handed "
                        "to sinks: the nodes note every frame's write time and the read pass notes when each chunk "
                        "was handed on (a Python call per pass: its CPU figure is not this run's to quote)")
    p.add_argument("--seed", type=int, default=1, help="seed of the nodes' clocks, phases and bursts")
    p.add_argument("--out", metavar="DIR", default="bench-results", help="folder for the JSON result")
    args = p.parse_args(argv)
    if args.nodes < 1 or args.subjects < 1:
        p.error("--nodes and --subjects must be at least 1")
    rss_log = None
    if args.rss_log:  # opened before any node starts, so a path that cannot be written fails at once
        try:
            Path(args.rss_log).parent.mkdir(parents=True, exist_ok=True)
            rss_log = open(args.rss_log, "a", buffering=1)
        except OSError as e:
            p.error(f"--rss-log {args.rss_log}: {e.strerror}")

    from hmcs_daemon import config
    from hmcs_daemon.pipeline import pipeline_from_config
    from hmcs_daemon.supervisor import Supervisor, links_from_config

    specs = node_specs(args.nodes)
    ctx = mp.get_context("spawn")
    servers = []
    urls: dict[str, str] = {}
    for k in range(0, len(specs), NODES_PER_SERVER):
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=serve_child, args=(child, specs[k:k + NODES_PER_SERVER], args.seed + k), daemon=True)
        proc.start()
        servers.append((proc, parent))
    for _, parent in servers:
        urls.update(parent.recv())

    text = '[filter]\nname = "ahf"\n' + "".join(
        f'[[nodes]]\nname = "{name}"\ntransport = "sim://{role}?scenario={scenario}"\nnode_id = {node_id}\n'
        for name, node_id, scenario, role in specs)
    cfg = config.loads(text, source="<bench>")
    pipes = {n.name: pipeline_from_config(n, cfg) for n in cfg.nodes}
    sinks = []
    tmp = None
    rrd = None
    if args.rerun != "off":
        from hmcs_daemon.sinks.rerun import EntityLayout, RerunSink, free_port

        subjects = {name: f"s{i % args.subjects}" for i, (name, *_) in enumerate(specs)} if args.subjects > 1 else {}
        layout = EntityLayout(subjects=subjects)
        if args.rerun == "save":
            if args.save:
                rrd = Path(args.save)
            else:
                tmp = tempfile.TemporaryDirectory(prefix="hmcs-bench-")
                rrd = Path(tmp.name) / "bench.rrd"
            sinks.append(RerunSink(save=rrd, nodes=list(pipes), layout=layout, file_manifest=args.file_manifest))
            if args.heap_trim_period is not None:
                sinks[-1].file.trim_period = args.heap_trim_period
        else:
            extra = {} if args.live_series_period is None else {"live_series_period": args.live_series_period}
            sinks.append(RerunSink(serve=free_port(), nodes=list(pipes), layout=layout, **extra))
    d = cfg.daemon  # the daemon's own defaults (watchdog, queues), as `hmcs run` uses them
    sup = Supervisor(links_from_config(cfg, urls), pipes, sinks, queue_size=d.queue_size, watchdog_s=d.watchdog_s,
                     backoff_initial_s=d.backoff_initial_s, backoff_max_s=d.backoff_max_s,
                     fusion_threads=args.fusion_threads,
                     read_pass_s=d.read_pass_s if args.read_pass_ms is None else args.read_pass_ms / 1e3)
    probe = WriteLatencyProbe(sup, list(pipes)) if args.latency_from_write else None
    load0 = os.getloadavg()
    t_start = time.monotonic()
    sup.start()
    time.sleep(args.warmup)

    def ask() -> dict:
        out: dict = {}
        for _, parent in servers:
            parent.send("stats")
        for _, parent in servers:
            out.update(parent.recv())
        return out

    for nh in sup.node_health.values():
        nh.latencies.clear()
    live_out = getattr(sinks[0], "live", None) if sinks else None
    if live_out is not None:  # the whole window's figures, not only the latest 20 000 rows
        import collections

        live_out.latency = collections.deque(maxlen=10_000_000)
        live_out.queue_wait = collections.deque(maxlen=10_000_000)
    sent0 = ask()
    out0 = {k: nh.outputs for k, nh in sup.node_health.items()}
    lost0 = {k: int(nh.last_counters.get("lost", 0)) for k, nh in sup.node_health.items()}
    drops0 = {k: nh.drops for k, nh in sup.node_health.items()}
    (us0, sy0), th0, sw0, w0 = proc_cpu_split(), thread_cpu(), thread_switches(), time.monotonic()
    cpu0 = us0 + sy0
    lat_all = LatencyHistogram()
    rss: list[tuple[float, float]] = []
    next_rss = args.rss_every
    if rss_log is not None:
        rss_log.write(f"# bench_load --nodes {args.nodes} --rerun {args.rerun} --duration {args.duration:g}"
                      f"{' --file-manifest' if args.file_manifest else ''}; started {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
                      "# elapsed_s rss_mib loadavg_1min rerun_rows_written rerun_chunks\n")

    def sample(el: float) -> None:
        rss.append((el, rss_mib()))
        if args.soak:
            print(f"  soak: {el:7.0f} s  RSS {rss[-1][1]:.1f} MiB", flush=True)
        if rss_log is not None:
            st = sinks[0].file.stats() if sinks and getattr(sinks[0], "file", None) is not None else {}
            rss_log.write(f"{el:.0f} {rss[-1][1]:.1f} {os.getloadavg()[0]:.2f} {st.get('written', '-')} "
                          f"{st.get('chunks', '-')}\n")

    mem_log = open(args.mem_log, "a", buffering=1) if args.mem_log else None

    def mem_sample(el: float) -> None:
        from tools.rerun_mem_probe import mem_detail

        rss_now = rss_mib()  # before reading smaps (that costs the main thread's heap about 2 MiB)
        md = mem_detail()
        if el == 0.0:
            mem_log.write("# elapsed_s rss_mib " + " ".join(md) + "\n")
        mem_log.write(f"{el:.0f} {rss_now:.1f} " + " ".join(f"{v:.2f}" for v in md.values()) + "\n")

    trims = [0, 0.0, 0.0]  # calls, MiB of RSS given back, CPU seconds spent
    next_trim = args.trim_every

    def trim() -> None:
        from hmcs_daemon.sinks.rerun.heap import release_free_heap

        r0, c0 = rss_mib(), time.thread_time()
        if not release_free_heap(0.0):  # period 0: now (nothing without glibc's malloc_trim)
            return
        trims[0] += 1
        trims[1] += r0 - rss_mib()
        trims[2] += time.thread_time() - c0

    faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    sample(0.0)
    if mem_log is not None:
        mem_sample(0.0)
    while time.monotonic() - w0 < args.duration:
        time.sleep(min(1.0, max(0.0, args.duration - (time.monotonic() - w0))))
        sup.status()  # what `hmcs run` does every status period (its latency figures cost CPU too)
        sup.output_status()
        # every node's latencies of the second, counted in one call: the bench's own work is in this
        # process's CPU figure too
        batch = []
        for nh in sup.node_health.values():
            pop = nh.latencies.popleft
            for _ in range(len(nh.latencies)):
                batch.append(pop())
        lat_all.add(batch)
        el = time.monotonic() - w0
        if args.trim_every and el >= next_trim:
            trim()
            next_trim += args.trim_every
        if el >= next_rss:
            sample(el)
            if mem_log is not None:
                mem_sample(el)
            next_rss += args.rss_every
    wall = time.monotonic() - w0
    (us1, sy1), th1, sw1 = proc_cpu_split(), thread_cpu(), thread_switches()
    cpu1 = us1 + sy1
    # what the nodes had sent by the end of the window first, then what was fused of it: read the other
    # way round, the frames written during the round trip to the node processes showed as a backlog.
    # Frames of the window's last moment are still on their way (the read pass's spacing and the
    # pipes), so the fused count is taken once it reaches the sent one, or after 1 s at most.
    sent1 = ask()
    sent_total = sum(sent1[k]["frames"] - sent0[k]["frames"] for k in sent1)
    settle_end = time.monotonic() + 1.0
    while True:
        out1 = {k: nh.outputs for k, nh in sup.node_health.items()}
        if sum(out1[k] - out0[k] for k in out1) >= sent_total or time.monotonic() >= settle_end:
            break
        time.sleep(0.01)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0
    names = {t.native_id: t.name for t in threading.enumerate()}
    rr_lat = sinks[0].latencies() if sinks else []  # a file output keeps the latest 20 000 rows
    rr_wait = list(live_out.queue_wait) if live_out is not None else []
    load1 = os.getloadavg()
    written: dict = {}
    if probe is not None:
        probe.active = False
        for _, parent in servers:
            parent.send("writes")
        for _, parent in servers:
            written.update(parent.recv())
    sup.stop()
    rr_stats = sinks[0].stats() if sinks else {}
    for proc, parent in servers:
        parent.send("stop")
        proc.join(10)

    cpu = (cpu1 - cpu0) / wall
    sent = sum(sent1[k]["frames"] - sent0[k]["frames"] for k in sent1)
    fused = sum(out1[k] - out0[k] for k in out1)
    lost = sum(int(nh.last_counters.get("lost", 0)) - lost0[k] for k, nh in sup.node_health.items())
    drops = sum(nh.drops - drops0[k] for k, nh in sup.node_health.items())
    crc = sum(lh.decoder_stats.get("crc_errors", 0) for lh in sup.link_health.values())
    unsent = sum(sent1[k]["dropped_frames"] - sent0[k]["dropped_frames"] for k in sent1)
    # frames the daemon had not fused by the end of the window: a backlog (it fell behind) unless tiny;
    # frames sent just before the window and fused in it make it a few below 0 (printed as 0)
    behind = sent - fused - lost - drops
    kept_up = behind <= max(50, 0.002 * sent)
    no_loss = lost == drops == crc == unsent == 0 and kept_up
    med, p99 = percentiles(lat_all)
    rr_med, rr_p99 = percentiles(rr_lat)
    q_med, q_p99 = percentiles(rr_wait)
    w_lat = probe.latencies(written, w0, w0 + wall) if probe is not None else None
    w_med, w_p99 = percentiles(w_lat) if w_lat is not None else (float("nan"), float("nan"))
    size = rrd.stat().st_size if rrd is not None and rrd.exists() else None
    run_min = (time.monotonic() - t_start) / 60.0
    target = (NO_RERUN_TARGET if args.nodes == 17 else None) if args.rerun == "off" else TARGETS.get(args.nodes)

    print(f"bench_load: {args.nodes} independently clocked nodes at 100 Hz (+-{CLOCK_ERROR * 100:g} %, bursts) "
          f"through ptys, {wall:.1f} s measured; Rerun: {args.rerun}; subjects {args.subjects}")
    print(f"  load average before {load0[0]:.2f}, after {load1[0]:.2f} (1 min; {os.cpu_count()} CPUs)")
    print(f"  frames: sent {sent}, fused {fused} ({fused / wall:.0f}/s), lost {lost}, queue drops {drops}, "
          f"crc errors {crc}, unsent by the nodes (reader lagged) {unsent}, not fused by the end {max(0, behind)}; "
          f"kept up and no frame lost: {'yes' if no_loss else 'NO'}")
    if rr_stats:
        print(f"  Rerun: rows not written {rr_stats['dropped']}, errors {rr_stats['errors']}")
    ratio = f", ratio {cpu / target:.2f} against {target * 100:g} %" if target else ""
    print(f"  CPU: {cpu * 100:.1f} % of one core{ratio} (user {(us1 - us0) / wall * 100:.1f}, "
          f"system {(sy1 - sy0) / wall * 100:.1f})")
    per: dict[str, float] = {}
    switches: dict[str, list[int]] = {}  # thread (group) -> [voluntary, involuntary] context switches
    for tid, t1 in th1.items():
        name = names.get(tid, "native (rerun, etc.)")
        key = name.rsplit("-", 1)[0] + "-*" if name.startswith(("hmcs-read-", "hmcs-fuse-")) else name
        per[key] = per.get(key, 0.0) + t1 - th0.get(tid, 0.0)
        v1, i1 = sw1.get(tid, (0, 0))
        v0, i0 = sw0.get(tid, (0, 0))
        sw = switches.setdefault(key, [0, 0])
        sw[0] += v1 - v0
        sw[1] += i1 - i0
    print("    thread                    CPU      context switches/s (voluntary, involuntary)")
    for key, d in sorted(per.items(), key=lambda kv: -kv[1]):
        vol, invol = switches.get(key, (0, 0))
        if d / wall >= 0.001 or (vol + invol) / wall >= 1.0:
            print(f"    {key:<24} {d / wall * 100:6.1f} %   {vol / wall:8.1f} {invol / wall:8.1f}")
    print(f"  latency arrival -> handed to sinks: median {med:.2f} ms, p99 {p99:.2f} ms, n={lat_all.n} "
          f"(target p99 < {P99_TARGET_MS:g} ms, ratio {p99 / P99_TARGET_MS:.2f})")
    if w_lat is not None:
        print(f"  latency node's write (arrival in the kernel) -> handed to sinks: median {w_med:.2f} ms, p99 "
              f"{w_p99:.2f} ms, n={len(w_lat)} (target p99 < {P99_TARGET_MS:g} ms, ratio {w_p99 / P99_TARGET_MS:.2f}; "
              f"frames of the compiled read pass)")
    if len(rr_lat):
        what = f"{len(rr_lat)} rows" if live_out is not None else f"latest {len(rr_lat)} rows"
        print(f"  latency arrival -> orientation sent to Rerun ({what}): median {rr_med:.2f} ms, "
              f"p99 {rr_p99:.2f} ms" + (f" (target p99 < {P99_TARGET_MS:g} ms, ratio {rr_p99 / P99_TARGET_MS:.2f})"
                                        if live_out is not None else ""))
    if rr_wait:
        poses = live_out.writer.poses if live_out.writer is not None else None
        extra = "" if poses is None else (f"; since the start {poses.calls} calls carried {poses.rows} rows, {poses.behind} rows "
                                          "behind a newer one of their node in the same pass (not drawn in 3D)")
        print(f"  live view: handed to its queue -> sent, per write ({len(rr_wait)}): median {q_med:.2f} ms, "
              f"p99 {q_p99:.2f} ms{extra}")
    per_nm = None
    if size is not None:
        per_nm = size / 1e6 / (args.nodes * run_min)
        print(f"  .rrd: {size / 1e6:.1f} MB, {per_nm:.2f} MB per node-minute (target {MB_PER_NODE_MINUTE})")
    if len(rss) > 1:
        after = [r for t, r in rss if t >= 60.0] or [rss[-1][1]]
        print(f"  RSS: {rss[0][1]:.1f} MiB at start, {after[0]:.1f} after the first minute, {rss[-1][1]:.1f} at "
              f"the end ({rss[-1][1] - after[0]:+.1f} MiB since the first minute; max-min {max(after) - min(after):.1f})")
    print(f"  minor page faults: {faults / wall:.0f}/s")
    file_out = getattr(sinks[0], "file", None) if sinks else None
    if file_out is not None:
        print(f"  the file output returned free heap pages {file_out.trims} times "
              f"(at most every {file_out.trim_period:g} s)")
    if trims[0]:
        print(f"  malloc_trim: {trims[0]} calls gave back {trims[1]:.1f} MiB of RSS in all, "
              f"{trims[2] * 1e3 / trims[0]:.2f} ms of CPU per call")
    result = {
        "nodes": args.nodes, "rerun": args.rerun, "subjects": args.subjects, "measured_s": round(wall, 1),
        "loadavg_before": load0[0], "loadavg_after": load1[0], "cpu_share": round(cpu, 4),
        "cpu_user_share": round((us1 - us0) / wall, 4), "cpu_system_share": round((sy1 - sy0) / wall, 4),
        "frames_sent": sent, "frames_fused": fused, "lost": lost, "queue_drops": drops, "crc_errors": crc,
        "unsent": unsent, "behind": behind, "rerun_not_written": rr_stats.get("dropped"), "latency_ms_median": round(med, 3),
        "latency_ms_p99": round(p99, 3), "rerun_latency_ms_median": round(rr_med, 3),
        "rerun_latency_ms_p99": round(rr_p99, 3), "live_queue_wait_ms_median": round(q_med, 3) if rr_wait else None,
        "live_queue_wait_ms_p99": round(q_p99, 3) if rr_wait else None,
        "write_latency_ms_median": None if w_lat is None else round(w_med, 3),
        "write_latency_ms_p99": None if w_lat is None else round(w_p99, 3),
        "rrd_mb_per_node_minute": None if per_nm is None else round(per_nm, 3), "rss_mib": rss,
    }
    result["minor_faults_per_s"] = round(faults / wall, 1)
    result["threads"] = {key: {"cpu_share": round(per[key] / wall, 4),
                               "voluntary_switches_per_s": round(switches[key][0] / wall, 1),
                               "involuntary_switches_per_s": round(switches[key][1] / wall, 1)} for key in per}
    if rss_log is not None:
        rss_log.write(f"# end: lost {lost}, queue drops {drops}, crc errors {crc}, unsent {unsent}, behind {behind}, "
                      f"Rerun rows not written {rr_stats.get('dropped')}, cpu {cpu * 100:.1f} %, "
                      f"load average {load0[0]:.2f} -> {load1[0]:.2f}, "
                      f"MB per node-minute {'-' if per_nm is None else f'{per_nm:.3f}'}\n")
        rss_log.close()
    if mem_log is not None:
        mem_log.close()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"bench_load-{args.nodes}-{args.rerun}{'-soak' if args.soak else ''}.json"
    out.write_text(json.dumps(result, indent=1))
    print(f"  written: {out}")
    if tmp is not None:
        tmp.cleanup()
    return 0 if no_loss else 1


if __name__ == "__main__":
    sys.exit(main())
