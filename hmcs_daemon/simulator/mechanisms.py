"""Scenarios that reproduce, one each, the ways a worn node defeats an orientation filter.

Each is written from the physics of the mechanism, with exact ground truth, on the same MPU6050 /
HMC5883L model as every other scenario (datasheet noise, a per-axis gyroscope bias of up to 1 deg/s
plus its random walk, the 75 Hz magnetometer read at 100 Hz); a scenario changes the node's settings
only where its mechanism needs it (:attr:`~hmcs_daemon.simulator.scenarios.NodeSetup.sensor`). Every
random choice (poses, axes, rates, timings, field shapes) comes from the seed.

=========================  ===============================================================  =======
name                       what happens                                                     length
=========================  ===============================================================  =======
``gyro_clipping``          a node set to +-500 deg/s; from 12 s, fast wrist flicks of        60 s
                           60-120 deg about one body axis at 700-900 deg/s peak (clipped),
                           returned more slowly (200-400 deg/s), 3-6 s apart
``fast_spin``              two 20 s spins at a constant 300-400 deg/s (one each way) about   60 s
                           an axis up to 30 deg from vertical, sensor 3-5 cm off the axis
``running``                a trunk-worn node, 2 minutes of running round a 120 x 70 m        130 s
                           ellipse at 2.4-4.2 m/s: 2.6-3.0 steps/s, vertical bounce of
                           1-1.3 g, a 1-1.8 g impact at every foot strike, sway, trunk
                           rotations, and the centripetal acceleration of the bends
``running_pocket``         the same run with the node in a front trouser pocket: the thigh  130 s
                           swings 60-80 deg each stride (about 300 deg/s), its centripetal
                           and tangential acceleration added to harder impacts (which clip
                           the +-4 g accelerometer on about 5 % of the samples)
``magnetic_motion``        hand-held motion (up to about 150 deg/s) with 20-35 s magnetic    90 s
                           disturbances (two or three, 8-12 s apart) of 0.4-1.2 times the
                           Earth field whose direction drifts
``gyro_bias_rest``         still, with an uncalibrated 4.5-5.5 deg/s gyroscope bias on one   120 s
                           axis (up to 1 deg/s on the others)
``gyro_bias_moving``       the same bias, hand-held motion from 2 s after power-on            120 s
``attached_magnet_2cm``    hand-held motion; at 20 s a 3.25e-3 A m^2 magnet is fixed 2 cm      60 s
                           from the sensor (a body-fixed offset of 41-81 uT, about the
                           Earth field)
``attached_magnet_3cm``    the same magnet at 3 cm (12-24 uT)                               60 s
``attached_magnet_5cm``    the same magnet at 5 cm (2.6-5.2 uT: a slightly wrong field)      60 s
``indoor_field``           slow motion (up to about 25 deg/s) carried round a 4 x 3 m loop   90 s
                           through a field whose direction varies 2 deg RMS with position
=========================  ===============================================================  =======

The attached magnet is an N42 NdFeB disc 2 mm across and 1 mm thick: remanence 1.3 T, volume
3.14e-9 m^3, moment ``m = Br V / mu0 = 3.25e-3 A m^2``. Its field at the sensor is the dipole's,
``B = mu0 / (4 pi r^3) (3 (m . r_hat) r_hat - m)``, between ``mu0 m / (4 pi r^3)`` (325 uT at 1 cm)
and twice that, fixed in the body frame: a hard-iron offset the node was not calibrated for, which
appears after the filter has learned the clean field. At 1 cm
(325-650 uT) it overflows the HMC5883L at its default gain on every reading, which leaves a 6-axis
node with no heading at all, so the rows stop at 2 cm.
"""

from __future__ import annotations

import math

import numpy as np

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator import signals as sg
from hmcs_daemon.simulator.motion import NodeMotion, PositionFn, RotationChain, attached_position
from hmcs_daemon.simulator.scenarios import (DEG, X, Y, Z, NodeSetup, Scenario, ScenarioSetup, _Integral,
                                             _random_pose, _unit, register)
from hmcs_daemon.simulator.sensors import EarthField

MU0_4PI = 1e-7  # mu0 / (4 pi), T m / A
MAGNET_MOMENT = 3.25e-3  # A m^2: N42 disc, 2 mm x 1 mm (module docstring)
INDOOR_FIELD_RMS_DEG = 2.0  # RMS of the field direction's deviation along the indoor path


def _fixed(p: tuple[float, float, float]) -> PositionFn:
    def pos(t: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.asarray(p, dtype=float), (np.atleast_1d(t).shape[0], 3)).copy()

    return pos


def _sines(rng: np.random.Generator, amp: tuple[float, float], freq_hz: tuple[float, float],
           gate: sg.Signal, n: int = 2, unit: float = DEG) -> sg.Signal:
    """A sum of ``n`` sines with random phases and frequencies, multiplied by ``gate``; their amplitudes
    add up to at most one drawn from ``amp`` (in degrees, or times ``unit``)."""
    out: sg.Signal = sg.Const(0.0)
    for _ in range(n):
        out = out + sg.Sine(rng.uniform(*amp) * unit / n, rng.uniform(*freq_hz), rng.uniform(0, 2 * math.pi))
    return gate * out


def _handheld(rng: np.random.Generator, start: float, amp_deg: tuple[float, float] = (25.0, 45.0),
              freq_hz: tuple[float, float] = (0.15, 0.6), reach_m: float = 0.12) -> NodeMotion:
    """A node turned and moved about by hand from ``start`` on: yaw, pitch and roll each a gated sum of
    two sines (so rates up to about 150 deg/s with the defaults), and the hand moving up to
    ``reach_m`` about a point 1 m above the floor."""
    gate = sg.SmoothStep(start, start + 2.0)
    q0 = _random_pose(rng)
    chain = RotationChain([q0, (Z, _sines(rng, amp_deg, freq_hz, gate)), (Y, _sines(rng, amp_deg, freq_hz, gate)),
                           (X, _sines(rng, amp_deg, freq_hz, gate))])
    terms = [_sines(rng, (0.5 * reach_m, reach_m), (0.2, 0.8), gate, unit=1.0) for _ in range(3)]

    def pos(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        return np.stack([s.value(t) for s in terms], axis=-1) + np.array([0.0, 0.0, 1.0])

    return NodeMotion(chain, pos)


# ---- gyroscope clipping ------------------------------------------------------------------------------

def _build_gyro_clipping(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    """Flicks out at 700-900 deg/s (beyond the +-500 deg/s range: the counts saturate, the rate
    integrated from them falls short of the true turn) and back at 200-400 deg/s (within range), so
    each flick leaves a gyroscope-only estimate with a step error of tens of degrees."""
    q0 = _random_pose(rng)
    elements: list = [q0]
    t = 12.0
    while True:
        angle = rng.uniform(60.0, 120.0)
        peak = rng.uniform(700.0, 900.0)
        t_out = 1.875 * angle / peak  # a minimum-jerk step of A over T peaks at 1.875 A / T
        hold = rng.uniform(0.3, 0.8)
        t_back = 1.875 * angle / rng.uniform(200.0, 400.0)
        if t + t_out + hold + t_back > duration - 1.0:
            break
        axis = np.zeros(3)
        axis[rng.integers(3)] = 1.0
        axis = axis + rng.normal(0.0, 0.12, 3)  # about one body axis, as a wrist turns
        sign = float(rng.choice([-1.0, 1.0]))
        a = sign * angle * DEG
        t_ret = t + t_out + hold
        flick = sg.SmoothStep(t, t + t_out, 0.0, a) + sg.SmoothStep(t_ret, t_ret + t_back, 0.0, -a)
        elements.append((tuple(axis / np.linalg.norm(axis)), flick))
        t += t_out + hold + t_back + rng.uniform(3.0, 6.0)
    chain = RotationChain(elements)
    # the sensor 8 cm from the wrist, so the flicks also give centripetal and tangential acceleration
    motion = NodeMotion(chain, attached_position(_fixed((0.0, 0.0, 1.0)), chain, (0.0, 0.08, 0.0)))
    return ScenarioSetup([NodeSetup("node", 1, motion, sensor={"gyro_range_dps": 500})])


# ---- long fast spins ---------------------------------------------------------------------------------

def _build_fast_spin(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    """Two long spins at a constant rate (one each way) about an axis tilted from vertical, with a
    small wobble; the sensor sits a few centimetres off the axis, mounted at a random angle."""
    tilt_axis = np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a), 0.0])
    tilt = quat.from_axis_angle(tilt_axis, rng.uniform(0.0, 30.0) * DEG)
    yaw0 = quat.from_axis_angle(np.array(Z), rng.uniform(-180.0, 180.0) * DEG)
    mount = quat.from_euler(*(rng.uniform(-180.0, 180.0, 3) * DEG))
    gap = 4.0
    length = (duration - 10.0 - gap - 2.0) / 2.0  # each spin, ramps included
    spin: sg.Signal = sg.Const(0.0)
    start = 10.0
    for direction in (1.0, -1.0):
        rate = direction * rng.uniform(300.0, 400.0) * DEG
        up = _Integral(sg.SmoothStep(start, start + 2.0))
        down = _Integral(sg.SmoothStep(start + length - 2.0, start + length))
        spin = spin + rate * up - rate * down
        start += length + gap
    gate = sg.SmoothStep(10.0, 12.0)
    wobble_x = gate * sg.Sine(rng.uniform(2.0, 5.0) * DEG, rng.uniform(0.3, 0.7), rng.uniform(0, 2 * math.pi))
    wobble_y = gate * sg.Sine(rng.uniform(2.0, 5.0) * DEG, rng.uniform(0.3, 0.7), rng.uniform(0, 2 * math.pi))
    rotor = RotationChain([yaw0, tilt, (Z, spin), (X, wobble_x), (Y, wobble_y)])
    radius = rng.uniform(0.03, 0.05)
    pos = attached_position(_fixed((0.0, 0.0, 1.0)), rotor, (radius, 0.0, 0.0))
    return ScenarioSetup([NodeSetup("node", 1, NodeMotion(rotor.then(mount), pos))])


# ---- running -----------------------------------------------------------------------------------------

class _Pulses(sg.Signal):
    """``amps[k] * Burst(t - t0 - k * period)`` for k = 0 .. len(amps) - 1: one short burst per step,
    evaluated only where it is non-zero (a sum of hundreds of :class:`~signals.Burst` would be slow)."""

    def __init__(self, t0: float, period: float, duration: float, freq: float, amps: np.ndarray) -> None:
        if not 0 < duration <= period:
            raise ValueError("each pulse must fit in its period")
        self.t0, self.period, self.amps = float(t0), float(period), np.asarray(amps, dtype=float)
        self.shape = sg.Burst(0.0, duration, freq, 1.0)

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        k = np.floor((t - self.t0) / self.period).astype(np.int64)
        ok = (k >= 0) & (k < self.amps.shape[0])
        a = np.where(ok, self.amps[np.clip(k, 0, max(self.amps.shape[0] - 1, 0))], 0.0)
        f, df, ddf = self.shape(t - self.t0 - k * self.period)
        return a * f, a * df, a * ddf


class _EllipseCourse:
    """A runner's course: the ellipse ``(a cos th, b sin th)`` (metres, ENU), ``th = theta0 +
    direction * theta(t)`` with ``theta`` a non-decreasing signal; :meth:`heading` is the direction of
    travel (radians from East, counter-clockwise, continuous in time) with its rate."""

    def __init__(self, a: float, b: float, theta: sg.Signal, theta0: float, direction: float) -> None:
        self.a, self.b, self.theta, self.theta0, self.direction = a, b, theta, theta0, direction

    def _th(self, t):
        th, dth, _ = self.theta(t)
        return self.theta0 + self.direction * th, self.direction * dth

    def position(self, t: np.ndarray) -> np.ndarray:
        th, _ = self._th(t)
        return np.stack((self.a * np.cos(th), self.b * np.sin(th), np.zeros_like(th)), axis=-1)

    def heading(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th, dth = self._th(t)
        s, c = np.sin(th), np.cos(th)
        # the tangent's direction for increasing th is th + 90 deg plus a bounded correction (exact
        # for a circle): written that way it is continuous in th, with no 360 deg jumps
        raw = np.arctan2(self.b * c, -self.a * s) - th - math.pi / 2
        psi = th + math.pi / 2 + np.arctan2(np.sin(raw), np.cos(raw))
        if self.direction < 0:
            psi = psi + math.pi
        dpsi = self.a * self.b / (self.a**2 * s**2 + self.b**2 * c**2) * dth
        return psi, dpsi


class _Heading(sg.Signal):
    """The course's direction of travel minus 90 deg (the runner's forward axis is body +y)."""

    def __init__(self, course: _EllipseCourse) -> None:
        self.course = course

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        psi, dpsi = self.course.heading(t)
        # the second derivative is not needed by a rotation chain (only angle and rate are)
        return psi - math.pi / 2, dpsi, np.full_like(t, np.nan)


def _build_running(duration: float, rng: np.random.Generator, pocket: bool = False) -> ScenarioSetup:
    """A runner: 10 s standing, then running to the end. The node is on the trunk, or (``pocket``) in
    a front trouser pocket, where the thigh swings through 60-80 deg each stride (about 300 deg/s)
    and the centripetal and tangential acceleration of the swing add to the impacts."""
    start = 10.0
    run = sg.SmoothStep(start, start + 3.0)
    f_step = rng.uniform(2.6, 3.0)  # steps per second
    w = 2 * math.pi * f_step
    lap_s = rng.uniform(80.0, 100.0)
    course = _EllipseCourse(60.0, 35.0, (2 * math.pi / lap_s) * _Integral(run), rng.uniform(0, 2 * math.pi),
                            float(rng.choice([-1.0, 1.0])))
    phase = rng.uniform(0, 2 * math.pi)
    # trunk rotations: forward lean, pitch at the step rate, roll and yaw at the stride rate
    lean = run * (rng.uniform(5.0, 12.0) * DEG)
    pitch = lean + run * sg.Sine(rng.uniform(2.0, 4.0) * DEG, f_step, phase)
    roll = run * sg.Sine(rng.uniform(3.0, 6.0) * DEG, f_step / 2, phase + 0.5)
    yaw = run * sg.Sine(rng.uniform(4.0, 8.0) * DEG, f_step / 2, phase + 1.0)
    n_steps = int((duration - 0.2 - start - 3.0) * f_step)
    # a foot strike: one 80 ms cycle at 12.5 Hz in height (1-1.8 g peak) and in pitch (0.5-1.5 deg);
    # in the pocket, the strikes of that leg (every other step) are twice as hard
    hard = np.where(np.arange(n_steps) % 2 == 0, 2.0, 1.0) if pocket else np.ones(n_steps)
    impact_rot = _Pulses(start + 3.0, 1.0 / f_step, 0.08, 12.5, hard * rng.uniform(0.5, 1.5, n_steps) * DEG)
    impacts = _Pulses(start + 3.0, 1.0 / f_step, 0.08, 12.5,
                      hard * rng.uniform(1.0, 1.8, n_steps) * 9.81 / (2 * math.pi * 12.5) ** 2)
    trunk = RotationChain([(Z, _Heading(course)), (X, pitch + impact_rot), (Y, roll), (Z, yaw)])
    bounce = rng.uniform(1.0, 1.3) * 9.81 / w**2  # vertical amplitude, m
    vertical = run * sg.Sine(bounce, f_step, phase) + impacts
    sway = run * sg.Sine(rng.uniform(0.15, 0.3) * 9.81 / (w / 2) ** 2, f_step / 2, phase + 0.5)
    surge = run * sg.Sine(rng.uniform(0.3, 0.5) * 9.81 / w**2, f_step, phase + 1.5)
    height = 0.95 if pocket else 1.1  # the hip, or the node on the back

    def pos(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        psi, _ = course.heading(t)
        fwd = np.stack((np.cos(psi), np.sin(psi), np.zeros_like(psi)), axis=-1)
        right = np.stack((np.sin(psi), -np.cos(psi), np.zeros_like(psi)), axis=-1)
        p = course.position(t) + surge.value(t)[:, None] * fwd + sway.value(t)[:, None] * right
        p[:, 2] += height + vertical.value(t)
        return p

    if not pocket:
        return ScenarioSetup([NodeSetup("node", 1, NodeMotion(trunk, pos))])
    # the thigh: flexion about the body's right (x) axis, 15-25 deg forward on average
    flexion = run * (sg.Const(rng.uniform(15.0, 25.0) * DEG)
                     + sg.Sine(rng.uniform(30.0, 40.0) * DEG, f_step / 2, phase + math.pi / 2))
    thigh = trunk.then((X, flexion))
    # the phone: long axis along the thigh, screen in or out, either end up, tilted a little in the pocket
    mount = quat.multiply(quat.from_euler(math.pi / 2 * float(rng.choice([-1.0, 1.0])), 0.0,
                                          math.pi * float(rng.integers(2))),
                          quat.from_euler(*(rng.uniform(-10.0, 10.0, 3) * DEG)))
    node = NodeMotion(thigh.then(mount), attached_position(pos, thigh, (0.0, 0.07, -0.2)), segment=thigh)
    return ScenarioSetup([NodeSetup("node", 1, node)])


# ---- magnetic perturbation while moving --------------------------------------------------------------

def _build_magnetic_motion(duration: float, rng: np.random.Generator, earth: EarthField) -> ScenarioSetup:
    motion = _handheld(rng, 10.0)
    windows, peaks, phases = [], [], []
    t = 15.0
    while True:
        length = rng.uniform(20.0, 35.0)
        if t + length > duration - 2.0:
            break
        windows.append(sg.Window(t, t + length, 2.0))
        peaks.append(rng.uniform(0.4, 1.2) * earth.strength)
        phases.append(rng.uniform(0, 2 * math.pi, 3))
        t += length + rng.uniform(8.0, 12.0)

    def disturbance(tt: np.ndarray) -> np.ndarray:
        out = np.zeros((tt.shape[0], 3))
        for win, peak, ph in zip(windows, peaks, phases):
            env = win.value(tt)
            if not np.any(env):
                continue
            # a steel desk or a laptop: strong, its direction drifting slowly as the hand moves past it
            az = ph[0] + 0.8 * np.sin(2 * math.pi * 0.08 * tt + ph[1])
            el = 0.5 * np.sin(2 * math.pi * 0.05 * tt + ph[2])
            d = np.stack((np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)), axis=-1)
            out += (env * peak)[:, None] * d
        return out

    return ScenarioSetup([NodeSetup("node", 1, motion, disturbance)])


# ---- uncalibrated gyroscope bias ---------------------------------------------------------------------

def _large_bias(rng: np.random.Generator) -> tuple[float, float, float]:
    """A 4.5-5.5 deg/s bias on one axis (random sign), up to 1 deg/s on the other two."""
    b = rng.uniform(-1.0, 1.0, 3)
    b[rng.integers(3)] = float(rng.choice([-1.0, 1.0])) * rng.uniform(4.5, 5.5)
    return (float(b[0]), float(b[1]), float(b[2]))


def _build_gyro_bias_rest(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    motion = NodeMotion(RotationChain([_random_pose(rng)]))
    return ScenarioSetup([NodeSetup("node", 1, motion, sensor={"gyro_bias_dps": _large_bias(rng)})])


def _build_gyro_bias_moving(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    bias = _large_bias(rng)
    motion = _handheld(rng, 2.0, amp_deg=(20.0, 40.0), freq_hz=(0.1, 0.4))
    return ScenarioSetup([NodeSetup("node", 1, motion, sensor={"gyro_bias_dps": bias})])


# ---- a magnet attached to the node -------------------------------------------------------------------

def dipole_field_ut(moment: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The field (uT, (3,)) of a point dipole of ``moment`` (A m^2, (3,)) at offset ``r`` (m, (3,))
    from it: ``mu0 / (4 pi |r|^3) (3 (m . r_hat) r_hat - m)``."""
    r = np.asarray(r, dtype=float)
    d = float(np.linalg.norm(r))
    if not d > 0:
        raise ValueError("the dipole offset must be non-zero")
    rh = r / d
    m = np.asarray(moment, dtype=float)
    return MU0_4PI / d**3 * (3.0 * np.dot(m, rh) * rh - m) * 1e6


def _attached_magnet(distance_m: float):
    def build(duration: float, rng: np.random.Generator) -> ScenarioSetup:
        """Hand-held from 10 s; at 20 s the magnet is brought up and fixed to the node (over 1.5 s),
        so its field is a body-fixed offset from then on, added to a reference learned clean."""
        motion = _handheld(rng, 10.0, amp_deg=(40.0, 70.0), freq_hz=(0.1, 0.4))
        offset = dipole_field_ut(MAGNET_MOMENT * _unit(rng), distance_m * _unit(rng))
        attach = sg.SmoothStep(20.0, 21.5)

        def disturbance(t: np.ndarray) -> np.ndarray:
            # the body-fixed offset written as an earth-frame field: R(t) o, rotated back by the simulator
            q, _ = motion.orientation(t)
            return attach.value(t)[:, None] * quat.rotate(q, np.broadcast_to(offset, (t.shape[0], 3)))

        setup = ScenarioSetup([NodeSetup("node", 1, motion, disturbance)])
        setup.extra["magnet_offset_ut"] = lambda t: np.outer(attach.value(t), offset)
        return setup

    return build


# ---- slow motion through a spatially varying indoor field --------------------------------------------

def _build_indoor_field(duration: float, rng: np.random.Generator, earth: EarthField) -> ScenarioSetup:
    """Carried slowly round a loop through a field that varies with position (steel in the floor and
    walls): a sum of random plane waves of 1.5-5 m wavelength, scaled so that the field direction
    along the path deviates from the Earth field's by :data:`INDOOR_FIELD_RMS_DEG` RMS."""
    start = 10.0
    gate = sg.SmoothStep(start, start + 3.0)
    q0 = _random_pose(rng)
    slow = ((15.0, 30.0), (0.03, 0.07))
    chain = RotationChain([q0, (Z, _sines(rng, (30.0, 50.0), slow[1], gate)), (Y, _sines(rng, *slow, gate)),
                           (X, _sines(rng, *slow, gate))])
    loop_s = rng.uniform(30.0, 45.0)
    theta = (2 * math.pi / loop_s) * _Integral(gate)
    th0 = rng.uniform(0, 2 * math.pi)
    bob = [_sines(rng, (0.05, 0.1), (0.3, 0.9), gate, unit=1.0) for _ in range(3)]

    def pos(t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        th = theta.value(t) + th0
        p = np.stack((2.0 * np.cos(th) - 2.0 * math.cos(th0), 1.5 * np.sin(th) - 1.5 * math.sin(th0),
                      np.full_like(th, 1.0)), axis=-1)
        return p + np.stack([s.value(t) for s in bob], axis=-1)

    n_waves = 8
    k_dir = np.stack([_unit(rng) for _ in range(n_waves)])
    k = k_dir * (2 * math.pi / rng.uniform(1.5, 5.0, n_waves))[:, None]
    amp = rng.normal(0.0, 1.0, (n_waves, 3))
    ph = rng.uniform(0, 2 * math.pi, n_waves)

    def raw(p: np.ndarray) -> np.ndarray:
        return np.cos(p @ k.T + ph) @ amp

    # scale to the stated direction RMS over this run's own path
    tg = np.arange(0.0, duration, 0.05)
    b0 = earth.vector
    db = raw(pos(tg))
    perp = db - np.outer(db @ b0, b0) / float(b0 @ b0)
    scale = math.tan(INDOOR_FIELD_RMS_DEG * DEG) * earth.strength / float(np.sqrt(np.mean(np.sum(perp**2, axis=1))))

    def disturbance(t: np.ndarray) -> np.ndarray:
        return scale * raw(pos(t))

    return ScenarioSetup([NodeSetup("node", 1, NodeMotion(chain, pos), disturbance)])


MECHANISM_SCENARIOS: tuple[Scenario, ...] = (
    Scenario("gyro_clipping", "fast flicks at 700-900 deg/s on a +-500 deg/s gyroscope (clipped), back within range",
             _build_gyro_clipping),
    Scenario("fast_spin", "two 20 s spins at a constant 300-400 deg/s, one each way", _build_fast_spin),
    Scenario("running", "a trunk-worn node, 2 min of running: 1-1.3 g bounce, 1-1.8 g foot-strike impacts, bends",
             _build_running, duration_s=130.0, family="running"),
    Scenario("running_pocket", "the same run, the node in a trouser pocket: thigh swing of about 300 deg/s",
             lambda duration, rng: _build_running(duration, rng, pocket=True), duration_s=130.0, family="running"),
    Scenario("magnetic_motion", "hand-held motion through 20-35 s magnetic disturbances of 0.4-1.2x the Earth field",
             _build_magnetic_motion, duration_s=90.0),
    Scenario("gyro_bias_rest", "still, with an uncalibrated 4.5-5.5 deg/s gyroscope bias on one axis",
             _build_gyro_bias_rest, duration_s=120.0, family="gyro_bias"),
    Scenario("gyro_bias_moving", "hand-held motion from 2 s after power-on, uncalibrated 4.5-5.5 deg/s bias",
             _build_gyro_bias_moving, duration_s=120.0, family="gyro_bias", still_s=2.0),
    Scenario("attached_magnet_2cm", "hand-held; from 20 s a 3.25e-3 A m^2 magnet 2 cm from the sensor (41-81 uT)",
             _attached_magnet(0.02), family="attached_magnet"),
    Scenario("attached_magnet_3cm", "hand-held; from 20 s the same magnet 3 cm from the sensor (12-24 uT offset)",
             _attached_magnet(0.03), family="attached_magnet"),
    Scenario("attached_magnet_5cm", "hand-held; from 20 s the same magnet 5 cm from the sensor (2.6-5.2 uT offset)",
             _attached_magnet(0.05), family="attached_magnet"),
    Scenario("indoor_field", "slow motion round a 4 x 3 m loop through a field varying 2 deg RMS in direction",
             _build_indoor_field, duration_s=90.0),
)

register(*MECHANISM_SCENARIOS)
