"""Gyroscope bias: from a still recording, and tracked at rest while running.

Units: angular rate rad/s, specific force m/s^2, magnetic field microtesla, time seconds.

Rest detection (both :func:`bias_at_rest` and :class:`RestBiasTracker`) looks at short windows and calls
a window *still* when all of these hold:

- the gyroscope's per-axis standard deviation is below ``gyro_std_max`` (default 0.01 rad/s, 0.57 deg/s:
  well above the MPU6050 noise of about 0.05 deg/s RMS at 100 Hz, well below hand tremor);
- the accelerometer's per-axis standard deviation is below ``acc_std_max`` (default 0.08 m/s^2) and the
  gravity direction turns by less than ``acc_turn_max`` across the window (default 0.3 degrees);
- with a magnetometer, its direction turns by less than ``mag_turn_max`` (default 0.5 degrees);
- while running (a bias is known), the window's mean rate differs from the bias by less than
  ``rate_max`` (default 0.01 rad/s): a slow steady rotation (2 deg/s = 0.035 rad/s) has tiny variance but
  fails this test, so it is never absorbed into the bias.

Before any bias is known (start-up), the last test uses ``startup_rate_max`` (default 0.6 rad/s, about
the MPU6050's +-20 deg/s zero-rate offset tolerance with margin) because the bias itself is unknown; a
steady rotation about the vertical during start-up can then only be told apart from bias by the
magnetometer (the tracker also requires the gravity and field directions to stay within the same
limits across the whole start-up span, not only within each window), so keep the node still (SlimeVR asks for 20-30 s; the default needs 2 s).
Similar practice: RTIMULib ``handleGyroBias`` (fuzzy zero 0.05 g / 0.2 rad/s, EMA update), x-io Fusion's
offset algorithm (stationary within +-3 deg/s).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from hmcs_daemon.errors import CalibrationError

log = logging.getLogger(__name__)

#: MPU6050 zero-rate output tolerance (PS-MPU-6000A table 6.1: +-20 deg/s), rad/s
ZRO_TOLERANCE = math.radians(20.0)


@dataclass(frozen=True, slots=True)
class RestThresholds:
    """Thresholds of the rest test (see the module docstring). Angles in radians, rates in rad/s."""

    gyro_std_max: float = 0.01
    acc_std_max: float = 0.08
    acc_turn_max: float = math.radians(0.3)
    mag_turn_max: float = math.radians(0.5)
    rate_max: float = 0.01
    startup_rate_max: float = 0.6

    def __post_init__(self) -> None:
        for name in ("gyro_std_max", "acc_std_max", "acc_turn_max", "mag_turn_max", "rate_max", "startup_rate_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")


@dataclass(frozen=True, slots=True)
class GyroBias:
    """A bias estimate: ``bias`` (3,) rad/s, the per-axis standard deviation of the rate (3,) rad/s,
    the number of samples averaged and the mean die temperature (degrees C, NaN if unknown)."""

    bias: np.ndarray
    std: np.ndarray
    n_samples: int
    temperature_c: float = float("nan")


def _turn(first: np.ndarray, last: np.ndarray) -> float:
    """Angle (rad) between two vectors."""
    c = float(np.dot(first, last) / (np.linalg.norm(first) * np.linalg.norm(last) + 1e-300))
    return math.acos(min(1.0, max(-1.0, c)))


def window_is_still(gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray | None, bias: np.ndarray | None,
                    th: RestThresholds) -> tuple[bool, str]:
    """The rest test on one window; ``(still, reason)`` where ``reason`` says which test failed.

    :param gyr: (n, 3) rad/s; :param acc: (n, 3) m/s^2; :param mag: (n, 3) uT (NaN rows ignored) or None.
    :param bias: the current bias (3,) rad/s, or None at start-up.
    """
    g_std = gyr.std(axis=0)
    if np.any(g_std > th.gyro_std_max):
        return False, f"gyro moving (std {np.degrees(g_std.max()):.2f} deg/s)"
    if np.any(acc.std(axis=0) > th.acc_std_max):
        return False, f"accelerometer moving (std {acc.std(axis=0).max():.3f} m/s^2)"
    k = max(1, len(acc) // 4)  # compare the means of the first and last quarters (noise-robust)
    if _turn(acc[:k].mean(axis=0), acc[-k:].mean(axis=0)) > th.acc_turn_max:
        return False, "gravity direction turning"
    if mag is not None:
        m = mag[~np.isnan(mag).any(axis=1)]
        if len(m) >= 4:
            km = max(1, len(m) // 4)
            if _turn(m[:km].mean(axis=0), m[-km:].mean(axis=0)) > th.mag_turn_max:
                return False, "magnetic field direction turning"
    mean = gyr.mean(axis=0)
    if bias is None:
        if np.linalg.norm(mean) > th.startup_rate_max:
            return False, f"rate {np.degrees(np.linalg.norm(mean)):.1f} deg/s too large for a bias"
    elif np.linalg.norm(mean - bias) > th.rate_max:
        return False, "steady rotation (rate differs from the bias)"
    return True, ""


def bias_at_rest(gyr, acc, sample_rate: float, mag=None, temp=None, *, window_s: float = 0.5,
                 min_still_s: float = 2.0, thresholds: RestThresholds | None = None) -> GyroBias:
    """Gyroscope bias from a recording of a node lying still.

    Splits the recording into windows of ``window_s`` seconds, keeps the still ones (start-up test, see the
    module docstring) and averages the rate over them.

    :param gyr: (N, 3) rad/s. :param acc: (N, 3) m/s^2. :param mag: (N, 3) uT or None.
    :param temp: (N,) degrees C or None. :param sample_rate: Hz.
    :raises CalibrationError: fewer than ``min_still_s`` seconds of still data (the message says why the
        windows were rejected).
    """
    gyr = np.asarray(gyr, dtype=float)
    acc = np.asarray(acc, dtype=float)
    if gyr.ndim != 2 or gyr.shape[1] != 3 or acc.shape != gyr.shape:
        raise ValueError(f"gyr and acc must both be (N, 3), got {gyr.shape} and {acc.shape}")
    if not sample_rate > 0:
        raise ValueError(f"sample_rate must be positive, got {sample_rate!r}")
    th = thresholds or RestThresholds()
    mag = None if mag is None else np.asarray(mag, dtype=float)
    w = max(4, int(round(window_s * sample_rate)))
    keep = np.zeros(len(gyr), dtype=bool)
    reasons: dict[str, int] = {}
    for s in range(0, len(gyr) - w + 1, w):
        sl = slice(s, s + w)
        ok, why = window_is_still(gyr[sl], acc[sl], None if mag is None else mag[sl], None, th)
        if ok:
            keep[sl] = True
        else:
            key = why.split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
    n = int(keep.sum())
    if n < min_still_s * sample_rate:
        why = ", ".join(f"{k}: {v} windows" for k, v in reasons.items()) or "recording too short"
        raise CalibrationError(
            f"gyro bias: only {n / sample_rate:.1f} s of still data, need {min_still_s:.1f} s ({why}); "
            "put the node down on a firm surface and do not touch it")
    bias = gyr[keep].mean(axis=0)
    if np.linalg.norm(bias) > ZRO_TOLERANCE:
        log.warning("gyro bias %.1f deg/s exceeds the MPU6050 zero-rate tolerance of 20 deg/s",
                    math.degrees(float(np.linalg.norm(bias))))
    t = float("nan")
    if temp is not None:
        tv = np.asarray(temp, dtype=float)[keep]
        if np.isfinite(tv).any():
            t = float(np.nanmean(tv))
    return GyroBias(bias=bias, std=gyr[keep].std(axis=0), n_samples=n, temperature_c=t)


class RestBiasTracker:
    """Estimates the gyroscope bias at start-up while the node is still, then tracks it at rest.

    Feed every sample with :meth:`update`; subtract :attr:`bias` from the rate before the filter.
    Samples are grouped in windows of ``window_s``; each full window is tested for rest (module
    docstring). Start-up: once ``startup_s`` seconds of consecutive still windows are seen, their mean
    rate becomes the bias and :attr:`valid` turns true. Running: each still window moves the bias towards
    its mean rate with time constant ``tau_s`` (exponential average), so slow thermal drift is followed
    while brief pauses barely move it.

    :param sample_rate: Hz. :param initial_bias: a known bias (3,) rad/s, e.g. from the calibration file;
        then the tracker starts valid and only tracks.
    """

    def __init__(self, sample_rate: float, initial_bias=None, *, window_s: float = 0.5, startup_s: float = 2.0,
                 tau_s: float = 60.0, thresholds: RestThresholds | None = None) -> None:
        if not (isinstance(sample_rate, (int, float)) and sample_rate > 0):
            raise ValueError(f"sample_rate must be a positive number of Hz, got {sample_rate!r}")
        for name, v in (("window_s", window_s), ("startup_s", startup_s), ("tau_s", tau_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        self.thresholds = thresholds or RestThresholds()
        self._w = max(4, int(round(window_s * sample_rate)))
        self._startup_windows = max(1, int(math.ceil(startup_s / (self._w / sample_rate))))
        self._alpha = min(1.0, (self._w / sample_rate) / tau_s)
        self._initial = None if initial_bias is None else np.array(initial_bias, dtype=float).reshape(3)
        self.reset()

    def reset(self) -> None:
        """Back to the initial bias (or to "unknown" when none was given)."""
        self._bias = None if self._initial is None else self._initial.copy()
        self._buf_g = np.empty((self._w, 3))
        self._buf_a = np.empty((self._w, 3))
        self._buf_m = np.full((self._w, 3), np.nan)
        self._n = 0
        self._has_mag = False
        self._startup_sum = np.zeros(3)
        self._startup_count = 0
        self._ref_acc: np.ndarray | None = None
        self._ref_mag: np.ndarray | None = None
        self._at_rest = False

    @property
    def valid(self) -> bool:
        """True once a bias is known."""
        return self._bias is not None

    @property
    def bias(self) -> np.ndarray:
        """Current bias (3,) rad/s; zeros until :attr:`valid`."""
        return np.zeros(3) if self._bias is None else self._bias.copy()

    @property
    def at_rest(self) -> bool:
        """Whether the last complete window was still."""
        return self._at_rest

    def update(self, gyr, acc, mag=None) -> np.ndarray:
        """Add one sample (gyr (3,) rad/s, acc (3,) m/s^2, mag (3,) uT or None); return :attr:`bias`."""
        i = self._n
        self._buf_g[i] = gyr
        self._buf_a[i] = acc
        if mag is None:
            self._buf_m[i] = np.nan
        else:
            self._buf_m[i] = mag
            self._has_mag = True
        self._n = i + 1
        if self._n == self._w:
            self._close_window()
        return self.bias

    def _close_window(self) -> None:
        self._n = 0
        mag = self._buf_m if self._has_mag else None
        self._has_mag = False
        still, _ = window_is_still(self._buf_g, self._buf_a, mag, self._bias, self.thresholds)
        self._at_rest = still
        mean = self._buf_g.mean(axis=0)
        if self._bias is None:
            if not still:
                self._startup_count = 0
                return
            acc_mean = self._buf_a.mean(axis=0)
            mag_mean = None if mag is None else np.nanmean(mag, axis=0)
            if self._startup_count and (
                    _turn(self._ref_acc, acc_mean) > self.thresholds.acc_turn_max
                    or (mag_mean is not None and self._ref_mag is not None
                        and _turn(self._ref_mag, mag_mean) > self.thresholds.mag_turn_max)):
                self._startup_count = 0  # slowly turning across windows: start again from here
            if self._startup_count == 0:
                self._startup_sum[:] = 0.0
                self._ref_acc, self._ref_mag = acc_mean, mag_mean
            self._startup_sum += mean
            self._startup_count += 1
            if self._startup_count >= self._startup_windows:
                self._bias = self._startup_sum / self._startup_count
                log.info("gyro bias at start-up: %s deg/s", np.round(np.degrees(self._bias), 3))
        elif still:
            self._bias = self._bias + self._alpha * (mean - self._bias)
