"""The simulated experiments: the paper's section 4 and its human use.

=================  ===================================================================  ==========
name               what happens                                                         nodes
=================  ===================================================================  ==========
``static``         sensor still at a random tilt and heading                            1
``static_magnetic`` still, while a magnet is waved near it in four bursts of 2-4x the     1
                   Earth field (the strongest overflow the HMC5883L at GN=1)
``sudden``         still, then sharp jolts: 0.4-1.2 s bursts of 1-2.5 g linear           1
                   acceleration with small rotations, magnetically clean
``arm_swing``      upper arm and forearm as two linked segments: rest, then swinging    2
                   with elbow flexion, up to about 300 deg/s, two phases of pace
``slow_rotation``  a sensor turning slowly, about 2 deg/s in heading and up to          1
                   1.5 deg/s in tilt
``arm_demo``       ``arm_swing`` with the wearer facing North and resting in the exact    2
                   N-pose (all joint angles zero) for the first 10 s, so a start-up
                   N-pose alignment finds the true mounting (the demo's scenario; not
                   in the accuracy benchmark's default set)
=================  ===================================================================  ==========

The scenarios that reproduce one mechanism each (gyroscope clipping, fast spins, running, magnetic
disturbance while moving, a large uncalibrated bias, an attached magnet, a spatially varying indoor
field) are in :mod:`hmcs_daemon.simulator.mechanisms`, registered here with :func:`register`.

Every scenario but ``gyro_bias_moving`` (picked up 2 s after power-on) starts with the sensor at rest
for at least 10 s, which is its documented convergence window: error statistics are taken after
``convergence_s`` (10 s for all). Random choices (initial orientation, jolt directions, magnet
strength, gyroscope bias) come from the seed only.

Segment frames in ``arm_swing`` (the body model's ground truth): x lateral (to the right of a right
arm), y forward, z along the segment towards the proximal joint; the identity is the arm hanging
straight down with the wearer facing north. The elbow angle is flexion about the segment x axis
(0 = straight, positive = forearm forward and up). Each sensor is strapped with its z axis pointing
out of the segment (segment +x) and its x axis down the segment.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator import signals as sg
from hmcs_daemon.simulator.motion import NodeMotion, RotationChain, attached_position, signal_position
from hmcs_daemon.simulator.sensors import Disturbance, EarthField, NodeTrace, SensorConfig, simulate_node

X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
DEG = math.pi / 180.0


@dataclass
class NodeSetup:
    """One node of a scenario: its name, wire id, motion and local magnetic disturbance.

    ``sensor`` overrides fields of the run's :class:`SensorConfig` for this node (for example
    ``{"gyro_range_dps": 500}`` for a node whose gyroscope clips, or a ``hard_iron_ut`` offset for a
    magnet attached to it): the mechanism a scenario reproduces stays present whatever the caller passes.
    """

    name: str
    node_id: int
    motion: NodeMotion
    disturbance: Disturbance | None = None
    sensor: dict[str, Any] = field(default_factory=dict)


@dataclass
class ScenarioSetup:
    nodes: list[NodeSetup]
    #: extra ground truth: name -> function of time (N,) -> (N,) (for example the elbow angle, rad)
    extra: dict[str, Callable[[np.ndarray], np.ndarray]] = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    build: Callable[[float, np.random.Generator], ScenarioSetup]
    duration_s: float = 60.0
    convergence_s: float = 10.0
    #: the matching column of the paper's Table 1, or "" when the paper has none
    paper_column: str = ""
    #: measured by the accuracy benchmark by default (``arm_demo`` repeats ``arm_swing`` for the demo)
    benchmark: bool = True
    #: the group left out together by leave-one-out tuning (variants of one mechanism); "" = the name
    family: str = ""
    #: seconds the node is still at the start; ``None`` = the whole convergence window (every scenario
    #: but ``gyro_bias_moving``, which is picked up right after power-on)
    still_s: float | None = None

    @property
    def still_time(self) -> float:
        """Seconds of rest at the start (see :attr:`still_s`)."""
        return self.convergence_s if self.still_s is None else self.still_s

    @property
    def group(self) -> str:
        """The scenario's family, or its own name when it has none."""
        return self.family or self.name


@dataclass
class SimResult:
    """One simulated run: per-node traces (see :class:`NodeTrace`) and scenario-level truth."""

    scenario: str
    description: str
    seed: int
    rate: float
    duration: float
    convergence_s: float
    earth: EarthField
    nodes: dict[str, NodeTrace]
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        return next(iter(self.nodes.values())).t

    def after_convergence(self) -> np.ndarray:
        """(N,) bool: samples at or after the convergence window."""
        return self.t >= self.convergence_s


def _still(q0: np.ndarray) -> NodeMotion:
    return NodeMotion(RotationChain([q0]))


def _random_pose(rng: np.random.Generator, max_tilt_deg: float = 10.0) -> np.ndarray:
    roll, pitch = rng.uniform(-max_tilt_deg, max_tilt_deg, 2) * DEG
    yaw = rng.uniform(-180.0, 180.0) * DEG
    return quat.from_euler(roll, pitch, yaw)


def _build_static(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    return ScenarioSetup([NodeSetup("node", 1, _still(_random_pose(rng)))])


def _burst_times(start: float, end: float, count: int) -> list[float]:
    return list(np.linspace(start, end, count + 1)[:-1])


def _build_static_magnetic(duration: float, rng: np.random.Generator, earth_strength: float = 50.0) -> ScenarioSetup:
    q0 = _random_pose(rng)
    n_bursts = 4
    span = max(duration - 15.0, 8.0)
    starts = _burst_times(15.0, 15.0 + span, n_bursts)
    length = min(5.0, 0.6 * span / n_bursts)
    peaks = rng.permutation(np.array([2.0, 2.5, 3.0, 4.0]))[:n_bursts] * earth_strength
    phases = rng.uniform(0, 2 * math.pi, (n_bursts, 3))
    windows = [sg.Window(s, s + length, min(0.8, length / 3)) for s in starts]

    def disturbance(t: np.ndarray) -> np.ndarray:
        out = np.zeros((t.shape[0], 3))
        for w, peak, ph in zip(windows, peaks, phases):
            env = w.value(t)
            if not np.any(env):
                continue
            # the magnet is waved: its direction sweeps and its distance (so strength) pulses
            az = ph[0] + 1.2 * np.sin(2 * math.pi * 0.7 * t + ph[1])
            el = 0.6 * np.sin(2 * math.pi * 0.45 * t + ph[2])
            mag = peak * (0.65 + 0.35 * np.sin(2 * math.pi * 1.1 * t + ph[1]))
            d = np.stack((np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)), axis=-1)
            out += (env * mag)[:, None] * d
        return out

    return ScenarioSetup([NodeSetup("node", 1, _still(q0), disturbance)])


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _build_sudden(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    q0 = _random_pose(rng)
    starts = np.arange(12.0, duration - 3.0, 4.0)
    pos_terms: list[list[sg.Signal]] = [[], [], []]
    rot_terms: list[list[sg.Signal]] = [[], [], []]
    for i, s in enumerate(starts):
        jolt = i % 3 != 2  # two short jolts, then a longer shake
        dur, freq = (0.4, 5.0) if jolt else (1.2, 3.0)
        peak_acc = rng.uniform(1.0, 2.5) * 9.81  # m/s^2
        w = 2 * math.pi * freq
        amp = peak_acc / (w * w)
        d = _unit(rng)
        for k in range(3):
            pos_terms[k].append(sg.Burst(s, dur, freq, amp * d[k]))
        rot_amp = rng.uniform(2.0, 8.0) * DEG
        r = _unit(rng)
        for k in range(3):
            rot_terms[k].append(sg.Burst(s, dur, freq, rot_amp * r[k]))
    chain = RotationChain([q0, (X, sg.total(rot_terms[0])), (Y, sg.total(rot_terms[1])), (Z, sg.total(rot_terms[2]))])
    pos = signal_position(*(sg.total(p) for p in pos_terms))
    return ScenarioSetup([NodeSetup("node", 1, NodeMotion(chain, pos))])


def _build_arm_swing(duration: float, rng: np.random.Generator, npose_start: bool = False) -> ScenarioSetup:
    """The swinging arm. ``npose_start``: the wearer faces North and rests in the exact N-pose (every
    joint angle zero) instead of a relaxed pose 10-20 degrees from it, and the relaxed offsets come in
    with the swing and go again with it (``arm_demo``, for an N-pose alignment at start-up)."""
    rest = 10.0
    end = max(duration - 4.0, rest + 8.0)
    mid = rest + 0.5 * (end - rest)
    win_a = sg.Window(rest, mid - 0.5, 1.5)
    win_b = sg.Window(mid + 0.5, end, 1.5)
    heading = rng.uniform(-180.0, 180.0) * DEG
    fa, fb = 0.9, 1.1  # swing frequencies, Hz
    ph = rng.uniform(0, 2 * math.pi)
    # the relaxed pose's offsets from the N-pose: constant, or only while swinging
    relaxed = sg.Const(1.0) if not npose_start else win_a + win_b
    if npose_start:
        heading = 0.0
    flexion = relaxed * (10 * DEG) + win_a * sg.Sine(35 * DEG, fa, ph) + win_b * sg.Sine(30 * DEG, fb, ph)
    abduction = -(relaxed * (10 * DEG) + (win_a + win_b) * sg.Sine(6 * DEG, 0.45, ph))
    int_rot = (win_a + win_b) * sg.Sine(10 * DEG, 0.9, ph + 1.0)
    elbow = (relaxed * (20 * DEG) + win_a * (sg.Const(35 * DEG) + sg.Sine(30 * DEG, fa, ph + math.pi / 2))
             + win_b * (sg.Const(40 * DEG) + sg.Sine(32 * DEG, fb, ph + math.pi / 2)))
    pronation = (win_a + win_b) * sg.Sine(20 * DEG, 0.55, ph + 2.0)

    upper = RotationChain([(Z, sg.Const(heading)), (X, flexion), (Y, abduction), (Z, int_rot)])
    fore = upper.then((X, elbow), (Z, pronation))
    mount = quat.from_axis_angle(np.array(Y), math.pi / 2)  # sensor x down the segment, z lateral
    shoulder = signal_position(None, None, sg.Const(1.40))
    elbow_pos = attached_position(shoulder, upper, (0.0, 0.0, -0.30))
    upper_node = NodeMotion(upper.then(mount), attached_position(shoulder, upper, (0.045, 0.0, -0.15)), segment=upper)
    fore_node = NodeMotion(fore.then(mount), attached_position(elbow_pos, fore, (0.0, 0.035, -0.18)), segment=fore)
    return ScenarioSetup(
        [NodeSetup("upper_arm", 1, upper_node), NodeSetup("forearm", 2, fore_node)],
        extra={"elbow_angle": elbow.value},
    )


def _build_slow_rotation(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    yaw0 = rng.uniform(-180.0, 180.0) * DEG
    on = sg.SmoothStep(10.0, 13.0)  # start turning after the rest phase
    # heading: 2 deg/s once running (the integral of `on` times the rate)
    yaw_rate = float(rng.choice([-1.0, 1.0])) * 2.0 * DEG
    yaw = sg.Const(yaw0) + yaw_rate * _Integral(on)
    # tilt oscillations that pass through zero mid-ramp, so the ramp adds no rate spike
    roll = 8 * DEG + on * sg.Sine(12 * DEG, 1 / 50.0, -2 * math.pi * 11.5 / 50.0)
    pitch = -5 * DEG + on * sg.Sine(8 * DEG, 1 / 37.0, -2 * math.pi * 11.5 / 37.0)
    chain = RotationChain([(Z, yaw), (Y, pitch), (X, roll)])
    return ScenarioSetup([NodeSetup("node", 1, NodeMotion(chain))])


class _Integral(sg.Signal):
    """The time integral from ``t0`` of a SmoothStep (so a rate that ramps in smoothly)."""

    def __init__(self, step: sg.SmoothStep) -> None:
        self.step = step

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        s0, s1 = self.step.t0, self.step.t1
        T = s1 - s0
        u = np.clip((t - s0) / T, 0.0, 1.0)
        # integral of u^3 (10 - 15u + 6u^2) du = u^4 (2.5 - 3u + u^2)
        ramp = T * u**4 * (2.5 - 3.0 * u + u * u)
        full = T * 0.5  # the integral over the whole ramp
        f = np.where(t <= s1, ramp, full + (t - s1))
        v, dv, _ = self.step(t)
        return f, v, dv


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("static", "sensor still", _build_static, paper_column="Static/Nonmagnetic"),
        Scenario("static_magnetic", "still while a magnet is waved near it in bursts (2-4x the Earth field)",
                 _build_static_magnetic, paper_column="Static/Magnetic"),
        Scenario("sudden", "sharp linear-acceleration jolts (1-2.5 g) with small rotations, magnetically clean",
                 _build_sudden, paper_column="Dynamic"),
        Scenario("arm_swing", "upper arm and forearm swinging with elbow flexion, up to about 300 deg/s",
                 _build_arm_swing),
        Scenario("slow_rotation", "a sensor turning slowly (about 2 deg/s heading, up to 1.5 deg/s tilt)",
                 _build_slow_rotation),
        Scenario("arm_demo", "arm_swing facing North from an exact N-pose held for the first 10 s (the demo)",
                 lambda duration, rng: _build_arm_swing(duration, rng, npose_start=True), benchmark=False),
    )
}


def register(*scenarios: Scenario) -> None:
    """Add scenarios defined in other modules (for example :mod:`hmcs_daemon.simulator.mechanisms`)
    to :data:`SCENARIOS`; a name may be registered once."""
    for sc in scenarios:
        if sc.name in SCENARIOS and SCENARIOS[sc.name] is not sc:
            raise ValueError(f"scenario {sc.name!r} is already registered")
        SCENARIOS[sc.name] = sc


def simulate(
    scenario: str,
    *,
    duration: float | None = None,
    seed: int = 0,
    rate: float = 100.0,
    sensor: SensorConfig | None = None,
    earth: EarthField | None = None,
) -> SimResult:
    """Run scenario ``scenario`` and return every node's trace.

    :param duration: seconds (default: the scenario's own, 60 s); at least 15 s.
    :param seed: the only source of randomness; equal seeds give identical results.
    :param rate: node sample rate, Hz.
    :param sensor: chip settings and error model for every node (default :class:`SensorConfig`); a
        scenario's own per-node overrides (:attr:`NodeSetup.sensor`) are applied on top.
    :param earth: the local geomagnetic field (default 50 uT, 60 deg dip).
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    spec = SCENARIOS[scenario]
    duration = spec.duration_s if duration is None else float(duration)
    if not duration >= 15.0:
        raise ValueError(f"duration must be at least 15 s, got {duration}")
    if not rate > 0:
        raise ValueError(f"rate must be > 0 Hz, got {rate}")
    sensor = SensorConfig() if sensor is None else sensor
    earth = EarthField() if earth is None else earth
    if scenario == "static_magnetic":
        setup = _build_static_magnetic(duration, np.random.default_rng([seed, 0]), earth.strength)
    elif "earth" in inspect.signature(spec.build).parameters:  # a disturbance scaled to the local field
        setup = spec.build(duration, np.random.default_rng([seed, 0]), earth=earth)
    else:
        setup = spec.build(duration, np.random.default_rng([seed, 0]))
    n = int(round(duration * rate))
    t = np.arange(n) / rate
    nodes = {}
    for i, ns in enumerate(setup.nodes):
        node_sensor = replace(sensor, **ns.sensor) if ns.sensor else sensor
        nodes[ns.name] = simulate_node(ns.motion, t, node_sensor, earth, np.random.default_rng([seed, 1 + i]),
                                       name=ns.name, node_id=ns.node_id, disturbance=ns.disturbance)
    extra = {k: np.asarray(f(t), dtype=float) for k, f in setup.extra.items()}
    return SimResult(scenario=scenario, description=spec.description, seed=seed, rate=rate, duration=duration,
                     convergence_s=spec.convergence_s, earth=earth, nodes=nodes, extra=extra)
