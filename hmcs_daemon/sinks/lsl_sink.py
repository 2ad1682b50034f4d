"""The Lab Streaming Layer output: every node's orientation (and optionally its samples) and every
body's joint angles as LSL streams, stamped with the time each sample was measured.

Streams (names and ids from :mod:`hmcs_daemon.sinks.lsl_api`; ``<host>`` is ``--host-name`` or the
machine's name, ``<subject>`` the ``[[bodies]]`` name or empty):

========================  ==============  ==========================================  =====================
stream                    type            channels (``cf_float32`` unless noted)      ``source_id``
========================  ==============  ==========================================  =====================
orientation, per node     ``MoCap``       ``qw, qx, qy, qz``: the segment orientation  ``hmcs:<host>:<subject>:<node>``
                                          (sensor orientation without an alignment),
                                          body to ENU earth, Hamilton, scalar first
samples, per node         ``IMU``         ``gx..gz`` rad/s, ``ax..az`` m/s^2, ``mx..mz``  ``...:<node>:samples``
(``samples = true``)                      uT (NaN without a fresh reading), ``mag_fresh``,
                                          ``t_dev`` s, ``seq`` (``cf_double64``)
joint angles, per body    ``JointAngles`` one channel per joint angle, degrees            ``hmcs:<host>:<subject>:joints``
========================  ==============  ==========================================  =====================

Every stream's ``desc`` holds ``channels/channel`` (``label``, ``unit``, ``type``), ``acquisition``
(manufacturer, model, version) and ``hmcs`` (host, subject, node, segment, filter, frame conventions).

Timestamps: a sample's device time mapped onto the host clock by the node's clock mapping
(``extra["t_host_mapped"]``), then onto ``pylsl.local_clock()`` (:class:`LslClock`): the moment the
sample was measured, not when it was fused or sent. A replay has no live clock to follow: it publishes
the recorded mapped times shifted by one constant so that the first sample is stamped with the
replay's start.

A live output: ``push_sample`` copies into liblsl's buffer and never waits for a consumer (a consumer
more than ``max_buffered`` seconds behind loses its oldest samples inside liblsl).
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Iterable, Sequence

from hmcs_daemon.sinks.base import NodeOutput, Sink
from hmcs_daemon.sinks.lsl_api import (ANGLES_TYPE, ORIENTATION_CHANNELS, ORIENTATION_TYPE, SAMPLE_CHANNELS,
                                       SAMPLES_TYPE, LslClock, import_pylsl, source_id, stream_name)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LslNode:
    """What the LSL output needs of one node."""

    name: str
    segment: str = ""
    subject: str = ""
    rate: float = 100.0


@dataclass(frozen=True)
class LslBody:
    """What the LSL output needs of one body: its subject, its joint-angle names and its pace node
    (whose clock mapping stamps the joint angles, which the body tracker times by that node's device
    time)."""

    subject: str
    angles: tuple[str, ...]
    pace_node: str


class LslSink(Sink):
    """Publishes node orientations, optionally node samples, and joint angles over LSL.

    :param nodes: the nodes to publish (an outlet each, made now so consumers find them at once).
    :param bodies: the bodies whose joint angles are published (one outlet each).
    :param host: ``<host>`` of names and ids. :param filter_name: the filter, for ``desc``.
    :param samples: also publish each node's samples stream.
    :param replay: stamp with recorded times shifted to now (see the module docstring).
    :param max_buffered: seconds of data liblsl keeps for a slow consumer.
    :param pylsl: the ``pylsl`` module (default :func:`import_pylsl`).
    """

    lossless = False  # a live output: it may shed, never hold up acquisition

    def __init__(self, nodes: Sequence[LslNode], bodies: Sequence[LslBody] = (), *, host: str,
                 filter_name: str = "", samples: bool = False, replay: bool = False, max_buffered: int = 60,
                 pylsl=None) -> None:
        from hmcs_daemon import __version__

        self._lsl = lsl = pylsl if pylsl is not None else import_pylsl()
        self.host = host
        self.version = __version__
        self.filter_name = filter_name
        self.replay = replay
        self.clock = LslClock(lsl.local_clock)  # host -> LSL time
        self._shift: float | None = None  # replay: LSL time minus recorded mapped time
        self._lock = threading.Lock()
        self._closed = False
        self.pushed: dict[str, int] = {}
        self.skipped = 0  # outputs without a usable time (cannot be placed on LSL's clock)
        self._orient: dict[str, object] = {}
        self._samples: dict[str, object] = {}
        self._angles: dict[str, tuple[object, tuple[str, ...], str]] = {}
        self._offset: dict[str, float] = {}  # node -> mapped host time minus device time, latest
        for n in nodes:
            info = self._info(stream_name(host, n.subject, n.name), ORIENTATION_TYPE, ORIENTATION_CHANNELS,
                              ("", "", "", ""), n.rate, lsl.cf_float32, source_id(host, n.subject, n.name), n,
                              "orientation")
            self._orient[n.name] = lsl.StreamOutlet(info, max_buffered=max_buffered)
            self.pushed[n.name] = 0
            if samples:
                info = self._info(stream_name(host, n.subject, n.name, "samples"), SAMPLES_TYPE,
                                  [c for c, _ in SAMPLE_CHANNELS], [u for _, u in SAMPLE_CHANNELS], n.rate,
                                  lsl.cf_double64, source_id(host, n.subject, n.name, "samples"), n, "samples")
                self._samples[n.name] = lsl.StreamOutlet(info, max_buffered=max_buffered)
        for b in bodies:
            if not b.angles:
                continue
            info = self._info(stream_name(host, b.subject, "joints"), ANGLES_TYPE, b.angles, ["deg"] * len(b.angles),
                              lsl.IRREGULAR_RATE, lsl.cf_float32, source_id(host, b.subject, "joints"),
                              LslNode("joints", "", b.subject), "joint_angles")
            self._angles[b.subject] = (lsl.StreamOutlet(info, max_buffered=max_buffered), b.angles, b.pace_node)

    # ------------------------------------------------------------------ stream metadata
    def _info(self, name: str, kind: str, labels: Iterable[str], units: Iterable[str], rate: float, fmt: int,
              sid: str, node: LslNode, what: str):
        labels, units = list(labels), list(units)
        info = self._lsl.StreamInfo(name, kind, len(labels), rate, fmt, sid)
        desc = info.desc()
        chans = desc.append_child("channels")
        for label, unit in zip(labels, units):
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            if unit:
                ch.append_child_value("unit", unit)
            ch.append_child_value("type", _channel_type(what, label))
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "HMCS")
        acq.append_child_value("model", "MPU6050+HMC5883L")
        acq.append_child_value("version", self.version)
        h = desc.append_child("hmcs")
        for key, value in (("version", self.version), ("host", self.host), ("subject", node.subject),
                           ("node", node.name if what != "joint_angles" else ""), ("segment", node.segment),
                           ("stream", what), ("filter", self.filter_name)):
            h.append_child_value(key, value)
        conv = h.append_child("conventions")
        conv.append_child_value("frame", "ENU (x East, y North, z Up)")
        conv.append_child_value("quaternion", "Hamilton, scalar first [w, x, y, z]")
        conv.append_child_value("maps", "body to earth: v_earth = q * v_body * q^-1")
        conv.append_child_value("timestamps", "measurement time (device time mapped onto local_clock)")
        if what == "orientation":
            conv.append_child_value("orientation", "segment orientation after sensor-to-segment alignment "
                                                   "(the sensor's orientation when the node has none)")
        return info

    # ------------------------------------------------------------------ data
    def _stamp(self, t_mapped: float) -> float:
        if not self.replay:
            return self.clock.to_lsl(t_mapped)
        if self._shift is None:
            self._shift = self._lsl.local_clock() - t_mapped
        return t_mapped + self._shift

    def handle(self, out: NodeOutput) -> None:
        outlet = self._orient.get(out.node)
        if outlet is None or self._closed:
            return
        s = out.sample
        t = s.extra.get("t_host_mapped", math.nan) if s.extra else math.nan
        if not math.isfinite(t):
            t = out.t_arrival
        if not math.isfinite(t):
            self.skipped += 1
            return
        with self._lock:  # the replay shift is taken once, for every node
            ts = self._stamp(t)
        self._offset[out.node] = t - s.t_dev
        q = out.q_segment
        outlet.push_sample([float(q[0]), float(q[1]), float(q[2]), float(q[3])], ts)
        self.pushed[out.node] += 1
        so = self._samples.get(out.node)
        if so is not None:
            g, a, m = s.gyr, s.acc, s.mag
            fresh = m is not None
            row = [float(g[0]), float(g[1]), float(g[2]), float(a[0]), float(a[1]), float(a[2])]
            row += [float(m[0]), float(m[1]), float(m[2])] if fresh else [math.nan] * 3
            row += [1.0 if fresh else 0.0, float(s.t_dev), float(s.seq)]
            so.push_sample(row, ts)

    def handle_skeleton(self, t_dev: float, joints, angles, subject: str = "") -> None:
        entry = self._angles.get(subject)
        if entry is None or self._closed:
            return
        outlet, names, pace = entry
        off = self._offset.get(pace)
        if off is None:
            self.skipped += 1
            return
        with self._lock:
            ts = self._stamp(t_dev + off)
        outlet.push_sample([float(angles.get(k, math.nan)) for k in names], ts)

    def close(self) -> None:
        """Destroy the outlets (consumers see the streams end). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._orient.clear()
        self._samples.clear()
        self._angles.clear()


def _channel_type(what: str, label: str) -> str:
    if what == "orientation":
        return "Orientation"
    if what == "joint_angles":
        return "Angle"
    return {"g": "AngularVelocity", "a": "Acceleration", "m": "MagneticField"}.get(label[0], "Misc") \
        if label not in ("mag_fresh", "t_dev", "seq") else "Misc"


def body_angle_names(skeleton, segments: Sequence[str], forward: str = "+x") -> tuple[str, ...]:
    """The joint-angle names a body with nodes on ``segments`` reports (the channels of its stream)."""
    from hmcs_daemon.body.joints import body_angles

    qs = {seg: skeleton.calibration_pose(seg, "npose", forward) for seg in segments}
    return tuple(body_angles(skeleton, qs, forward))


def lsl_sink_from_config(cfg, *, host: str, samples: bool, replay: bool) -> LslSink:
    """The LSL output of config ``cfg``: every node, and the joint angles of every body."""
    from hmcs_daemon.body.skeleton import load_body

    nodes = [LslNode(n.name, n.segment, cfg.subject_of(n.name), cfg.filter.sample_rate) for n in cfg.nodes]
    bodies = []
    for b in cfg.bodies:
        segs = [cfg.node(n).segment for n in b.nodes if cfg.node(n).segment]
        if b.nodes:
            bodies.append(LslBody(b.name, body_angle_names(load_body(b.model), segs, b.forward), b.nodes[0]))
    return LslSink(nodes, bodies, host=host, filter_name=cfg.filter.name, samples=samples, replay=replay)
