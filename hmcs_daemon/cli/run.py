"""``hmcs run [CONFIG]``: read every node, fuse, and stream to Rerun (the embedded demo by default).

The helpers here (loading a config, opening the outputs, serving simulated nodes, running a
session until Ctrl-C / SIGTERM / ``--duration``) are shared by ``hmcs replay`` and ``hmcs record``.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path

from hmcs_daemon.cli.main import seconds

HELP = "run the daemon on a config file (no CONFIG: the built-in demo of two simulated arm nodes)"

log = logging.getLogger(__name__)


def add_output_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``run`` and ``replay``."""
    g = p.add_argument_group("outputs (override the config's [outputs])")
    g.add_argument("--save", metavar="PATH", help="save the Rerun data to this .rrd file")
    g.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer, e.g. "
                   "rerun+http://127.0.0.1:9876/proxy")
    g.add_argument("--spawn", action="store_true", help="start a local Rerun viewer and stream to it")
    g.add_argument("--serve", metavar="PORT", type=int, nargs="?", const=9876, default=None,
                   help="serve the Rerun data over gRPC on 127.0.0.1:PORT for viewers to connect (default 9876)")
    g.add_argument("--no-rerun", action="store_true", help="no Rerun output at all")
    g.add_argument("--csv", metavar="DIR", help="also write each node's fused outputs to DIR/<node>.csv")
    g.add_argument("--lsl", action="store_true", help="publish orientations and joint angles as Lab Streaming "
                   "Layer streams (needs pip install \"hmcs[lsl]\")")
    g.add_argument("--lsl-samples", action="store_true", help="with --lsl: also publish each node's calibrated "
                   "samples (what another host reads with an lsl:// node)")
    g.add_argument("--host-name", metavar="NAME", help="this host's name in LSL stream names and ids (default: "
                   "the machine's name); also prefixes the Rerun entity paths with /hosts/NAME/")
    g.add_argument("--recording-id", metavar="ID", help="log into the Rerun recording ID, shared by the daemons "
                   "of several hosts (with --connect to one viewer or collector); paths get /hosts/<host>/")
    g.add_argument("--export", metavar="DIR", help="also write the body's motion as OpenSense .sto + setup "
                   "files and BVH into DIR (as [outputs.export])")
    g.add_argument("--vmc", metavar="HOST:PORT", nargs="?", const="127.0.0.1:39539", default=None,
                   help="send the body's bones live over the VMC protocol (default 127.0.0.1:39539; "
                   "needs hmcs[vmc])")
    p.add_argument("--duration", metavar="S", type=seconds, help="stop after S seconds (default: run until Ctrl-C)")
    p.add_argument("--no-status", action="store_true", help="do not show the per-node status lines")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", help="config file (TOML); default: the built-in demo (config/demo.toml)")
    add_output_arguments(p)
    p.add_argument("--record", metavar="DIR", help="also record every link's raw bytes to DIR for `hmcs replay`")


# ------------------------------------------------------------------------------------ helpers
def load_config(path: str | None):
    from hmcs_daemon import config

    return config.load_demo() if path is None else config.load(path)


def rerun_plan(cfg, args):
    """The Rerun output plan from the command line, else from the config; ``None`` for no Rerun."""
    from hmcs_daemon.sinks.rerun import display_available, plan_outputs

    if getattr(args, "no_rerun", False):
        return None
    spawn, connect, save, serve = args.spawn, args.connect, args.save, args.serve
    if not (spawn or connect or save or serve is not None):
        rr = cfg.outputs.rerun
        if rr.mode == "off":
            return None
        if rr.mode == "auto":
            if display_available():
                spawn = True
            else:
                save = rr.save
        else:
            spawn = rr.mode == "spawn"
            connect = rr.connect or None if rr.mode == "connect" else None
            serve = rr.serve_port if rr.mode == "serve" else None
            save = rr.save
    try:
        if connect:
            from hmcs_daemon.config import check_connect_url

            check_connect_url(connect)
        return plan_outputs(spawn=spawn, connect=connect, save=save,
                            serve=serve if serve is not None else False, fallback_dir=Path.cwd())
    except ValueError as err:  # a bad --connect URL or --save name
        from hmcs_daemon.errors import ConfigError

        raise ConfigError(f"Rerun output: {err}") from None


def host_identity(cfg, args) -> tuple[str, str, str]:
    """``(host, rerun_prefix_host, recording_id)``: the host name for LSL (``--host-name``, else the
    config's ``host_name``, else the machine's name); the host whose ``/hosts/<host>/`` prefix the Rerun
    paths get (``""``: none, a single host keeps today's paths) when a host name was given or a recording
    id is shared; and that recording id (``""``: none)."""
    import re

    from hmcs_daemon.sinks.lsl_api import default_host_name

    given = getattr(args, "host_name", None) or cfg.host_name
    if given and not re.match(r"^[A-Za-z0-9_][A-Za-z0-9_-]*$", given):
        raise ValueError(f"--host-name: expected a name of letters, digits, '-' and '_', got {given!r}")
    recording_id = getattr(args, "recording_id", None) or cfg.outputs.rerun.recording_id
    host = given or default_host_name()
    return host, (host if (given or recording_id) else ""), recording_id


def open_lsl(cfg, args, err=sys.stderr, replay: bool = False):
    """The LSL output when ``--lsl`` or ``[outputs.lsl] enabled`` asks for it, else ``None``; raises
    :class:`~hmcs_daemon.sinks.lsl_api.LslUnavailable` (exit 2) without pylsl."""
    lsl = cfg.outputs.lsl
    if not (getattr(args, "lsl", False) or lsl.enabled):
        if getattr(args, "lsl_samples", False):
            raise ValueError("--lsl-samples needs --lsl (or [outputs.lsl] enabled = true)")
        return None
    from hmcs_daemon.sinks.lsl_sink import lsl_sink_from_config

    host, _, _ = host_identity(cfg, args)
    samples = bool(getattr(args, "lsl_samples", False) or lsl.samples)
    sink = lsl_sink_from_config(cfg, host=host, samples=samples, replay=replay)
    print(f"hmcs: publishing LSL streams as host {host!r} (source ids hmcs:{host}:<subject>:<node>"
          f"{', with samples' if samples else ''})", file=err)
    return sink


def open_sinks(cfg, args, err=sys.stderr, *, replay: bool = False) -> list:
    """Rerun, CSV and LSL sinks as asked for, and the body trackers feeding them the skeleton; prints
    where the data goes. ``replay``: the outputs wait for room instead of dropping (back-pressure), and
    the LSL output stamps the recorded times shifted to now.

    :raises hmcs_daemon.errors.OutputError: a Rerun file that cannot be written or a viewer that does
        not answer (one line naming it and the fix).
    """
    from hmcs_daemon.subjects import all_bones, body_trackers

    sinks = []
    from hmcs_daemon.pipeline import REPLAY_HISTORY_S

    # one per body (subject); a replay may run one node seconds ahead of another: wait for the other
    trackers = body_trackers(cfg, history_s=REPLAY_HISTORY_S) if replay else body_trackers(cfg)
    lsl_sink = open_lsl(cfg, args, err, replay=replay)  # first: a missing pylsl stops before anything opens
    if lsl_sink is not None:
        sinks.append(lsl_sink)
        for tracker in trackers:
            tracker.sinks.append(lsl_sink)
    plan = rerun_plan(cfg, args)
    if plan is not None:
        from hmcs_daemon.errors import OutputError
        from hmcs_daemon.sinks.rerun import EntityLayout, RerunSink, ViewerUnreachable

        subjects = {n.name: cfg.subject_of(n.name) for n in cfg.nodes if cfg.subject_of(n.name)}
        _, prefix_host, recording_id = host_identity(cfg, args)
        try:
            rr_sink = RerunSink(plan, nodes=[n.name for n in cfg.nodes], bones=all_bones(trackers),
                                layout=EntityLayout(host=prefix_host or None, subjects=subjects), replay=replay,
                                diagnostics_every=cfg.outputs.rerun.diagnostics_every,
                                file_manifest=cfg.outputs.rerun.file_manifest,
                                neutral=neutral_poses(cfg), joints=joint_names(cfg),
                                recording_id=recording_id or None)
        except ViewerUnreachable as e:
            raise OutputError(str(e)) from None
        except OSError as e:
            raise OutputError(e.strerror or str(e)) from None
        for line in rr_sink.messages:
            print(f"hmcs: {line}", file=err)
        sinks.append(rr_sink)
        for tracker in trackers:
            tracker.sinks.append(rr_sink)
    csv_dir = Path(args.csv) if getattr(args, "csv", None) else cfg.outputs.csv.dir
    if csv_dir is not None:
        from hmcs_daemon.sinks.csv_sink import CsvSink

        sinks.append(CsvSink(csv_dir))
        print(f"hmcs: writing fused outputs to {csv_dir}/<node>.csv", file=err)
    sinks.extend(t for t in trackers if t.sinks)
    return sinks


def neutral_poses(cfg) -> dict:
    """Node -> ``(N-pose orientation of its segment, the way its body faces)``, for every node on a
    body segment: the Rerun output shows their Euler angles as 0 / 0 / 0 in the N-pose."""
    from hmcs_daemon.body.skeleton import load_body

    out = {}
    for body in cfg.bodies:
        model = load_body(body.model)
        names = {s.name for s in model.segments}
        for n in cfg.nodes:
            if n.name in body.nodes and n.segment in names:
                out[n.name] = (model.calibration_pose(n.segment, "npose", body.forward), body.forward)
    return out


def joint_names(cfg) -> dict:
    """Subject (``None`` for the single body) -> the joints its angles will name (``elbow``,
    ``shoulder``), from each body model at the N-pose: the Rerun layout gets a panel per joint from
    the start."""
    from hmcs_daemon.body.joints import body_angles
    from hmcs_daemon.body.skeleton import load_body

    out = {}
    for body in cfg.bodies:
        model = load_body(body.model)
        driven = {n.segment for n in cfg.nodes if n.name in body.nodes and n.segment}
        q = {s.name: model.calibration_pose(s.name, "npose", body.forward) for s in model.segments
             if s.name in driven}
        keys = body_angles(model, q, body.forward) if q else {}
        out[body.name or None] = list(dict.fromkeys(k.partition(".")[0] for k in keys))
    return out


def serve_simulated(cfg, realtime: bool = True, loop: bool = True):
    """Start the simulator for the config's ``sim://`` nodes; returns ``(server or None, {name: url})``."""
    sim_nodes = [n for n in cfg.nodes if n.simulated]
    if not sim_nodes:
        return None, {}
    from hmcs_daemon.simulator.serve import NodeSpec, SimulatedNodeServer

    specs = [NodeSpec.from_url(n.transport, name=n.name, node_id=n.node_id) for n in sim_nodes]
    server = SimulatedNodeServer(specs, rate=cfg.filter.sample_rate, realtime=realtime, loop=loop)
    urls = server.start()
    return server, urls


def check_calibration_files(cfg) -> None:
    """Refuse to start when a node's calibration file is missing (the config only warns at load, so
    that ``hmcs calibrate --config`` can write the first one).

    :raises hmcs_daemon.errors.ConfigError: naming the config, the node and how to make the file.
    """
    from hmcs_daemon.errors import ConfigError

    where = cfg.path or "<config>"
    for i, n in enumerate(cfg.nodes):
        if n.calibration is not None and not n.calibration.is_file():
            raise ConfigError(
                f"{where}: nodes[{i}].calibration: {n.calibration} does not exist; make it with "
                f"`hmcs calibrate gyro|accel|mag RECORDING --node {n.name} --config {where}` "
                f"(see docs/calibration.md) or remove the key")


def without_missing_calibrations(cfg, err=sys.stderr):
    """``cfg`` with the calibration files that do not exist yet left out (each named on ``err``): for
    ``hmcs record``, which records the very data a first calibration is made from."""
    import dataclasses

    nodes = []
    for n in cfg.nodes:
        if n.calibration is not None and not n.calibration.is_file():
            print(f"hmcs: {n.name}: {n.calibration} does not exist yet; recording without it", file=err)
            n = dataclasses.replace(n, calibration=None)
        nodes.append(n)
    return dataclasses.replace(cfg, nodes=tuple(nodes))


def build_pipelines(cfg) -> dict:
    """Every node's pipeline (its calibration, alignment and filter); refuses missing calibration files."""
    from hmcs_daemon.pipeline import load_alignment_for, pipeline_from_config

    check_calibration_files(cfg)
    alignment = load_alignment_for(cfg)
    return {n.name: pipeline_from_config(n, cfg, alignment) for n in cfg.nodes}


class StopFlag:
    """SIGINT and SIGTERM set an event instead of killing the process, so files get closed."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        self._old: dict = {}

    def __enter__(self) -> "StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame) -> None:
        if self.event.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C while shutting down
        self.signal = signum
        self.event.set()

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def live_supervisor(cfg, links: list, pipelines: dict, sinks: list, recorder=None):
    """A :class:`~hmcs_daemon.supervisor.Supervisor` for live links with the config's ``[daemon]``
    settings (watchdog, queue size, reconnect back-off, fusion threads, shared I/O)."""
    from hmcs_daemon.supervisor import Supervisor

    d = cfg.daemon
    return Supervisor(links, pipelines, sinks, recorder=recorder, watchdog_s=d.watchdog_s,
                      queue_size=d.queue_size, backoff_initial_s=d.backoff_initial_s,
                      backoff_max_s=d.backoff_max_s, fusion_threads=d.fusion_threads, shared_io=d.shared_io,
                      read_pass_s=d.read_pass_s)


def run_session(sup, cfg, *, duration: float | None, show_status: bool, stop: StopFlag,
                err=sys.stderr, end_when_done: bool = False) -> None:
    """Start ``sup``, show the status lines, and stop on a signal, after ``duration`` seconds, or (with
    ``end_when_done``) when every link has ended; everything is flushed and closed on return."""
    from hmcs_daemon.status import StatusPrinter

    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"--duration must be a positive number of seconds, got {duration!r}")
    printer = StatusPrinter(err) if show_status else None
    period = cfg.daemon.status_period_s
    t_end = None if duration is None else time.monotonic() + duration
    try:
        with sup:
            while True:
                wait = period if t_end is None else max(0.0, min(period, t_end - time.monotonic()))
                if stop.event.wait(wait):
                    break
                if end_when_done and not sup.running:
                    break
                if printer is not None:
                    printer.show(sup.status(), outputs=sup.output_status())
                if t_end is not None and time.monotonic() >= t_end:
                    break
    finally:
        if printer is not None:
            printer.show(sup.status(), force=True, outputs=sup.output_status())
            printer.done()


def session_problems(sup) -> list[str]:
    """What went wrong in a finished session, one line each (empty: the job was done as asked):
    failed outputs, samples dropped because fusion fell behind, links that could never be set up or
    opened, corrupt records a recording's reader skipped, and nodes that connected but gave no sample."""
    problems = [f"output {o.name} failed: {o.failure}" for o in sup.failed_outputs]
    drops = sum(h.drops for h in sup.node_health.values())
    if drops:
        problems.append(f"{drops} samples dropped: fusion could not keep up")
    for name, lh in sup.link_health.items():
        if lh.connects == 0:
            problems.append(f"link {name} ({lh.spec.url}) never connected" +
                            (f": {lh.last_error}" if lh.last_error else ""))
        elif lh.state == "failed":
            problems.append(f"link {name} failed: {lh.last_error}")
        tc = lh.transport_counters
        if tc.get("corrupt_records"):
            problems.append(f"link {name}: {tc['corrupt_records']} corrupt record(s) skipped "
                            f"({tc.get('bytes_skipped', 0)} bytes; offsets in the warnings above)")
    for name, nh in sup.node_health.items():
        lh = nh.link
        if nh.outputs == 0 and lh.connects > 0:  # connected, yet nothing came of it
            what = (f"{lh.bytes_in} bytes arrived on link {lh.spec.name}, none decoded as {lh.spec.format}: is the "
                    f"format right?" if lh.bytes_in else f"link {lh.spec.name} delivered no data")
            problems.append(f"no sample was read from node {name} ({what})")
    return problems


def finish(sup, err=sys.stderr) -> int:
    """Print the session's problems on one line and return the exit code: 0 when none, else 1."""
    problems = session_problems(sup)
    if problems:
        print(f"hmcs: error: {'; '.join(problems)}", file=err)
    return 1 if problems else 0


def report_saved(sinks: list, sup, err=sys.stderr) -> None:
    """What each Rerun output delivered: ``saved PATH`` only for a file completely written that reads
    back, the rows a viewer got, shed or missed (the failures themselves come from :func:`finish`)."""
    from hmcs_daemon.sinks.rerun import RerunSink

    for sink in sinks:
        if isinstance(sink, RerunSink):
            for line in sink.summary():
                print(f"hmcs: {line}", file=err)


# ------------------------------------------------------------------------------------ command
def run(args: argparse.Namespace) -> int:
    from hmcs_daemon.supervisor import links_from_config

    cfg = load_config(args.config)
    err = sys.stderr
    if args.config is None:
        print("hmcs: running the built-in demo (two simulated arm nodes); Ctrl-C to stop", file=err)
    sinks: list = []
    recorder = None
    sup = None
    from hmcs_daemon.export.sink import LiveExports

    exports = LiveExports(cfg, args.export, args.vmc, err)
    with StopFlag() as stop:
        server, urls = serve_simulated(cfg)
        try:
            pipelines = build_pipelines(cfg)
            links = links_from_config(cfg, urls)
            record_dir = Path(args.record) if args.record else (
                cfg.outputs.recorder.dir if cfg.outputs.recorder.enabled else None)
            if record_dir is not None:
                from hmcs_daemon.sinks.recorder import Recorder

                # sample sources (lsl://) have no raw bytes: LabRecorder records those streams
                recorder = Recorder(record_dir, [ln for ln in links if not ln.url.startswith("lsl://")],
                                    config_path=args.config)
                print(f"hmcs: recording raw bytes to {recorder.directory}", file=err)
            sinks = open_sinks(cfg, args, err) + exports.sinks
            sup = live_supervisor(cfg, links, pipelines, sinks, recorder)
            run_session(sup, cfg, duration=args.duration, show_status=not args.no_status, stop=stop, err=err)
        finally:
            if server is not None:
                server.stop()
    report_saved(sinks, sup, err)
    code = finish(sup, err)
    if recorder is not None and not any(o.name == "recorder" for o in sup.failed_outputs):
        print(f"hmcs: recorded to {recorder.directory}; replay with: hmcs replay {recorder.directory}", file=err)
    exports.report(sup, err)
    return code
