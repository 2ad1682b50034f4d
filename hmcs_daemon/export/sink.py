"""The exports of a running daemon: ``.sto`` / ``.bvh`` written as the body moves (``[outputs.export]``,
``--export DIR``) and live VMC (``[outputs.vmc]``, ``--vmc HOST:PORT``).

One :class:`hmcs_daemon.pipeline.BodyTracker` with ``period_s=0`` pairs the segments (one frame per
pace-node sample) and hands every frame to the export files and the VMC sender. The files are a
lossless output (decisions.md): every frame is written in the fusion thread, buffered, and the files
are complete when the run stops (Ctrl-C, SIGTERM, ``--duration``), the BVH frame count filled in and the
OpenSense setup files written on close. A write that fails (disk full, folder gone) stops that export,
is reported, and makes the run exit 1; the other outputs go on. VMC is live: it sheds frames.
"""

from __future__ import annotations

import logging
import sys
import threading
from pathlib import Path

import numpy as np

from hmcs_daemon.export.writers import BodyExport
from hmcs_daemon.sinks.base import NodeOutput, Sink

log = logging.getLogger(__name__)


class ExportSink(Sink):
    """Writes every body frame (``handle_body``) to one :class:`BodyExport`."""

    def __init__(self, export: BodyExport) -> None:
        self.export = export
        self.failed: str | None = None
        self.written: dict[str, Path] = {}
        self._lock = threading.Lock()
        self._closed = False

    def handle(self, out: NodeOutput) -> None:
        pass

    def handle_body(self, t_dev: float, q_segments: dict[str, np.ndarray]) -> None:
        if not self.export.required <= q_segments.keys():
            return  # not every segment aligned yet
        with self._lock:
            if self._closed or self.failed is not None:
                return
            try:
                self.export.write(np.array([t_dev]), {k: np.asarray(q_segments[k])[None] for k in self.export.required})
            except (OSError, ValueError) as err:
                self.failed = f"{self.export.folder}: {err}"
                log.error("export stopped: %s", self.failed)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self.written = self.export.close()
            except OSError as err:
                self.failed = self.failed or f"{self.export.folder}: {err}"


class LiveExports:
    """The export and VMC sinks of one run, and the body tracker feeding them.

    :param cfg: the config (its ``[body]``, ``[outputs.export]``, ``[outputs.vmc]``).
    :param export_dir: ``--export DIR`` (overrides ``[outputs.export] dir``), or ``None``.
    :param vmc: ``--vmc HOST:PORT`` (overrides ``[outputs.vmc]``), or ``None``.
    :raises ValueError: an export or VMC without a body, a bad address, python-osc missing (before anything
        starts: exit 2).
    """

    def __init__(self, cfg, export_dir: str | None = None, vmc: str | None = None, err=sys.stderr) -> None:
        from hmcs_daemon.export.settings import parse_host_port

        self.sinks: list[Sink] = []
        self.exports: list[ExportSink] = []
        self.vmc = None
        ex = cfg.outputs.export
        folder = Path(export_dir) if export_dir else ex.dir
        address = None
        if vmc is not None:
            address = parse_host_port(vmc)
        elif cfg.outputs.vmc.enabled:
            address = (cfg.outputs.vmc.host, cfg.outputs.vmc.port)
        if folder is None and address is None:
            return
        what = "--export / [outputs.export]" if folder is not None else "--vmc / [outputs.vmc]"
        if cfg.body is None:
            raise ValueError(f"{cfg.path or '<config>'}: {what} needs the config's [body] (its model and the "
                             f"segments of the nodes)")
        if address is not None:
            from hmcs_daemon.export.vmc import require_python_osc

            require_python_osc()
        from hmcs_daemon.body.skeleton import load_body
        from hmcs_daemon.pipeline import BodyTracker

        skeleton = load_body(cfg.body.model)
        seg_nodes = {n.segment: n.name for n in cfg.nodes if n.segment}
        if not seg_nodes:
            raise ValueError(f"{cfg.path or '<config>'}: {what}: no node names a segment of body {skeleton.name!r}")
        unknown = sorted(set(ex.imu_names) - set(seg_nodes.values()))
        if unknown:
            raise ValueError(f"{cfg.path or '<config>'}: outputs.export.imu_names: no body node {', '.join(unknown)}")
        targets: list[Sink] = []
        if folder is not None:
            body_export = BodyExport(folder, skeleton.name, skeleton, seg_nodes, formats=ex.formats,
                                     rate=cfg.filter.sample_rate, forward=cfg.body.forward, model=ex.model,
                                     imu_names=ex.imu_names)
            sink = ExportSink(body_export)
            self.exports.append(sink)
            targets.append(sink)
            print(f"hmcs: exporting body {skeleton.name!r} to {', '.join(map(str, body_export.paths.values()))}",
                  file=err)
        if address is not None:
            from hmcs_daemon.export.vmc import VmcSink

            self.vmc = VmcSink(address[0], address[1], skeleton, cfg.body.forward, required=seg_nodes,
                               rate_hz=cfg.outputs.vmc.rate_hz)
            targets.append(self.vmc)
            print(f"hmcs: sending VMC bones ({', '.join(self.vmc.mapping.bones.values())}) to "
                  f"{address[0]}:{address[1]} at up to {cfg.outputs.vmc.rate_hz:g} Hz", file=err)
        tracker = BodyTracker(skeleton, targets, pace_node=next(n.name for n in cfg.nodes if n.segment),
                              period_s=0.0, forward=cfg.body.forward)
        tracker.skeleton_sinks = False
        # the tracker first (it feeds the others), then the sinks themselves, so they get closed
        self.sinks = [tracker, *targets]

    def report(self, err=sys.stderr) -> bool:
        """One line per output after the run; ``False`` when an export failed (exit 1)."""
        ok = True
        for s in self.exports:
            if s.failed is not None:
                print(f"hmcs: error: export failed: {s.failed}", file=err)
                ok = False
            elif s.written:
                print(f"hmcs: export wrote {s.export.frames} frames: "
                      f"{', '.join(str(p) for p in s.written.values())}", file=err)
        if self.vmc is not None:
            v = self.vmc
            print(f"hmcs: VMC sent {v.sent} frames to {v.address[0]}:{v.address[1]} ({v.shed} shed, "
                  f"{v.errors} send errors)", file=err)
        return ok
