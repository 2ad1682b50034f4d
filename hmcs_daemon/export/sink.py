"""The exports of a running daemon: ``.sto`` / ``.bvh`` written as the body moves (``[outputs.export]``,
``--export DIR``) and live VMC (``[outputs.vmc]``, ``--vmc HOST:PORT``).

Each is one output of the supervisor (:mod:`hmcs_daemon.sinks.base`): a :class:`BodyFramesOutput`, a
body tracker with ``period_s=0`` that pairs the body's segments (one frame per pace-node sample) in the
output's own thread and hands every frame to its target. The export files are a lossless output: the
files are complete when the run stops (Ctrl-C, SIGTERM, ``--duration``), with the BVH frame count filled
in and the OpenSense setup files written on close; a write that fails, or an export that cannot keep up,
fails that output only (reported, exit 1). VMC is a live output: it sheds frames when behind.
One export (files named after the body) per body of the config; VMC sends one body.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from hmcs_daemon.export.writers import BodyExport
from hmcs_daemon.pipeline import BodyTracker
from hmcs_daemon.sinks.base import NodeOutput, Sink


class ExportTarget(Sink):
    """Writes every body frame (``handle_body``) to one :class:`BodyExport`; errors propagate (they fail
    the output that calls it)."""

    def __init__(self, export: BodyExport) -> None:
        self.export = export
        self.required = export.required
        self.written: dict[str, Path] = {}

    def handle(self, out: NodeOutput) -> None:
        pass

    def handle_body(self, t_dev: float, q_segments: dict[str, np.ndarray]) -> None:
        if self.export.required <= q_segments.keys():  # else: not every segment aligned yet
            self.export.write(np.array([t_dev]), {k: np.asarray(q_segments[k])[None] for k in self.export.required})

    def close(self) -> None:
        if not self.written:
            self.written = self.export.close()


#: how long a live export waits for a segment whose samples come late (a Bluetooth link holds samples
#: back for up to about a second): its frames are written that much later, and right
EXPORT_HISTORY_S = 2.0


class BodyFramesOutput(BodyTracker):
    """One body's frames to one target (:class:`ExportTarget` or :class:`hmcs_daemon.export.vmc.VmcSink`),
    as an output of its own: ``lossless`` and ``name`` from the target, which it closes.

    :param history_s: how long a late segment is waited for (the tracker's ``history_s``).
    """

    def __init__(self, body, skeleton, target: Sink, name: str, history_s: float = 0.5) -> None:
        super().__init__(skeleton, [target], pace_node=body.nodes[0] if body.nodes else None, period_s=0.0,
                         forward=body.forward, nodes=body.nodes, subject=body.name, history_s=history_s)
        self.skeleton_sinks = False
        self.target = target
        self.lossless = target.lossless
        self._name = name
        #: segments every frame needs: none is emitted before each has a sample (a frame emitted without
        #: one could not be written and would be lost)
        self.required = frozenset(getattr(target, "required", ()))

    def _pick(self):
        if not self.required <= self._hist.keys():
            return None
        return super()._pick()

    @property
    def name(self) -> str:
        return self._name

    def close(self) -> None:
        self.target.close()


class CollectedExport(Sink):
    """A replay's export: every aligned output kept (:class:`hmcs_daemon.export.body_frames.FrameCollector`)
    and the files written on close, paired exactly as ``hmcs export`` pairs them. A replay as fast as
    possible lets one node's outputs run seconds ahead of another's, more than a live tracker waits for;
    a replay has every sample, so nothing needs to be guessed live."""

    def __init__(self, body, export: BodyExport, rate: float, name: str) -> None:
        from hmcs_daemon.export.body_frames import FrameCollector

        pace = next((n for n in body.nodes if n in export.segment_nodes.values()), None)
        self.collector = FrameCollector(pace_node=pace, rate=rate, nodes=body.nodes)
        self.target = ExportTarget(export)
        self._name = name

    @property
    def name(self) -> str:
        return self._name

    def handle(self, out: NodeOutput) -> None:
        self.collector.handle(out)

    def close(self) -> None:
        if self.target.written:
            return
        frames = self.collector.frames()
        ex = self.target.export
        if len(frames) and ex.required <= frames.segments.keys():
            ex.write_frames(frames)
        self.target.close()


def _segment_nodes(cfg, body) -> dict[str, str]:
    return {n.segment: n.name for n in cfg.nodes if n.name in body.nodes and n.segment}


class LiveExports:
    """The export and VMC outputs of one run.

    :param cfg: the config (its bodies, ``[outputs.export]``, ``[outputs.vmc]``).
    :param export_dir: ``--export DIR`` (overrides ``[outputs.export] dir``), or ``None``.
    :param vmc: ``--vmc HOST:PORT`` (overrides ``[outputs.vmc]``), or ``None``.
    :param replay: the run is a replay: the export files are paired from every sample at the end
        (:class:`CollectedExport`) instead of live.
    :raises hmcs_daemon.errors.UsageError: an export or VMC without a body, a bad address or body name,
        python-osc missing (before anything starts: exit 2).
    :raises hmcs_daemon.errors.OutputError: an export file that cannot be created (exit 1).
    """

    def __init__(self, cfg, export_dir: str | None = None, vmc: str | None = None, err=None, *,
                 replay: bool = False) -> None:
        from hmcs_daemon.body.skeleton import load_body
        from hmcs_daemon.errors import UsageError
        from hmcs_daemon.export.settings import parse_host_port

        err = sys.stderr if err is None else err  # looked up now: a test's captured stream changes
        self.sinks: list[Sink] = []
        self.exports: list[ExportTarget] = []
        self.vmc = None
        ex, vc = cfg.outputs.export, cfg.outputs.vmc
        folder = Path(export_dir) if export_dir else ex.dir
        address = parse_host_port(vmc) if vmc is not None else (vc.host, vc.port) if vc.enabled else None
        if folder is None and address is None:
            return
        where = cfg.path or "<config>"
        what = "--export / [outputs.export]" if folder is not None else "--vmc / [outputs.vmc]"
        if not cfg.bodies:
            raise UsageError(f"{where}: {what} needs a body in the config ([body] or [[bodies]]: its model "
                             f"and the segments of the nodes)")
        bodies = [(b, load_body(b.model), _segment_nodes(cfg, b)) for b in cfg.bodies]
        for b, skel, seg_nodes in bodies:
            if not seg_nodes:
                raise UsageError(f"{where}: {what}: no node names a segment of body {b.name or skel.name!r}")
        all_nodes = {n for _, _, sn in bodies for n in sn.values()}
        unknown = sorted(set(ex.imu_names) - all_nodes)
        if unknown:
            raise UsageError(f"{where}: outputs.export.imu_names: no body node {', '.join(unknown)}")
        vmc_body = None
        if address is not None:
            from hmcs_daemon.export.vmc import VmcSink, require_python_osc

            require_python_osc()
            if vc.body:
                vmc_body = next((x for x in bodies if x[0].name == vc.body), None)
                if vmc_body is None:
                    raise UsageError(f"{where}: outputs.vmc.body: no body {vc.body!r} (bodies: "
                                     f"{', '.join(x[0].name for x in bodies)})")
            elif len(bodies) > 1:
                raise UsageError(f"{where}: VMC sends one avatar and the config has {len(bodies)} bodies; name "
                                 f"one in [outputs.vmc] body")
            else:
                vmc_body = bodies[0]
        if folder is not None:
            for b, skel, seg_nodes in bodies:
                stem = b.name or skel.name
                try:
                    body_export = BodyExport(folder, stem, skel, seg_nodes, formats=ex.formats,
                                             rate=cfg.filter.sample_rate, forward=b.forward, model=ex.model,
                                             imu_names={k: v for k, v in ex.imu_names.items()
                                                        if k in seg_nodes.values()})
                except OSError as e:
                    from hmcs_daemon.errors import OutputError
                    from hmcs_daemon.sinks.base import describe_error

                    raise OutputError(f"export of body {stem!r} cannot start: {describe_error(e)}") from e
                if replay:
                    out = CollectedExport(b, body_export, cfg.filter.sample_rate, f"export {stem}")
                else:
                    out = BodyFramesOutput(b, skel, ExportTarget(body_export), f"export {stem}",
                                           history_s=EXPORT_HISTORY_S)
                self.exports.append(out.target)
                self.sinks.append(out)
                print(f"hmcs: exporting body {stem!r} to {', '.join(map(str, body_export.paths.values()))}",
                      file=err)
        if vmc_body is not None:
            b, skel, seg_nodes = vmc_body
            self.vmc = VmcSink(address[0], address[1], skel, b.forward, required=seg_nodes, rate_hz=vc.rate_hz)
            self.sinks.append(BodyFramesOutput(b, skel, self.vmc, "vmc"))
            print(f"hmcs: sending VMC bones ({', '.join(self.vmc.mapping.bones.values())}) to "
                  f"{address[0]}:{address[1]} at up to {vc.rate_hz:g} Hz", file=err)

    def report(self, sup=None, err=None) -> None:
        """What the exports wrote and what VMC sent (failures are the supervisor's summary)."""
        err = sys.stderr if err is None else err
        failed = {o.name for o in sup.failed_outputs} if sup is not None else set()
        for out, target in zip((s for s in self.sinks if isinstance(s.target, ExportTarget)), self.exports):
            if out.name not in failed and target.written:
                print(f"hmcs: export wrote {target.export.frames} frames: "
                      f"{', '.join(str(p) for p in target.written.values())}", file=err)
        if self.vmc is not None:
            v = self.vmc
            shed = next((o.shed for o in sup.output_status() if o.name == "vmc"), 0) if sup is not None else 0
            print(f"hmcs: VMC sent {v.sent} frames to {v.address[0]}:{v.address[1]} ({shed} shed, "
                  f"{v.errors} send errors)", file=err)
