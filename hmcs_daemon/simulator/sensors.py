"""What an MPU6050 and an HMC5883L strapped to a moving body would report.

The truth (orientation, body rate, linear acceleration, local field) becomes int16 chip counts at the
configured full-scale ranges, with clipping, noise, gyroscope bias and its random walk, the HMC5883L's
own output rate (a fresh reading about 3 samples in 4 at 100 Hz, held in between) and its -4096
overflow marker, and the MPU6050's digital low-pass as its datasheet group delay (the accelerometer
and gyroscope show the motion 4.9 / 4.8 ms late at DLPF_CFG 3). The SI arrays of a :class:`NodeTrace`
are what a perfect decoder yields from those counts, through the drivers' own scaling functions. The HMC5883L axes are taken to coincide with the
MPU6050's (an identity axis remap) apart from the optional ``mag_misalignment``.

Noise levels follow the datasheets (MPU-6000/6050 product specification rev. 3.4, HMC5883L datasheet):
MPU6050 gyroscope 0.005 deg/s/sqrt(Hz), 0.05 deg/s rms; accelerometer 400 ug/sqrt(Hz), about
0.033 m/s^2 rms at the 44 Hz DLPF; HMC5883L noise floor 2 mG (0.2 uT).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from drivers.chips import hmc5883l, mpu6050
from drivers.formats import node_frame
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator.motion import NodeMotion

#: earth-frame field added by a disturbance source, uT, (N, 3) at times (N,)
Disturbance = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EarthField:
    """The local geomagnetic field: ``strength`` in uT, ``dip`` (inclination) in degrees, positive
    downward. In ENU the field is ``strength * [0, cos(dip), -sin(dip)]`` (magnetic north = +y)."""

    strength: float = 50.0  # uT
    dip: float = 60.0  # deg

    def __post_init__(self) -> None:
        if not (self.strength > 0 and -90.0 <= self.dip <= 90.0):
            raise ValueError(f"field strength must be > 0 uT and dip within +-90 deg, got {self}")

    @property
    def vector(self) -> np.ndarray:
        """The field in ENU, uT, (3,)."""
        d = np.radians(self.dip)
        return self.strength * np.array([0.0, np.cos(d), -np.sin(d)])


#: the MPU6050's gyroscope sensitivity tolerance (product specification 6.1: scale factor +-3 %,
#: cross-axis +-2 %), read as three standard deviations, as :class:`SensorConfig` fields
GYRO_SENSITIVITY_TOLERANCE = dict(gyro_scale_sigma=0.03 / 3.0, gyro_cross_axis_sigma=0.02 / 3.0)


@dataclass(frozen=True)
class SensorConfig:
    """Chip settings and error model of one node. Angles in degrees, rates in deg/s where named so."""

    gyro_range_dps: int = 2000
    accel_range_g: int = 4
    #: the MPU6050's digital low-pass setting (CONFIG.DLPF_CFG, 3 = 44/42 Hz as the firmware sets it at
    #: 100 Hz); its delay is modelled, its bandwidth lies above the simulated motion's
    dlpf_cfg: int = 3
    mag_gain: int = 1  # HMC5883L GN code: 1 = 1090 LSB/G, about +-188 uT before overflow
    gyro_noise_dps: float = 0.05  # white noise, rms per sample
    #: constant gyroscope bias, deg/s (3,); ``None`` draws each axis uniformly from +-gyro_bias_max_dps
    gyro_bias_dps: tuple[float, float, float] | None = None
    gyro_bias_max_dps: float = 1.0
    gyro_bias_walk_dps: float = 0.002  # bias random walk, deg/s per sqrt(s)
    #: the gyroscope's sensitivity errors: each axis' scale factor off by a normal draw of this standard
    #: deviation, and each axis' response to the others' rates likewise (clipped at three sigma). None
    #: by default; :data:`GYRO_SENSITIVITY_TOLERANCE` is the datasheet's, which no calibration here removes
    gyro_scale_sigma: float = 0.0
    gyro_cross_axis_sigma: float = 0.0
    accel_noise: float = 0.033  # m/s^2 rms
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s^2, after calibration
    mag_noise_ut: float = 0.2  # uT rms
    hard_iron_ut: tuple[float, float, float] = (0.0, 0.0, 0.0)
    soft_iron: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    mag_misalignment_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rotation vector, HMC axes vs MPU axes
    mag_rate_hz: float = 75.0
    mag_phase_s: float = 0.0  # time of the first magnetometer conversion after t = 0
    temp_c: float = 30.0
    temp_drift_c_per_min: float = 0.5
    clock_ppm: float = 0.0  # device clock error
    t_dev_offset_us: int = 0

    def __post_init__(self) -> None:
        mpu6050.gyro_fs_sel(self.gyro_range_dps)
        if self.dlpf_cfg not in mpu6050.DLPF_DELAY_S:
            raise ValueError(f"dlpf_cfg must be one of {sorted(mpu6050.DLPF_DELAY_S)}, got {self.dlpf_cfg!r}")
        mpu6050.accel_afs_sel(self.accel_range_g)
        hmc5883l.mag_scale(self.mag_gain)
        if not self.mag_rate_hz > 0:
            raise ValueError(f"mag_rate_hz must be > 0, got {self.mag_rate_hz}")
        for name in ("gyro_noise_dps", "gyro_bias_max_dps", "gyro_bias_walk_dps", "gyro_scale_sigma",
                     "gyro_cross_axis_sigma", "accel_noise", "mag_noise_ut"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if np.asarray(self.soft_iron, dtype=float).shape != (3, 3):
            raise ValueError("soft_iron must be a 3x3 matrix")

    @property
    def fs_sel(self) -> int:
        return mpu6050.gyro_fs_sel(self.gyro_range_dps)

    @property
    def afs_sel(self) -> int:
        return mpu6050.accel_afs_sel(self.accel_range_g)

    @property
    def fs_byte(self) -> int:
        """The wire format's full-scale byte."""
        return node_frame.pack_fs(self.afs_sel, self.fs_sel, self.mag_gain)


@dataclass
class NodeTrace:
    """Everything one simulated node produced, sample by sample (N samples).

    Truth: ``q`` (N, 4) sensor to ENU, ``omega`` (N, 3) true body rate rad/s, ``lin_acc`` (N, 3) ENU
    m/s^2, ``gyro_bias`` (N, 3) rad/s, ``segment_q`` (N, 4) or None (the body segment's frame).
    Measurements in SI as a perfect decoder yields them: ``gyr`` rad/s, ``acc`` m/s^2, ``mag`` uT with
    NaN rows where no fresh valid reading arrived, ``temp`` C. Raw: ``acc_counts``, ``gyr_counts``,
    ``mag_counts`` (X, Y, Z order) (N, 3) int16, ``temp_counts`` (N,), ``flags`` (N,) uint8 (wire
    format bits), ``fs`` the full-scale byte, ``seq`` (N,) and ``t_dev_us`` (N,) as sent.
    """

    name: str
    node_id: int
    rate: float
    t: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    lin_acc: np.ndarray
    gyro_bias: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    temp: np.ndarray
    acc_counts: np.ndarray
    gyr_counts: np.ndarray
    mag_counts: np.ndarray
    temp_counts: np.ndarray
    flags: np.ndarray
    fs: int
    seq: np.ndarray
    t_dev_us: np.ndarray
    segment_q: np.ndarray | None = None
    config: SensorConfig = field(default_factory=SensorConfig)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def mag_fresh(self) -> np.ndarray:
        """(N,) bool: a new magnetometer reading arrived with this sample."""
        return (self.flags & node_frame.FLAG_MAG_FRESH) != 0


def _to_counts(x: np.ndarray) -> np.ndarray:
    """Round to int16 counts, saturating like the MPU6050's output registers."""
    return np.clip(np.rint(x), -32768, 32767).astype(np.int16)


def simulate_node(
    motion: NodeMotion,
    t: np.ndarray,
    config: SensorConfig,
    earth: EarthField,
    rng: np.random.Generator,
    *,
    name: str = "node",
    node_id: int = 1,
    disturbance: Disturbance | None = None,
) -> NodeTrace:
    """Sample ``motion`` at the node times ``t`` (N,) seconds (uniform, starting at 0) with ``config``.

    :param rng: the only source of randomness (seeded by the caller), so a run is deterministic.
    :param disturbance: extra earth-frame field (uT) from nearby magnets or iron, or ``None``.
    """
    t = np.asarray(t, dtype=float)
    n = t.shape[0]
    if n < 2:
        raise ValueError("need at least 2 samples")
    dt = float(t[1] - t[0])
    rate = 1.0 / dt
    q, omega = motion.orientation(t)
    lin_acc = motion.acceleration(t)
    # The chip's low-pass shows the motion late by its group delay: a reading at t is the motion at t - d
    # (clamped at the start, where every scenario is at rest). A filter that integrates each rate over
    # the interval before its timestamp leads by dt/2, which this delay (4.8 ms at DLPF_CFG 3) offsets.
    acc_delay, gyr_delay = mpu6050.DLPF_DELAY_S[config.dlpf_cfg]
    _, omega_read = motion.orientation(np.maximum(t - gyr_delay, 0.0))
    t_acc = np.maximum(t - acc_delay, 0.0)
    q_acc, _ = motion.orientation(t_acc)
    lin_acc_read = motion.acceleration(t_acc)

    # gyroscope: true rate + constant bias + random walk + white noise
    if config.gyro_bias_dps is None:
        b0 = rng.uniform(-config.gyro_bias_max_dps, config.gyro_bias_max_dps, 3)
    else:
        b0 = np.asarray(config.gyro_bias_dps, dtype=float)
    walk = np.cumsum(rng.normal(0.0, config.gyro_bias_walk_dps * np.sqrt(dt), (n, 3)), axis=0)
    bias = np.radians(b0[None, :] + walk)
    gyr_true = omega_read + bias + np.radians(rng.normal(0.0, config.gyro_noise_dps, (n, 3)))

    # accelerometer: specific force a - g in the earth frame, rotated to the body
    f_earth = lin_acc_read + np.array([0.0, 0.0, mpu6050.STANDARD_GRAVITY])
    f_body = quat.rotate_inverse(q_acc, f_earth) + np.asarray(config.accel_bias, dtype=float)
    f_body = f_body + rng.normal(0.0, config.accel_noise, (n, 3))
    acc_counts = _to_counts(f_body / mpu6050.accel_scale(config.afs_sel))

    # magnetometer: conversions at its own rate; the node reads the latest one each sample
    k = np.floor((t - config.mag_phase_s) * config.mag_rate_hz + 1e-9).astype(np.int64)
    fresh = np.empty(n, dtype=bool)
    fresh[0] = k[0] >= 0
    fresh[1:] = (k[1:] != k[:-1]) & (k[1:] >= 0)
    ks = np.unique(k[k >= 0])
    conv_counts = np.zeros((0, 3), dtype=np.int16)
    if ks.size:
        tk = config.mag_phase_s + ks / config.mag_rate_hz
        qk, _ = motion.orientation(tk)
        b_earth = np.broadcast_to(earth.vector, (tk.shape[0], 3)).copy()
        if disturbance is not None:
            b_earth = b_earth + disturbance(tk)
        b_body = quat.rotate_inverse(qk, b_earth)
        mis = np.radians(np.asarray(config.mag_misalignment_deg, dtype=float))
        if np.any(mis):
            b_body = quat.rotate_inverse(quat.from_rotation_vector(mis), b_body)
        b_chip = b_body @ np.asarray(config.soft_iron, dtype=float).T + np.asarray(config.hard_iron_ut, dtype=float)
        b_chip = b_chip + rng.normal(0.0, config.mag_noise_ut, b_chip.shape)
        raw = np.rint(b_chip / hmc5883l.mag_scale(config.mag_gain))
        over = (raw < hmc5883l.OUTPUT_MIN) | (raw > hmc5883l.OUTPUT_MAX)
        conv_counts = np.where(over, hmc5883l.OVERFLOW, raw).astype(np.int16)
    mag_counts = np.zeros((n, 3), dtype=np.int16)
    have = k >= 0
    if ks.size:
        mag_counts[have] = conv_counts[np.searchsorted(ks, k[have])]
    overflow = np.any(mag_counts == hmc5883l.OVERFLOW, axis=1)

    temp_c = config.temp_c + config.temp_drift_c_per_min * t / 60.0
    temp_counts = _to_counts((temp_c - mpu6050.TEMP_OFFSET_C) * mpu6050.TEMP_LSB_PER_C)

    # the gyroscope's sensitivity matrix (scale on the diagonal, cross-axis off it), drawn last so that
    # every other draw is the same with it or without it; clipped at three sigma
    if config.gyro_scale_sigma > 0.0 or config.gyro_cross_axis_sigma > 0.0:
        scale = np.clip(rng.normal(0.0, config.gyro_scale_sigma, 3), -3.0 * config.gyro_scale_sigma,
                        3.0 * config.gyro_scale_sigma)
        cross = np.clip(rng.normal(0.0, config.gyro_cross_axis_sigma, (3, 3)),
                        -3.0 * config.gyro_cross_axis_sigma, 3.0 * config.gyro_cross_axis_sigma)
        gyr_true = gyr_true + omega_read @ (np.diag(scale) + cross * (1.0 - np.eye(3))).T
    gyr_counts = _to_counts(gyr_true / mpu6050.gyro_scale(config.fs_sel))

    flags = (np.where(fresh, node_frame.FLAG_MAG_FRESH, 0) | np.where(overflow, node_frame.FLAG_MAG_OVERFLOW, 0))
    flags = flags.astype(np.uint8)

    # SI as a perfect decoder yields it
    gyr = mpu6050.gyro_counts_to_rad_s(gyr_counts, config.fs_sel)
    acc = mpu6050.accel_counts_to_m_s2(acc_counts, config.afs_sel)
    mag = np.full((n, 3), np.nan)
    ok = fresh & ~overflow
    mag[ok] = mag_counts[ok].astype(float) * hmc5883l.mag_scale(config.mag_gain)
    temp = np.asarray(mpu6050.temp_counts_to_c(temp_counts), dtype=float)

    t_dev_us = (np.rint(t * 1e6 * (1.0 + config.clock_ppm * 1e-6)).astype(np.int64) + config.t_dev_offset_us)
    seg_q = motion.segment(t)[0] if motion.segment is not None else None
    return NodeTrace(
        name=name, node_id=node_id, rate=rate, t=t, q=q, omega=omega, lin_acc=lin_acc, gyro_bias=bias,
        gyr=gyr, acc=acc, mag=mag, temp=temp, acc_counts=acc_counts, gyr_counts=gyr_counts,
        mag_counts=mag_counts, temp_counts=temp_counts, flags=flags, fs=config.fs_byte,
        seq=np.arange(n, dtype=np.int64) & 0xFFFF, t_dev_us=t_dev_us, segment_q=seg_q, config=config,
    )
