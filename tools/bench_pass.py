"""The daemon's per-sample Python work in a tight loop: read passes without the reading.

    python3 tools/bench_pass.py [--nodes 17] [--seconds 20] [--share 0.2] [--sleep-ms 5]
                                 [--reads python|compiled|loop [--python-loop]] [--repeat N]

Builds the supervisor of ``--nodes`` AHF nodes as ``hmcs run`` does and plays recorded frames through
exactly the code a live run uses after each read, on one thread: ``_Link.chunk`` (decode, route into
the pass buffer), then ``Supervisor._fuse_item`` (every pipeline, the outputs' hand-over; with one
fusion worker the shared I/O thread does this itself at the end of each pass), pass after pass (each
link has a chunk of 1-5 frames in a pass with probability ``--share``). No system calls, no
thread wake-ups: what it prints is the floor under the CPU that ``tools/bench_load.py`` measures with
real ptys and threads (those add the reads, the waits and cold caches between passes). CPU time is
this process's (``time.process_time``); the load average is printed beside it. With no output the
supervisor takes the columnar path (frames decoded into columns, one filter call per node and pass,
no per-sample objects: ``Supervisor.rows_wanted`` is False).

``--reads python|compiled`` adds the reading: each link is a pipe, the pass's chunks are written into
them (outside the clocked CPU) and the pass is what the live I/O thread does with epoll's answer:
``python``, every ready link's ``_Link.pump`` then the pass's fusion (``Supervisor._flush_pass``);
``compiled``, one ``_pass_accel.read_pass`` call (read, decode, fuse) and its ``settle``.

``--reads loop`` runs the live I/O thread itself (``Supervisor._io_loop`` with the compiled passes,
``_pass_accel.serve``; ``--python-loop``: the Python loop calling ``read_pass`` once a pass, the
reference) over pipes this thread writes each pass's chunks into, ``--sleep-ms`` apart (5 if not
given), with the daemon's own watchdog: the whole thread, its sleeps, ``epoll`` and loop included. Its
CPU is the process's (this thread's writes are in it). Under callgrind, count that thread alone and
divide by its passes (its ``epoll_wait`` calls) and chunks (its ``read`` calls)::

    valgrind --tool=callgrind --separate-threads=yes python3 tools/bench_pass.py --reads loop --seconds 3 --repeat 1

``--sleep-ms 5`` sleeps that long between passes (outside the clocked CPU: ``time.process_time`` does
not count sleep), as the live I/O thread waits for the next bytes. A pass after a sleep costs several
times what it costs in the tight loop (5-6 times at 5 ms here; it grows with the sleep's length;
caches and a core woken from idle, not told apart), which is what a live run pays: the figure that
matters for ``bench_load`` is this one, not the tight loop's.

Instructions, the figure the load of a shared machine does not change (this machine's virtual CPUs have
no hardware counters for ``perf stat``): run it under callgrind, counting only inside the compiled pass
(its two calls per pass), and divide by the passes and chunks it prints::

    valgrind --tool=callgrind --toggle-collect=read_pass --toggle-collect=settle \
        python3 tools/bench_pass.py --reads compiled --seconds 3 --repeat 1 --share 0.2

(``python3`` the interpreter itself, not a wrapper script such as pyenv's shim.)
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nodes", type=int, default=17, help="AHF nodes (default 17)")
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of 100 Hz frames per node (default 20)")
    p.add_argument("--share", type=float, default=0.2, help="chance that a link has a chunk in a pass (default 0.2)")
    p.add_argument("--repeat", type=int, default=3, help="runs; the fastest is reported (default 3)")
    p.add_argument("--reads", choices=("python", "compiled", "loop"), default=None,
                   help="read each pass's chunks from pipes as the live I/O thread does (default: no reads; "
                        "loop: the I/O thread itself)")
    p.add_argument("--python-loop", action="store_true",
                   help="with --reads loop: each pass from the Python loop (read_pass), not the compiled passes")
    p.add_argument("--sleep-ms", type=float, default=0.0,
                   help="sleep between passes, ms (default 0: a tight loop; 5: a live run's cold caches)")
    args = p.parse_args(argv)
    if args.nodes < 1 or not 0 < args.share <= 1 or args.seconds <= 0 or args.sleep_ms < 0:
        p.error("--nodes >= 1, 0 < --share <= 1, --seconds > 0 and --sleep-ms >= 0")

    from hmcs_daemon import config
    from hmcs_daemon.pipeline import pipeline_from_config
    from hmcs_daemon.simulator.recording import encode_frame
    from hmcs_daemon.simulator.scenarios import simulate
    from hmcs_daemon.supervisor import Backoff, Supervisor, _Link, links_from_config

    n = int(args.seconds * 100)
    trace = simulate("arm_swing", duration=max(15.0, args.seconds), seed=0, rate=100.0).nodes["forearm"]
    text = '[filter]\nname = "ahf"\n' + "".join(
        f'[[nodes]]\nname = "node{i:03d}"\ntransport = "/dev/ttyBENCH{i}"\nnode_id = {i % 250 + 1}\n'
        for i in range(args.nodes))
    cfg = config.loads(text, source="<bench_pass>")
    rng = random.Random(1)
    streams = []
    for i in range(args.nodes):
        frames = [encode_frame(trace, k % len(trace), seq=k & 0xFFFF,
                               t_dev_us=(int(trace.t_dev_us[0]) + k * 10_000) & 0xFFFFFFFF, node_id=i % 250 + 1)
                  for k in range(n)]
        chunks, k = [], 0
        while k < n:
            m = rng.randint(1, 5)
            chunks.append(b"".join(frames[k:k + m]))
            k += m
        streams.append(chunks)
    passes, pos = [], [0] * args.nodes
    while any(pos[i] < len(streams[i]) for i in range(args.nodes)):
        ready = [i for i in range(args.nodes) if pos[i] < len(streams[i]) and rng.random() < args.share]
        passes.append([(i, streams[i][pos[i]]) for i in ready])
        for i in ready:
            pos[i] += 1

    sleep = args.sleep_ms / 1000.0
    if args.reads == "loop":
        return _loop(args, cfg, passes, sleep or 0.005)
    best = None
    for _ in range(args.repeat):
        pipes = {nd.name: pipeline_from_config(nd, cfg) for nd in cfg.nodes}
        sup = Supervisor(links_from_config(cfg), pipes, [])
        pending: dict = {}
        links = []
        for spec in sup.links:
            lh = sup.link_health[spec.name]
            from drivers.formats import create_decoder

            lh.decoder = create_decoder(spec.format, **spec.decoder_options)
            link = _Link(sup, spec, lh, None, lh.decoder, sup._route[spec.name], Backoff())
            link.pending = pending
            links.append(link)
        live = set(sup.node_health)
        if args.reads:
            cpu = _passes_with_reads(args.reads, sup, links, passes, sleep)
        else:
            t0 = time.process_time()
            t = 1000.0
            for ps in passes:
                t += 0.005
                for i, data in ps:
                    links[i].chunk(data, t)
                items = list(pending.values())
                pending.clear()
                for item in items:
                    sup._fuse_item(item, live)
                if sleep:
                    time.sleep(sleep)
            cpu = time.process_time() - t0
        fused = sum(nh.outputs for nh in sup.node_health.values())
        per = cpu / fused
        best = per if best is None else min(best, per)
    load = os.getloadavg()[0]
    rate = args.nodes * 100
    chunks = sum(len(ps) for ps in passes)
    print(f"bench_pass: {args.nodes} nodes, {len(passes)} passes, {chunks} chunks, {fused} samples: "
          f"{best * 1e6:.2f} us per sample "
          f"(decode, route, clock mapping, filter, outputs' hand-over), {best * rate * 100:.2f} % of one core at "
          f"{rate} samples/s ({'tight loop' if not sleep else f'{args.sleep_ms:g} ms asleep between passes'}"
          f"{f'; reads: {args.reads}' if args.reads else ''}); load average {load:.2f} on {os.cpu_count()} CPUs")
    return 0


class _PipeLink:
    """A link's transport as a pipe: ``read`` as SerialTransport reads a device in the I/O thread, and
    ``raw_read`` for the compiled pass."""

    def __init__(self) -> None:
        self.r, self.w = os.pipe()
        os.set_blocking(self.r, False)

    def read(self, timeout: float = 0.0):
        try:
            return os.read(self.r, 65536), time.monotonic()
        except BlockingIOError:
            return b"", time.monotonic()

    def raw_read(self):
        return self.r, 65536


class _LoopPipe:
    """A link's transport for ``--reads loop``: a pipe the compiled pass reads itself (``raw_read``),
    written by the benchmark's thread (``w``)."""

    def __init__(self) -> None:
        self.r = self.w = None

    def open(self) -> None:
        if self.r is None:
            self.r, self.w = os.pipe()
            os.set_blocking(self.r, False)

    def fileno(self):
        return self.r

    def raw_read(self):
        return self.r, 65536

    def read(self, timeout: float = 0.0):
        try:
            return os.read(self.r, 65536), time.monotonic()
        except BlockingIOError:
            return b"", time.monotonic()

    def counters(self) -> dict:
        return {}

    def close(self) -> None:
        pass  # the benchmark closes the pipes at the end


def _loop(args, cfg, passes: list, sleep: float) -> int:
    """``--reads loop`` (see the module's doc)."""
    from hmcs_daemon.pipeline import pipeline_from_config
    from hmcs_daemon.supervisor import Supervisor, links_from_config

    best = None
    d = cfg.daemon
    for _ in range(args.repeat):
        pipes = {nd.name: pipeline_from_config(nd, cfg) for nd in cfg.nodes}
        links = links_from_config(cfg)
        transports = {spec.url: _LoopPipe() for spec in links}
        sup = Supervisor(links, pipes, [], watchdog_s=d.watchdog_s, read_pass_s=d.read_pass_s,
                         transport_factory=lambda url, transports=transports, **kw: transports[url])
        if args.python_loop:
            sup.serve_compiled = False
        order = [transports[spec.url] for spec in links]
        sup.start()
        try:
            deadline = time.monotonic() + 10.0
            while any(t.r is None for t in order) or len(sup._io_new) or not sup._io_thread.is_alive():
                if time.monotonic() > deadline:
                    raise SystemExit("bench_pass: the links did not open")
                time.sleep(0.01)
            time.sleep(0.1)  # every link handed to the I/O thread
            t0 = time.process_time()
            for ps in passes:
                for i, data in ps:
                    os.write(order[i].w, data)
                time.sleep(sleep)
            expected = args.nodes * int(args.seconds * 100)
            deadline = time.monotonic() + 30.0
            while sum(nh.outputs for nh in sup.node_health.values()) < expected and time.monotonic() < deadline:
                time.sleep(0.01)
            cpu = time.process_time() - t0
        finally:
            sup.stop()
            for t in order:
                os.close(t.r)
                os.close(t.w)
        fused = sum(nh.outputs for nh in sup.node_health.values())
        if fused != expected:
            raise SystemExit(f"bench_pass: {fused} of {expected} samples fused")
        per = cpu / fused
        best = per if best is None else min(best, per)
    load = os.getloadavg()[0]
    rate = args.nodes * 100
    print(f"bench_pass: {args.nodes} nodes, {len(passes)} passes written {sleep * 1e3:g} ms apart, "
          f"{sum(len(ps) for ps in passes)} chunks, {fused} samples: {best * 1e6:.2f} us per sample "
          f"(the I/O thread: {'the Python loop, read_pass a pass' if args.python_loop else 'the compiled passes'}"
          f", its sleeps, epoll, watchdog), {best * rate * 100:.2f} % of one core at {rate} samples/s; "
          f"load average {load:.2f} on {os.cpu_count()} CPUs")
    return 0


def _passes_with_reads(mode: str, sup, links: list, passes: list, sleep: float) -> float:
    """The passes with their reads (see the module's doc); returns the CPU seconds of the passes."""
    import numpy as np

    from drivers.formats.frames import FrameRows
    from hmcs_daemon.clock import ClockMapper
    from hmcs_daemon.sinks.block import NodeBlock

    pipes = []
    for link in links:
        link.transport = _PipeLink()
        pipes.append(link.transport)
    conns = {t.r: link for t, link in zip(pipes, links)}
    mod = sup.read_pass_compiled
    if mode == "compiled":
        if mod is None:
            raise SystemExit("bench_pass: the compiled read pass is not built (python3 setup.py build_ext --inplace)")
        for link in links:
            link.fast = link.fast_read()
    live, lock = sup._worker_live[0], sup._worker_locks[0]
    blocks, done, slow = [], [], []
    extra = (None, FrameRows, ClockMapper, np.empty, NodeBlock)
    pending = links[0].pending
    cpu = 0.0
    try:
        for ps in passes:
            for i, data in ps:
                os.write(pipes[i].w, data)
            events = [(pipes[i].r, 1) for i, _ in ps]
            t0 = time.process_time()
            with lock:
                if mode == "compiled":
                    mod.read_pass(sup, events, conns, live, blocks, done, slow, *extra)
                    mod.settle(done, time.monotonic() if blocks else None)
                    blocks = []
                    done.clear()
                else:
                    for fd, _ in events:
                        conns[fd].pump(0.0)
            if pending:  # the chunks not taken by the compiled pass, or all of them in Python
                sup._flush_pass(pending)
            cpu += time.process_time() - t0
            if sleep:
                time.sleep(sleep)
    finally:
        for t in pipes:
            os.close(t.r)
            os.close(t.w)
    return cpu


if __name__ == "__main__":
    sys.exit(main())
