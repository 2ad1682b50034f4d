"""``hmcs export SOURCE... --to opensense|bvh -o OUT``: a recorded session as OpenSense or BVH files.

SOURCE is what ``hmcs replay`` takes (dumps, recording folders, the folder ``hmcs simulate`` writes),
run through the same pipeline as the replay (the config's calibration, alignment and body), or
orientation CSVs written by ``hmcs fuse`` (one per node, named ``<node>.csv`` or ``<anything>_<node>.csv``
after a configured node; the config's alignment, from its file or from the pose held at start-up, is
applied to them). OUT is a folder; each body of the config (``[body]``, or every ``[[bodies]]`` table,
named by its subject) gives ``OUT/<body>_orientations.sto`` plus the IMU placer and IMU inverse
kinematics setup files and a runner script, or ``OUT/<body>.bvh``.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
import sys
import time
from pathlib import Path

HELP = "export a recording (dumps, recording folders, fuse CSVs) as OpenSim OpenSense .sto or BVH"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", metavar="SOURCE",
                   help="dump files, recording folders or `hmcs simulate` folders (as `hmcs replay` takes), "
                        "or orientation CSVs from `hmcs fuse`")
    p.add_argument("--config", metavar="CONFIG",
                   help="config with the [body] (default: the one the recording names)")
    from hmcs_daemon.export.settings import FORMATS

    p.add_argument("--to", required=True, choices=FORMATS, action="append",
                   help="what to write; give it twice for both from one pass (--to opensense --to bvh)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="folder for the files (created)")
    p.add_argument("--model", default="model.osim", metavar="MODEL.osim",
                   help="OpenSim model the IMU placer setup names: an existing file, or a name in OUT "
                        "(default model.osim beside the files)")
    p.add_argument("--imu-name", action="append", default=[], metavar="NODE=COLUMN",
                   help="OpenSense column of a node's segment (default from the segment, e.g. humerus_r_imu)")
    p.add_argument("--format", default="hmcs", help="wire format of raw byte dumps (default hmcs)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")


def _pairs(items: list[str], what: str) -> dict[str, str]:
    from hmcs_daemon.errors import UsageError

    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k.strip() or not v.strip():
            raise UsageError(f"{what} expects NODE=COLUMN, got {item!r}")
        out[k.strip()] = v.strip()
    return out


def is_orientation_csv(path: Path) -> bool:
    """An ``hmcs fuse`` output: a ``.csv`` whose header starts ``t,qw,qx,qy,qz``."""
    from hmcs_daemon.offline import OUTPUT_HEAD

    if path.suffix.lower() != ".csv" or not path.is_file():
        return False
    with path.open(encoding="utf-8-sig", errors="replace") as f:
        head = f.readline().strip().lower().replace(" ", "")
    return head.startswith(",".join(OUTPUT_HEAD[:5]))


@dataclass
class BodyPlan:
    """One body to export: its config, model, ``{segment: node}`` and pace node."""

    body: object
    skeleton: object
    segment_nodes: dict
    pace: str

    @property
    def stem(self) -> str:
        """File names: the ``[[bodies]]`` name, else the model's name."""
        return self.body.name or self.skeleton.name


def body_plans(cfg, where: str) -> list[BodyPlan]:
    """Every body of the config, ready to export.

    :raises UsageError: the config has no body, a body's nodes drive no segment, or nothing aligns them.
    """
    from hmcs_daemon.body.skeleton import load_body
    from hmcs_daemon.errors import UsageError

    if not cfg.bodies:
        raise UsageError(f"{where}: the config has no [body], which an export needs (name a config with "
                         f"a [body] table and node segments: --config CONFIG)")
    plans = []
    for b in cfg.bodies:
        skeleton = load_body(b.model)
        label = b.name or skeleton.name
        seg_nodes = {n.segment: n.name for n in cfg.nodes if n.name in b.nodes and n.segment}
        if not seg_nodes:
            raise UsageError(f"{where}: no node names a segment of body {label!r} (nodes[].segment)")
        if b.alignment is None and b.align_window_s is None:
            raise UsageError(f"{where}: body {label!r} has neither an alignment file nor align_window_s, so "
                             f"the sensors cannot be put on their segments")
        for seg in seg_nodes:
            skeleton.segment(seg)
        pace = next(n for n in b.nodes if n in seg_nodes.values())
        plans.append(BodyPlan(b, skeleton, seg_nodes, pace))
    return plans


class Progress:
    """A progress line on stderr, at most every ``period_s``."""

    def __init__(self, total_s: float, quiet: bool, err=None, period_s: float = 0.5) -> None:
        self.total_s, self.quiet, self.period_s = total_s, quiet, period_s
        self.err = sys.stderr if err is None else err
        self._next = 0.0
        self._shown = False

    def show(self, done_s: float, frames: int, force: bool = False) -> None:
        now = time.monotonic()
        if self.quiet or (not force and now < self._next):
            return
        self._next = now + self.period_s
        pct = f" ({100 * min(done_s / self.total_s, 1):.0f} %)" if self.total_s > 0 and math.isfinite(done_s) else ""
        self.err.write(f"\rhmcs export: {max(done_s, 0):.1f} s of {self.total_s:.1f} s{pct}, {frames} samples")
        self.err.flush()
        self._shown = True

    def done(self) -> None:
        if self._shown:
            self.err.write("\n")
            self.err.flush()


def _dump_span(paths) -> float:
    """Seconds the dumps cover (their longest arrival-time span)."""
    from drivers.dump import DumpReader

    span = 0.0
    for p in paths:
        first = last = math.nan
        for t, _ in DumpReader(p):
            if math.isnan(first):
                first = t
            last = t
        if math.isfinite(first) and math.isfinite(last):
            span = max(span, last - first)
    return span


def collect_from_dumps(dumps, args, err):
    """Replay ``dumps`` through the pipeline; ``(config, plans, collectors)`` (one collector per body)."""
    from hmcs_daemon.cli.replay import plan_replay
    from hmcs_daemon.cli.run import StopFlag, build_pipelines
    from hmcs_daemon.export.body_frames import FrameCollector
    from hmcs_daemon.supervisor import Supervisor, links_from_config

    cfg, urls = plan_replay(dumps, args.config, args.format, 0.0)
    plans = body_plans(cfg, args.config or str(dumps[0]))
    collectors = [FrameCollector(pace_node=p.pace, rate=cfg.filter.sample_rate, nodes=p.body.nodes) for p in plans]
    c0 = collectors[0]
    progress = Progress(_dump_span(dumps), args.quiet, err)
    with StopFlag() as stop:
        pipelines = build_pipelines(cfg)
        links = links_from_config(cfg, urls)
        d = cfg.daemon
        sup = Supervisor(links, pipelines, collectors, watchdog_s=0, reconnect=False, lossless=True,
                         measure_latency=False, queue_size=d.queue_size, fusion_threads=d.fusion_threads,
                         shared_io=d.shared_io, read_pass_s=d.read_pass_s)
        sup.start()
        try:
            while sup.running and not stop.event.wait(0.2):
                progress.show(c0.last_t - c0.first_t, sum(c.samples for c in collectors))
        finally:
            sup.stop()
        progress.show(c0.last_t - c0.first_t, sum(c.samples for c in collectors), force=True)
        progress.done()
        if stop.signal is not None:
            raise KeyboardInterrupt
    failed = sup.failed_outputs
    if failed:
        from drivers.errors import HMCSError

        raise HMCSError("the replay lost samples: " + "; ".join(f"{o.name}: {o.failure}" for o in failed))
    return cfg, plans, collectors


def collect_from_csvs(csvs, args):
    """Orientation CSVs of ``hmcs fuse``, aligned with the config's alignment; ``(config, plans, collectors)``."""
    import numpy as np

    from hmcs_daemon import config
    from hmcs_daemon.export.body_frames import FrameCollector
    from hmcs_daemon.errors import UsageError
    from hmcs_daemon.pipeline import StartupAligner, load_alignment_for

    if args.config is None:
        raise UsageError("orientation CSVs carry no config: name the one with the [body] (--config CONFIG)")
    cfg = config.load(args.config)
    plans = body_plans(cfg, args.config)
    alignment = load_alignment_for(cfg)
    collectors = [FrameCollector(pace_node=p.pace, rate=cfg.filter.sample_rate, nodes=p.body.nodes) for p in plans]
    owner = {node: (p, c) for p, c in zip(plans, collectors) for node in p.segment_nodes.values()}
    nodes = {n.name: n for n in cfg.nodes if n.name in owner}
    seen = set()
    for path in csvs:
        name = next((n for n in nodes if path.stem == n or path.stem.endswith("_" + n)), None)
        if name is None:
            raise UsageError(f"{path}: its name matches none of the config's body nodes "
                             f"({', '.join(nodes)}); name it <node>.csv")
        seen.add(name)
        t, q = _read_orientations(path)
        node = nodes[name]
        plan, collector = owner[name]
        if name in alignment:
            q_seg = alignment[name].apply(q)
            ok = np.ones(len(t), dtype=bool)
        else:
            b = plan.body
            sa = StartupAligner(name, node.segment, plan.skeleton, b.align_window_s, pose=b.pose, forward=b.forward,
                                subject_yaw_deg=b.subject_yaw_deg)
            k = next((i for i in range(len(t)) if sa.feed(float(t[i]), q[i]) is not None), None)
            if k is None:
                raise UsageError(f"{path}: no still {b.pose} in align_window_s {list(b.align_window_s)} to align "
                                 f"node {name!r} ({sa.last_error or 'too short'})")
            q_seg = sa.alignment.apply(q)
            ok = np.arange(len(t)) >= k
        for ti, qi in zip(t[ok].tolist(), q_seg[ok]):
            collector.add(name, node.segment, ti, ti, qi)
    missing = sorted(set(nodes) - seen)
    if missing:
        raise UsageError(f"no orientation CSV for body node(s) {', '.join(missing)}")
    return cfg, plans, collectors


def _read_orientations(path: Path):
    import numpy as np

    from drivers.errors import FormatError

    try:
        a = np.genfromtxt(path, delimiter=",", names=True, encoding="utf-8-sig", usecols=(0, 1, 2, 3, 4))
    except ValueError as err:
        raise FormatError(f"{path}: not an orientation CSV ({err})") from None
    a = np.atleast_1d(a)
    t = np.asarray(a["t"], dtype=float)
    q = np.column_stack([a[c] for c in ("qw", "qx", "qy", "qz")]).astype(float)
    bad = ~np.isfinite(t) | ~np.all(np.isfinite(q), axis=1)
    if bad.any():
        raise FormatError(f"{path}: row {int(np.argmax(bad)) + 1} has an empty or non-numeric t or q value")
    return t, q


def run(args: argparse.Namespace) -> int:
    from hmcs_daemon.cli.replay import expand
    from hmcs_daemon.errors import UsageError
    from hmcs_daemon.export.writers import BodyExport

    err = sys.stderr
    imu_names = _pairs(args.imu_name, "--imu-name")
    out = Path(args.output)
    blocker = next((q for q in (out, *out.parents) if q.exists() and not q.is_dir()), None)
    if blocker is not None:
        raise UsageError(f"-o {args.output}: must be a folder ({blocker} is a file)")
    paths = [Path(s) for s in args.sources]
    csvs = [p for p in paths if is_orientation_csv(p)]
    if csvs and len(csvs) != len(paths):
        raise UsageError("give either orientation CSVs from `hmcs fuse` or dumps / recording folders, not both")
    if csvs:
        cfg, plans, collectors = collect_from_csvs(csvs, args)
    else:
        cfg, plans, collectors = collect_from_dumps(expand(args.sources), args, err)
    all_nodes = {n for p in plans for n in p.segment_nodes.values()}
    unknown = sorted(set(imu_names) - all_nodes)
    if unknown:
        raise UsageError(f"--imu-name: no body node {', '.join(unknown)} (body nodes: {', '.join(sorted(all_nodes))})")
    code = 0
    for plan, collector in zip(plans, collectors):
        frames = collector.frames()
        label = plan.stem
        missing = sorted(set(plan.segment_nodes) - set(frames.segments))
        if len(frames) == 0 or missing:
            what = f"segment(s) {', '.join(missing)}" if missing and len(frames) else "its nodes"
            print(f"hmcs export: error: body {label!r}: no aligned samples for {what}: nothing written for it",
                  file=err)
            code = 1
            continue
        try:
            ex = BodyExport(args.output, label, plan.skeleton, plan.segment_nodes, formats=tuple(dict.fromkeys(args.to)),
                            rate=frames.rate, forward=plan.body.forward, model=args.model,
                            imu_names={k: v for k, v in imu_names.items() if k in plan.segment_nodes.values()})
            try:
                ex.write_frames(frames)
            finally:
                written = ex.close()
        except OSError as e:
            from hmcs_daemon.errors import OutputError
            from hmcs_daemon.sinks.base import describe_error

            raise OutputError(f"body {label!r}: {describe_error(e)}") from e
        span = frames.t[-1] - frames.t[0]
        print(f"hmcs export: body {label!r}: {len(frames)} frames ({span:.1f} s) from t = {frames.t[0]:.2f} s",
              file=err)
        for kind, p in written.items():
            print(f"  {kind}: {p}", file=err)
        if "script" in written:
            print(f"  run the IMU placer and IMU inverse kinematics: python3 {written['script']}  (or, in "
                  f"{written['ik'].parent}: opensim-cmd run-tool {written['placer'].name}; opensim-cmd run-tool "
                  f"{written['ik'].name})", file=err)
    return code
