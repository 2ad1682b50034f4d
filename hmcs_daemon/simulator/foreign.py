"""An arm-swing simulation written apart from the project's scenarios: conditions nobody tuned for.

The scenarios of :mod:`.scenarios` and :mod:`.mechanisms` share one motion model (:mod:`.motion`),
one sensor model (:mod:`.sensors`), a 10 s rest at the start, a 100 Hz node and a 50 uT / 60 deg field.
A filter tuned on them can depend on any of these without anyone noticing. This module builds the
same kind of data along another path, from the physics only, so that such a dependence shows:

- **motion**: a shoulder pendulum. The arm swings in flexion as a sum of sinusoids (a fundamental of
  0.7-1.1 Hz, 30-45 deg, with its second and third harmonics and a slow amplitude beat), with a
  smaller abduction and internal rotation and a swaying shoulder; it swings from the first sample
  (no rest) unless ``rest_s`` says otherwise. The sensor is strapped at a random mounting on the
  segment, ``arm_m`` below the shoulder. Angular rate and acceleration are taken from the orientation
  and position functions by five-point central differences (1 ms step: error below 1e-7 of the signal).
- **sensors**: noise from the MPU6050 datasheet's densities (PS-MPU-6000A-00 rev 3.4: gyroscope
  0.005 deg/s/sqrt(Hz), accelerometer 400 ug/sqrt(Hz)) over a bandwidth of half the sample rate, so
  the per-sample noise grows with the rate as a real chip's does; the HMC5883L's 2 mG noise floor,
  read at every sample; a constant per-axis gyroscope bias (normal, ``gyro_bias_dps`` standard
  deviation); every reading rounded to the counts of the configured full scale (default +-1000 deg/s,
  +-8 g, 1090 LSB/G) and clipped to int16.
- **the world**: gravity 9.81 m/s^2 (not the standard 9.80665 the project's model uses), a field of
  ``field_ut`` at ``dip_deg`` with no disturbance.

Only the quaternion helpers are shared with the rest of the simulator. Units: rad/s, m/s^2, uT,
seconds; quaternions ``[w, x, y, z]`` body to ENU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hmcs_daemon.fusion import quaternion as quat

DEG = math.pi / 180.0


@dataclass(frozen=True)
class ForeignConfig:
    """One run's conditions. Rates in Hz, angles in degrees, densities as the datasheet states them."""

    rate: float = 100.0
    duration: float = 60.0
    #: seconds still (arm hanging) before the swing; the swing's amplitude then ramps in over 1 s
    rest_s: float = 0.0
    gravity: float = 9.81  # m/s^2
    field_ut: float = 48.0
    dip_deg: float = 65.0
    gyro_density_dps: float = 0.005  # deg/s/sqrt(Hz), MPU6050 PS 6.1
    accel_density_ug: float = 400.0  # ug/sqrt(Hz), MPU6050 PS 6.2
    mag_noise_ut: float = 0.2  # HMC5883L noise floor, 2 mG
    gyro_bias_dps: float = 0.7  # standard deviation of each axis' constant bias
    gyro_range_dps: float = 1000.0  # LSB = 32768 / range
    accel_range_g: float = 8.0
    mag_lsb_per_ut: float = 10.9  # HMC5883L GN=1: 1090 LSB/G
    #: the sensor's distance below the shoulder along the arm, m
    arm_m: float = 0.45
    #: scale of every joint angle's swing (1: 30-45 deg flexion, peak rates about 300 deg/s)
    amplitude: float = 1.0
    #: the shoulder's forward and back sway with the swing (at its fundamental), m
    sway_m: float = 0.02

    def __post_init__(self) -> None:
        if not (self.rate > 0 and self.duration * self.rate >= 2 and self.rest_s >= 0):
            raise ValueError(f"need rate > 0, at least 2 samples and rest_s >= 0, got {self}")
        if not (self.field_ut > 0 and -90.0 <= self.dip_deg <= 90.0 and self.gravity > 0):
            raise ValueError(f"need field_ut > 0, |dip_deg| <= 90 and gravity > 0, got {self}")


@dataclass
class ForeignRun:
    """One simulated sensor: readings (N, 3) ``gyr`` rad/s, ``acc`` m/s^2, ``mag`` uT, and the truth
    ``q`` (N, 4) body to ENU, at ``t`` (N,) s."""

    t: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    q: np.ndarray
    rate: float
    config: ForeignConfig


class _Swing:
    """The pendulum's joint angles (rad) as functions of time, drawn from ``rng``."""

    def __init__(self, rng: np.random.Generator, rest_s: float, amplitude: float = 1.0, sway_m: float = 0.02) -> None:
        self.rest_s = rest_s
        self.scale = amplitude
        self.sway_m = sway_m
        self.f = rng.uniform(0.7, 1.1)
        self.amps = np.array([rng.uniform(30, 45), rng.uniform(3, 8), rng.uniform(1, 3)]) * DEG
        self.ph = rng.uniform(0, 2 * math.pi, 6)
        self.beat = rng.uniform(0.03, 0.08)  # Hz: the swing's amplitude varies slowly by +-20 %
        self.heading = rng.uniform(-math.pi, math.pi)
        self.mount = quat.normalize(rng.normal(size=4))

    def _on(self, t: np.ndarray) -> np.ndarray:
        if self.rest_s <= 0:
            return np.ones_like(t)
        u = np.clip(t - self.rest_s, 0.0, 1.0)
        return u * u * (3 - 2 * u)

    def angles(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Body yaw, flexion, abduction, internal rotation (rad) at ``t``."""
        on = self.scale * self._on(t)
        w = 2 * math.pi * self.f
        env = 1.0 + 0.2 * np.sin(2 * math.pi * self.beat * t + self.ph[3])
        flex = env * sum(a * np.sin((k + 1) * w * t + p) for k, (a, p) in enumerate(zip(self.amps, self.ph)))
        abd = 8 * DEG + 5 * DEG * np.sin(0.5 * w * t + self.ph[4])
        rot = 10 * DEG * np.sin(w * t + self.ph[5])
        yaw = self.heading + 4 * DEG * np.sin(0.5 * w * t + self.ph[1])
        return self.heading + on * (yaw - self.heading), on * flex, on * abd + (1 - self._on(t)) * 8 * DEG, on * rot

    def segment(self, t: np.ndarray) -> np.ndarray:
        """The arm segment's orientation (N, 4): x lateral, y forward, z up the arm (hanging = identity)."""
        yaw, flex, abd, rot = self.angles(t)
        ex, ey, ez = np.eye(3)
        q = quat.from_axis_angle(ez, yaw)
        for axis, ang in ((ex, flex), (ey, -abd), (ez, rot)):
            q = quat.multiply(q, quat.from_axis_angle(axis, ang))
        return q

    def sensor(self, t: np.ndarray) -> np.ndarray:
        return quat.multiply(self.segment(t), np.broadcast_to(self.mount, (np.shape(t)[0], 4)))

    def position(self, t: np.ndarray, arm_m: float) -> np.ndarray:
        """The sensor's position (N, 3) m: the shoulder sways ``sway_m`` forward and back with the swing."""
        on = self._on(t)
        q = self.segment(t)
        r = np.broadcast_to(np.array([0.04, 0.0, -arm_m]), (t.shape[0], 3))
        sway = self.sway_m * on * np.sin(2 * math.pi * self.f * t + self.ph[2] + 1.0)
        fwd = np.stack((-np.sin(self.heading) * sway, np.cos(self.heading) * sway, np.full_like(t, 1.4)), axis=-1)
        return fwd + quat.rotate(q, r)


def _d1(f, t: np.ndarray, h: float = 1e-3) -> np.ndarray:
    """Five-point first derivative."""
    return (f(t - 2 * h) - 8 * f(t - h) + 8 * f(t + h) - f(t + 2 * h)) / (12 * h)


def _d2(f, t: np.ndarray, h: float = 1e-3) -> np.ndarray:
    """Five-point second derivative."""
    return (-f(t - 2 * h) + 16 * f(t - h) - 30 * f(t) + 16 * f(t + h) - f(t + 2 * h)) / (12 * h * h)


def _counts(x: np.ndarray, lsb: float) -> np.ndarray:
    """``x`` as an int16 register holds it, back in the same unit (``lsb`` counts per unit)."""
    return np.clip(np.rint(x * lsb), -32768, 32767) / lsb


def simulate_arm(config: ForeignConfig = ForeignConfig(), seed: int = 0) -> ForeignRun:
    """One swinging arm under ``config``; ``seed`` is the only source of randomness."""
    rng = np.random.default_rng([seed, 9001])
    swing = _Swing(rng, config.rest_s, config.amplitude, config.sway_m)
    n = int(round(config.duration * config.rate))
    t = np.arange(n) / config.rate
    q = swing.sensor(t)
    dq = _d1(swing.sensor, t)
    # body rate: 2 Im(q^-1 dq/dt)
    omega = 2.0 * quat.multiply(quat.conjugate(q), dq)[:, 1:]
    acc_lin = _d2(lambda s: swing.position(s, config.arm_m), t)
    f_earth = acc_lin + np.array([0.0, 0.0, config.gravity])
    d = config.dip_deg * DEG
    b_earth = config.field_ut * np.array([0.0, math.cos(d), -math.sin(d)])

    band = math.sqrt(config.rate / 2.0)
    bias = rng.normal(0.0, config.gyro_bias_dps, 3) * DEG
    gyr = omega + bias + rng.normal(0.0, config.gyro_density_dps * band * DEG, (n, 3))
    acc = quat.rotate_inverse(q, f_earth) + rng.normal(0.0, config.accel_density_ug * 1e-6 * 9.80665 * band, (n, 3))
    mag = quat.rotate_inverse(q, np.broadcast_to(b_earth, (n, 3))) + rng.normal(0.0, config.mag_noise_ut, (n, 3))
    gyr = _counts(gyr, 32768.0 / (config.gyro_range_dps * DEG))
    acc = _counts(acc, 32768.0 / (config.accel_range_g * 9.80665))
    mag = _counts(mag, config.mag_lsb_per_ut)
    return ForeignRun(t, gyr, acc, mag, q, config.rate, config)


#: the benchmark's rows from this generator: name -> the conditions (the defaults above but for what
#: the name says; a 10 s rest first unless the name says otherwise, as the project's scenarios have)
FOREIGN_ARM: dict[str, ForeignConfig] = {
    "foreign_arm_50hz": ForeignConfig(rate=50.0, rest_s=10.0),
    "foreign_arm_100hz": ForeignConfig(rate=100.0, rest_s=10.0),
    "foreign_arm_200hz": ForeignConfig(rate=200.0, rest_s=10.0),
    # a fifth of the swing (6-9 deg of flexion, peak rates about 60 deg/s) on the same 2 cm shoulder
    # sway: an oscillating acceleration of about 0.6 m/s^2 with little rotation
    "foreign_arm_gentle": ForeignConfig(rest_s=10.0, amplitude=0.2),
    # swinging from the first sample: the filter starts in motion
    "foreign_arm_no_rest": ForeignConfig(rest_s=0.0),
}

#: errors count from here on (s), as in the project's scenarios
SCORED_FROM_S = 10.0


def scenario_conditions() -> dict[str, tuple[str, dict]]:
    """The project's own scenarios under conditions other than their defaults: per row name, the
    scenario and the keyword arguments of :func:`hmcs_daemon.simulator.scenarios.simulate`."""
    from hmcs_daemon.simulator.sensors import GYRO_SENSITIVITY_TOLERANCE, EarthField, SensorConfig

    tolerance = SensorConfig(**GYRO_SENSITIVITY_TOLERANCE)
    return {
        # a third of the default noise on every sensor (a better chip, or the DLPF at a lower bandwidth)
        "arm_swing_low_noise": ("arm_swing", dict(sensor=SensorConfig(gyro_noise_dps=0.017, accel_noise=0.011,
                                                                      mag_noise_ut=0.07))),
        # the magnetic equator's horizontal field, and the weakest total field on Earth
        "arm_swing_25ut_dip0": ("arm_swing", dict(earth=EarthField(strength=25.0, dip=0.0))),
        # a high latitude: strong and steep, 17 uT of it horizontal
        "arm_swing_65ut_dip75": ("arm_swing", dict(earth=EarthField(strength=65.0, dip=75.0))),
        # an uncalibrated gyroscope's sensitivity: scale and cross-axis errors within the datasheet's
        # tolerance, which no calibration here removes (in a fast swing and a long fast spin)
        "arm_swing_gyro_tolerance": ("arm_swing", dict(sensor=tolerance)),
        "fast_spin_gyro_tolerance": ("fast_spin", dict(sensor=tolerance)),
    }
