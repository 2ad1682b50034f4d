"""``hmcs replay DUMP...``: run the live pipeline on recorded dumps (or plain raw byte dumps).

The replay transport returns every chunk with its recorded arrival time, so the decoder, the clock
mapping and the filter see exactly what the live run saw and the outputs are identical (compare
``--csv`` folders). A recording folder made by ``hmcs run --record DIR`` or ``hmcs record`` names
its nodes and config; plain raw dumps (``cat /dev/rfcomm0 > arm.bin``) become one node each, named
after the file, unless ``--config`` maps them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

HELP = "replay recorded dumps through the same pipeline (paced or as fast as possible)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dumps", nargs="+", metavar="DUMP",
                   help="dump files or recording folders (every *.dump inside); each dump's nodes are named "
                        "by its metadata. Raw byte files too (one node each, named after the file)")
    p.add_argument("--config", metavar="CONFIG",
                   help="config for filter and nodes (default: the one the recording names, else defaults)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=0.0,
                      help="replay speed: 1 = recorded time, 2 = twice as fast, 0 = as fast as possible (default)")
    pace.add_argument("--realtime", action="store_const", const=1.0, dest="speed", help="same as --speed 1")
    p.add_argument("--format", default="hmcs", help="wire format of raw byte dumps (default hmcs)")
    from hmcs_daemon.cli.run import add_output_arguments

    add_output_arguments(p)


def expand(paths: list[str]) -> list[Path]:
    """Dump files from files and folders (a folder gives its ``*.dump`` files, sorted)."""
    from hmcs_daemon.errors import UsageError
    from hmcs_daemon.sinks.recorder import SUFFIX

    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob(f"*{SUFFIX}"))
            if not found:
                raise UsageError(f"{p}: no *{SUFFIX} files in this folder")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise UsageError(f"{p}: no such file or folder")
    return out


def plan_replay(dump_paths: list[Path], config_path: str | None, raw_format: str, speed: float):
    """The config to run and the replay URL of each node: ``(config, {node name: url})``."""
    from drivers.dump import DumpReader
    from hmcs_daemon import config
    from hmcs_daemon.errors import ConfigError
    from hmcs_daemon.sinks.recorder import DEMO

    metas = [(p, DumpReader(p).metadata) for p in dump_paths]
    cfg = None
    if config_path is not None:
        cfg = config.load(config_path)
    else:
        refs = {m.get("config") for _, m in metas if m.get("config")}
        if len(refs) > 1:
            raise ConfigError(f"the dumps come from different configs ({', '.join(sorted(refs))}); name one "
                              f"with --config")
        if refs:
            ref = refs.pop()
            cfg = config.load_demo() if ref == DEMO else config.load(ref) if Path(ref).is_file() else None
    urls: dict[str, str] = {}
    ids: dict[str, int | None] = {}
    formats: dict[str, str] = {}
    for path, meta in metas:
        url = f"replay:{path.resolve()}?speed={speed:g}"
        for name, node_id in dump_nodes(path, meta):
            if name in urls:
                raise ConfigError(f"{path}: node {name!r} is in more than one dump")
            urls[name] = url
            ids[name] = node_id
            formats[name] = str(meta.get("wire_format") or raw_format)
    if cfg is None:
        # no config known: one node per recorded node with default settings, each on its own dump
        # (nodes sharing one dump are told apart by the ids the recording names)
        text = ""
        for n, url in urls.items():
            text += f'[[nodes]]\nname = "{_ident(n)}"\ntransport = {json.dumps(url)}\nformat = "{formats[n]}"\n'
            if ids[n] is not None:
                text += f"node_id = {ids[n]}\n"
        cfg = config.loads(text, source="<replay>")
        urls = {_ident(n): u for n, u in urls.items()}
    nodes = tuple(n for n in cfg.nodes if n.name in urls)
    missing = sorted(set(urls) - {n.name for n in nodes})
    if missing:
        raise ConfigError(f"{cfg.path or '<config>'}: the dumps hold nodes {', '.join(missing)}, which the "
                          f"config does not have")
    cfg = dataclasses.replace(cfg, nodes=nodes)
    save = cfg.outputs.rerun.save
    if save is not None:
        # never overwrite the live run's file with the replay's
        rr = dataclasses.replace(cfg.outputs.rerun, save=save.with_name(save.stem + "-replay.rrd"))
        cfg = dataclasses.replace(cfg, outputs=dataclasses.replace(cfg.outputs, rerun=rr))
    return cfg, urls


def dump_nodes(path: Path, meta: dict) -> list[tuple[str, int | None]]:
    """The nodes a dump holds, ``[(name, node id or None)]``, from its metadata: ``nodes`` (id -> name,
    written by ``hmcs record`` / ``--record``), else ``node`` (any dump writer) with ``node_id`` when
    given, else one node named after the file (a plain raw dump)."""
    nodes = meta.get("nodes")
    if isinstance(nodes, dict) and nodes:
        out = []
        for key, name in nodes.items():
            node_id = int(key) if str(key).isdigit() else None
            out.append((str(name), node_id))
        if len(out) == 1:
            out = [(out[0][0], out[0][1] if out[0][1] is not None else _int_or_none(meta.get("node_id")))]
        return out
    name = meta.get("node")
    if isinstance(name, str) and name:
        return [(name, _int_or_none(meta.get("node_id")))]
    return [(path.stem, None)]


def _int_or_none(v) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255 else None


def _ident(name: str) -> str:
    out = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return out if out and not out[0].isdigit() else f"n_{out}"


def run(args: argparse.Namespace) -> int:
    from hmcs_daemon.cli.run import StopFlag, build_pipelines, finish, open_sinks, report_saved, run_session
    from hmcs_daemon.supervisor import Supervisor, links_from_config

    if not (args.speed >= 0 and math.isfinite(args.speed)):
        raise ValueError(f"--speed must be a number >= 0 (0 = as fast as possible), got {args.speed!r}")
    dumps = expand(args.dumps)
    cfg, urls = plan_replay(dumps, args.config, args.format, args.speed)
    err = sys.stderr
    print(f"hmcs: replaying {len(dumps)} dump(s) for nodes {', '.join(urls)} "
          f"({'as fast as possible' if args.speed == 0 else f'at {args.speed:g}x'})", file=err)
    sinks: list = []
    from hmcs_daemon.export.sink import LiveExports

    exports = LiveExports(cfg, args.export, args.vmc, err, replay=True)
    with StopFlag() as stop:
        pipelines = build_pipelines(cfg)
        links = links_from_config(cfg, urls)
        sinks = open_sinks(cfg, args, err, replay=True) + exports.sinks
        d = cfg.daemon
        sup = Supervisor(links, pipelines, sinks, watchdog_s=0, reconnect=False, lossless=True,
                         measure_latency=False, queue_size=d.queue_size, fusion_threads=d.fusion_threads,
                         shared_io=d.shared_io, read_pass_s=d.read_pass_s)
        run_session(sup, cfg, duration=args.duration, show_status=not args.no_status, stop=stop, err=err,
                    end_when_done=True)
    total = sum(h.outputs for h in sup.node_health.values())
    print(f"hmcs: replay done, {total} fused samples", file=err)
    report_saved(sinks, sup, err)
    code = finish(sup, err)
    exports.report(sup, err)
    return code
