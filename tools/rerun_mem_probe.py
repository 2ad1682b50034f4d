"""Resident memory of a process saving an ``.rrd`` the way the daemon's Rerun file output does, at an
accelerated pace: one variable changed at a time, to find what grows.

    python3 tools/rerun_mem_probe.py [--nodes 17] [--minutes 15] [--pace 10] [--mode writer|plain|none]
                                     [--period 5] [--trim 0] [--batcher default|off] [--flush 0]
                                     [--static-every 0] [--entities-per-node 0] [--rotate 0]

Data: 60 s of simulated nodes (the ``ROLES`` of ``bench_load.py``) decoded and fused once by the
daemon's own pipeline, then replayed in a loop with shifted device times. Every ``--period`` seconds of
data the rows go out as the daemon's file output writes them:

- ``writer``: the daemon's ``EntityWriter`` (one chunk per entity and period, ``send_columns``);
- ``plain``: the public SDK only, no code of the daemon: ``rr.send_columns`` of ``Transform3D`` and
  ``Scalars`` columns of the same shapes for ``--entities-per-node`` entities per node (default 12), so a
  growth seen here is the SDK's;
- ``log``: ``rr.log`` of one ``Scalars`` row per sample for the same entities (the batcher makes the
  chunks);
- ``none``: the rows are built but nothing is sent (the baseline of this script itself).

``--pace`` is the ratio of data time to wall time. RSS (``VmRSS`` of ``/proc/self/status``) is printed
every simulated minute, with the chunk count and the file size; ``--trim K`` calls glibc's
``malloc_trim(0)`` every K simulated seconds; ``--rotate K`` starts a new file (a new recording stream)
every K simulated minutes. Run it with ``MALLOC_ARENA_MAX=2`` (or other glibc tunables) in the
environment to vary the allocator.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def malloc_stats() -> tuple[float, float]:
    """(bytes glibc holds in use, bytes it holds free) in MiB, from ``mallinfo2``."""

    class Mallinfo2(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in
                    ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
                     "fordblks", "keepcost")]

    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = Mallinfo2
    m = libc.mallinfo2()
    return (m.uordblks + m.hblkhd) / 2**20, m.fordblks / 2**20


def smaps_breakdown() -> dict[str, float]:
    """Resident MiB of this process by kind of mapping, from ``/proc/self/smaps``.

    ``heap``: glibc's main arena (``[heap]``); ``arenas``: glibc's per-thread arenas (anonymous
    mappings starting on a 64 MiB boundary, their committed part and the reserved rest making up 64
    MiB); ``mimalloc``: anonymous read-write reservations of 256 MiB or more (mimalloc's arenas: the
    Rerun SDK's Rust allocator); ``anon``: other anonymous mappings (pymalloc's arenas, large numpy
    buffers, jemalloc's (pyarrow), thread stacks); ``stack``: ``[stack]``; ``file``: mapped files (the
    interpreter, libraries). ``threads`` is the thread count."""
    out = {"heap": 0.0, "arenas": 0.0, "mimalloc": 0.0, "anon": 0.0, "stack": 0.0, "file": 0.0}
    maps: list[list] = []  # [start, end, perms, name, rss kB]
    cur = None
    # read line by line: the whole text of a process with many threads and mappings is MiBs, and
    # holding it (and its split) grew the very heap this measures by as much
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split(None, 5)
            if "-" in head[0] and len(head) >= 5 and not head[0].endswith(":"):
                lo, hi = (int(x, 16) for x in head[0].split("-"))
                cur = [lo, hi, head[1], head[5].rstrip("\n") if len(head) > 5 else "", 0]
                maps.append(cur)
            elif line.startswith("Rss:") and cur is not None:
                cur[4] = int(head[1])
    arena = 64 * 2**20
    i = 0
    while i < len(maps):
        lo, hi, perms, name, rss = maps[i]
        if name == "" and lo % arena == 0 and perms.startswith("rw"):
            # a glibc heap: the read-write part, then the reserved (---p) rest up to 64 MiB
            j, end, total = i, hi, rss
            while i + 1 < len(maps) and maps[i + 1][0] == end and maps[i + 1][3] == "" and end - lo < arena:
                i += 1
                end, total = maps[i][1], total + maps[i][4]
            if end - lo == arena:
                out["arenas"] += total / 1024
                i += 1
                continue
            i = j  # not a glibc heap: each mapping on its own
        mib = rss / 1024
        if name == "[heap]":
            out["heap"] += mib
        elif name.startswith("[stack"):
            out["stack"] += mib
        elif name == "" and perms.startswith("rw") and hi - lo >= 256 * 2**20:
            out["mimalloc"] += mib
        elif name == "" or name.startswith("["):
            out["anon"] += mib
        else:
            out["file"] += mib
        i += 1
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("Threads:"):
            out["threads"] = float(line.split()[1])
    return out


def mem_detail() -> dict[str, float]:
    """``smaps_breakdown()`` plus glibc's ``malloc_used`` / ``malloc_free`` (MiB, every arena) and
    Python's ``py_blocks`` (objects' memory blocks allocated, ``sys.getallocatedblocks``)."""
    out = smaps_breakdown()
    out["malloc_used"], out["malloc_free"] = malloc_stats()
    out["py_blocks"] = float(sys.getallocatedblocks())
    return out


def fused_rows(nodes: int, seconds: float = 60.0):
    """``{node: [NodeOutput, ...]}``: ``seconds`` of each node, fused by the daemon's pipeline."""
    from hmcs_daemon import config
    from hmcs_daemon.pipeline import pipeline_from_config
    from drivers.formats.node_frame import NodeFrameDecoder
    from hmcs_daemon.simulator.recording import encode_frame
    from hmcs_daemon.simulator.scenarios import simulate
    from tools.bench_load import node_specs

    specs = node_specs(nodes)
    text = '[filter]\nname = "ahf"\n' + "".join(
        f'[[nodes]]\nname = "{name}"\ntransport = "sim://{role}?scenario={scenario}"\nnode_id = {node_id}\n'
        for name, node_id, scenario, role in specs)
    cfg = config.loads(text, source="<probe>")
    runs: dict = {}
    out = {}
    for (name, node_id, scenario, role), node in zip(specs, cfg.nodes):
        if scenario not in runs:
            runs[scenario] = simulate(scenario, duration=seconds, seed=0, rate=100.0)
        trace = runs[scenario].nodes.get(role) or next(iter(runs[scenario].nodes.values()))
        pipe = pipeline_from_config(node, cfg)
        dec = NodeFrameDecoder()
        data = b"".join(encode_frame(trace, i, node_id=node_id) for i in range(len(trace)))
        rows = [o for s in dec.feed(data, 0.0) for o in [pipe.process(s)] if o is not None]
        out[name] = rows
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nodes", type=int, default=17)
    p.add_argument("--minutes", type=float, default=15.0, help="simulated minutes of data")
    p.add_argument("--pace", type=float, default=10.0, help="data seconds per wall second (0: as fast as it goes)")
    p.add_argument("--mode", choices=("writer", "plain", "log", "none"), default="writer")
    p.add_argument("--period", type=float, default=5.0, help="seconds of data per chunk (the file period)")
    p.add_argument("--trim", type=float, default=0.0, help="malloc_trim(0) every this many data seconds (0: never)")
    p.add_argument("--batcher", choices=("default", "off"), default="default",
                   help="the stream's batcher: Rerun's default, or flushing every chunk at once")
    p.add_argument("--flush", type=float, default=0.0, help="rec.flush() every this many data seconds (0: never)")
    p.add_argument("--entities-per-node", type=int, default=12, help="plain/log modes: entities per node")
    p.add_argument("--rotate", type=float, default=0.0, help="a new file every this many data minutes (0: one file)")
    p.add_argument("--no-footer", action="store_true",
                   help="FileSink(write_footer=False): no footer, so no manifest of every chunk kept in memory")
    p.add_argument("--save", metavar="PATH", help="the file (default: a temporary one)")
    args = p.parse_args(argv)

    import rerun as rr

    from hmcs_daemon.sinks.rerun import EntityLayout
    from hmcs_daemon.sinks.rerun.entities import EntityWriter
    from hmcs_daemon.sinks.rerun.layout import APPLICATION_ID
    from hmcs_daemon.sinks.base import NodeOutput

    t0 = time.monotonic()
    data = fused_rows(args.nodes)
    names = list(data)
    n_rows = min(len(r) for r in data.values())
    span = 60.0
    print(f"probe: {args.nodes} nodes x {n_rows} rows fused in {time.monotonic() - t0:.1f} s; mode {args.mode}, "
          f"period {args.period:g} s, pace {args.pace:g}x, trim {args.trim:g}, batcher {args.batcher}, "
          f"footer {not args.no_footer}, MALLOC_ARENA_MAX={os.environ.get('MALLOC_ARENA_MAX', '-')}", flush=True)
    libc = ctypes.CDLL("libc.so.6")

    tmp = tempfile.TemporaryDirectory(prefix="hmcs-probe-")
    base = Path(args.save) if args.save else Path(tmp.name) / "probe.rrd"
    files: list[Path] = []

    def open_stream():
        path = base.with_name(f"{base.stem}-{len(files)}.rrd") if args.rotate else base
        files.append(path)
        cfg = None if args.batcher == "default" else rr.ChunkBatcherConfig.ALWAYS()
        rec = rr.RecordingStream(APPLICATION_ID, batcher_config=cfg)
        rec.set_log_time_enabled(False)
        rec.set_sinks(rr.FileSink(str(path), write_footer=not args.no_footer))
        return rec

    rec = open_stream() if args.mode != "none" else None
    writer = EntityWriter(rec, EntityLayout(), nodes=names, diagnostics_every=2) if args.mode == "writer" else None
    chunks = 0

    def shifted(o, dt):
        """``o`` with its device time moved by ``dt`` (the loop of 60 s)."""
        return NodeOutput(o.node, o.segment, dataclasses.replace(o.sample, t_dev=o.sample.t_dev + dt), o.q_sensor,
                          o.q_segment, o.euler_deg if o.euler_known else None, o.internals, o.counters,
                          o.t_arrival)

    per_period = int(round(args.period * 100))
    total_periods = int(args.minutes * 60 / args.period)
    rss0 = rss_mib()
    print(f"  start RSS {rss0:.1f} MiB", flush=True)
    wall0 = time.monotonic()
    next_trim = args.trim
    next_flush = args.flush
    next_rotate = args.rotate * 60
    report_every = max(1, int(round(60 / args.period)))
    log_tl = "device_time"
    for k in range(total_periods):
        t_data = k * args.period
        loop, start = divmod(k * per_period, n_rows)
        dt = loop * span
        if args.mode == "writer":
            batch = []
            for name in names:
                rows = data[name][start:start + per_period]
                batch.extend(shifted(o, dt) for o in rows)
            writer.add(batch)
            writer.write_poses()
            writer.write_series()
            chunks = writer.cols.chunks
        elif args.mode in ("plain", "log"):
            for j, name in enumerate(names):
                rows = data[name][start:start + per_period]
                t = np.array([o.sample.t_dev + dt for o in rows])
                tns = np.round(t * 1e9).astype(np.int64)
                q = np.array([o.q_sensor for o in rows], dtype=np.float32)[:, [1, 2, 3, 0]]
                vals = np.array([o.sample.gyr for o in rows], dtype=float)
                if args.mode == "plain":
                    times = rr.TimeColumn(log_tl, duration=tns.view("timedelta64[ns]"))
                    rec.send_columns(f"/world/nodes/{name}", indexes=[times],
                                     columns=rr.Transform3D.columns(quaternion=q,
                                                                    translation=np.zeros((len(rows), 3), np.float32)))
                    for e in range(args.entities_per_node - 1):
                        rec.send_columns(f"/nodes/{name}/s{e}", indexes=[times],
                                         columns=rr.Scalars.columns(scalars=vals.astype(np.float32).astype(float)))
                    chunks += args.entities_per_node
                else:
                    for i in range(len(rows)):
                        rec.set_time(log_tl, duration=np.timedelta64(int(tns[i]), "ns"))
                        rec.log(f"/world/nodes/{name}", rr.Transform3D(quaternion=rr.Quaternion(xyzw=q[i])))
                        for e in range(args.entities_per_node - 1):
                            rec.log(f"/nodes/{name}/s{e}", rr.Scalars(vals[i]))
        else:
            for name in names:
                rows = data[name][start:start + per_period]
                [shifted(o, dt) for o in rows]
        t_next = t_data + args.period
        if args.flush and t_next >= next_flush:
            rec.flush(timeout_sec=5.0)
            next_flush += args.flush
        if args.trim and t_next >= next_trim:
            libc.malloc_trim(0)
            next_trim += args.trim
        if args.rotate and t_next >= next_rotate:
            rec.flush(timeout_sec=5.0)
            rec.disconnect()
            rec = open_stream()
            if writer is not None:
                writer = EntityWriter(rec, EntityLayout(), nodes=names, diagnostics_every=2)
            next_rotate += args.rotate * 60
        if (k + 1) % report_every == 0:
            used, free = malloc_stats()
            size = sum(f.stat().st_size for f in files if f.exists()) / 1e6
            print(f"  {t_next / 60:5.1f} min  RSS {rss_mib():7.1f} MiB  malloc in use {used:6.1f} free {free:6.1f}  "
                  f"chunks {chunks:7d}  file {size:7.1f} MB  wall {time.monotonic() - wall0:6.1f} s", flush=True)
        if args.pace > 0:
            wait = wall0 + t_next / args.pace - time.monotonic()
            if wait > 0:
                time.sleep(wait)
    if rec is not None:
        rec.flush(timeout_sec=10.0)
        print(f"  after flush RSS {rss_mib():.1f} MiB", flush=True)
        rec.disconnect()
        print(f"  after disconnect RSS {rss_mib():.1f} MiB", flush=True)
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
