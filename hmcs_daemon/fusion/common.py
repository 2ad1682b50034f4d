"""Input validation shared by every orientation filter (sensor vectors, time steps and parameters);
scalar quaternion arithmetic for per-sample code (:func:`unit3`, :func:`unit4`, :func:`quat_multiply`);
and :class:`BaselineFilter`, the scaffolding the baseline filters (GDA, HF, EKF) have in common.

Data never raises: a sensor vector that is missing, of the wrong shape, zero, NaN/inf or saturated is
returned as ``None`` so the filter skips that sensor for that step and raises a flag. Parameters do
raise: every validator raises ``ValueError`` naming the parameter.

Time-step policy (one for all filters, see :func:`resolve_dt`):

- ``dt is None``: the nominal step ``1 / sample_rate``.
- ``dt`` NaN, zero or negative (a repeated or reordered timestamp): the nominal step,
  flagged. The sample itself is real, so it is processed as if it had arrived on time.
- ``dt > max_dt`` (a gap after a lost link): clamped to ``max_dt``, flagged. Integrating one gyroscope
  reading over a long gap would turn a momentary rate into a large false rotation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion.base import OrientationFilter

#: m/s^2 per g (the MPU-6050's scale is expressed in g)
STANDARD_GRAVITY = 9.80665
#: a component at or above this fraction of the full-scale range counts as saturated
SATURATION_FRACTION = 0.98
#: default per-axis full-scale ranges (the largest MPU-6050 settings; HMC5883L gain code 7)
DEFAULT_GYR_RANGE = math.radians(2000.0)  # rad/s
DEFAULT_ACC_RANGE = 16.0 * STANDARD_GRAVITY  # m/s^2
DEFAULT_MAG_RANGE = 810.0  # microtesla (8.1 gauss)
#: default longest time step integrated, seconds
DEFAULT_MAX_DT = 0.5
#: squared norms below this are "zero" (a dead or disconnected sensor reads exactly zero)
_TINY2 = 1e-24


def check_vector(v: Any, limit: float | None = None, allow_zero: bool = False) -> np.ndarray | None:
    """A usable sensor vector, or ``None`` when the sensor must be skipped for this step.

    :param v: the reading, anything array-like of shape (3,), or ``None``.
    :param limit: per-axis full-scale range in the reading's unit; a component whose magnitude is at
        least ``SATURATION_FRACTION * limit`` marks the reading saturated. ``None`` disables the test.
    :param allow_zero: accept an all-zero vector (a gyroscope at rest reads zero; an accelerometer or
        magnetometer never does).
    :returns: the reading as a float64 array (3,), possibly the caller's own array (do not modify it),
        or ``None`` if it is missing, not of shape (3,), non-finite, zero (unless allowed) or saturated.
    """
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.shape != (3,):
        return None
    x, y, z = a.tolist()
    n2 = x * x + y * y + z * z
    # NaN fails every comparison; inf fails the upper bound
    if not n2 < math.inf:
        return None
    if not allow_zero and not n2 > _TINY2:
        return None
    if limit is not None and max(abs(x), abs(y), abs(z)) >= SATURATION_FRACTION * limit:
        return None
    return a


def resolve_dt(dt: float | None, sample_rate: float, max_dt: float) -> tuple[float, bool]:
    """The time step to integrate, seconds, and whether the given ``dt`` was replaced.

    :param dt: seconds since the previous sample, or ``None`` for the nominal step.
    :param sample_rate: nominal rate, Hz (positive, validated by the filter).
    :param max_dt: longest step integrated, seconds.
    :returns: ``(dt, flag)``; ``flag`` is True when ``dt`` was invalid (nominal step used) or clamped.
    """
    if dt is None:
        return 1.0 / sample_rate, False
    try:
        d = float(dt)
    except (TypeError, ValueError):
        return 1.0 / sample_rate, True
    if not d > 0.0:  # also NaN
        return 1.0 / sample_rate, True
    if d > max_dt:  # also +inf
        return max_dt, True
    return d, False


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def positive(name: str, value: Any) -> float:
    """``value`` as a float; ``ValueError`` naming ``name`` unless it is finite and > 0."""
    x = _number(name, value)
    if x <= 0.0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    return x


def non_negative(name: str, value: Any) -> float:
    """``value`` as a float; ``ValueError`` naming ``name`` unless it is finite and >= 0."""
    x = _number(name, value)
    if x < 0.0:
        raise ValueError(f"{name} must be non-negative, got {value!r}")
    return x


def in_range(name: str, value: Any, low: float, high: float) -> float:
    """``value`` as a float; ``ValueError`` naming ``name`` unless ``low <= value <= high``."""
    x = _number(name, value)
    if not low <= x <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {value!r}")
    return x


def one_of(name: str, value: Any, options: Any) -> Any:
    """``value`` itself; ``ValueError`` naming ``name`` and listing ``options`` (a tuple, or a dict's
    keys) unless ``value`` is one of them."""
    if value not in options:
        raise ValueError(f"{name} must be one of {', '.join(options)}, got {value!r}")
    return value


def boolean(name: str, value: Any) -> bool:
    """``value`` as a bool; ``ValueError`` naming ``name`` unless it is a bool (Python or numpy)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def vector3(name: str, value: Any, nonzero: bool = False) -> np.ndarray:
    """``value`` as a finite float64 array (3,) (a copy); ``ValueError`` naming ``name`` otherwise."""
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 3-vector of numbers, got {value!r}") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite 3-vector, got {value!r}")
    if nonzero and not np.dot(a, a) > _TINY2:
        raise ValueError(f"{name} must be a non-zero 3-vector, got {value!r}")
    return a


def optional_vector3(name: str, value: Any, nonzero: bool = False) -> np.ndarray | None:
    """:func:`vector3`, or ``None`` when ``value`` is ``None``."""
    return None if value is None else vector3(name, value, nonzero)


def unit3(x: float, y: float, z: float) -> tuple[float, float, float]:
    """The vector ``(x, y, z)`` scaled to unit length (non-zero input; Python floats, for per-sample code)."""
    n = 1.0 / math.sqrt(x * x + y * y + z * z)
    return x * n, y * n, z * n


def unit4(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """The quaternion ``(w, x, y, z)`` scaled to unit norm (non-zero input; Python floats)."""
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return w * n, x * n, y * n, z * n


def quat_multiply(w: float, x: float, y: float, z: float,
                  rw: float, rx: float, ry: float, rz: float) -> tuple[float, float, float, float]:
    """The Hamilton product ``q (x) r`` of two quaternions given as scalars ``[w, x, y, z]`` (the
    per-sample twin of :func:`hmcs_daemon.fusion.quaternion.multiply`)."""
    return (
        w * rw - x * rx - y * ry - z * rz,
        w * rx + x * rw + y * rz - z * ry,
        w * ry - x * rz + y * rw + z * rx,
        w * rz + x * ry - y * rx + z * rw,
    )


def reject_unknown(filter_name: str, unknown: dict[str, Any]) -> None:
    """``ValueError`` naming the first unknown parameter passed to filter ``filter_name``."""
    if unknown:
        key = sorted(unknown)[0]
        raise ValueError(f"unknown parameter {key!r} for filter {filter_name!r}")


def unit_quaternion(name: str, value: Any) -> np.ndarray:
    """``value`` as a unit quaternion (4,) ``[w, x, y, z]`` (a copy, normalised unless it already is to
    1e-12, so a state read and written back stays bit-exact); ``ValueError`` naming ``name`` unless it
    is four finite numbers, not all zero."""
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a quaternion [w, x, y, z], got {value!r}") from None
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite quaternion [w, x, y, z], got {value!r}")
    n = float(np.linalg.norm(a))
    if not n > 1e-12:
        raise ValueError(f"{name} must be a non-zero quaternion, got {value!r}")
    return a if abs(n - 1.0) <= 1e-12 else a / n


class BaselineFilter(OrientationFilter):
    """What the baseline filters share: settings ``q0``, ``bias0``, ``acc_range``, ``mag_range``,
    ``max_dt``; state ``q`` (4,), ``bias`` (3,) rad/s and ``initialized``; checked readings and the
    sensor flags; initialisation from the first usable accelerometer (and magnetometer) sample.

    Per-sample values are Python floats (lists), which is faster than numpy for one sample.
    A subclass validates its own settings, then calls :meth:`_common_settings` and :meth:`reset`.
    """

    #: keys of :attr:`state`, in order
    _STATE_KEYS: tuple[str, ...] = ("q", "bias", "initialized")

    def _common_settings(self, q0: Any, bias0: Any, acc_range: Any, mag_range: Any, max_dt: Any) -> None:
        """Validate and keep the settings every baseline takes (see the subclasses' docstrings)."""
        self.q0 = None if q0 is None else unit_quaternion("q0", q0)
        self.bias0 = np.zeros(3) if bias0 is None else vector3("bias0", bias0)
        self.acc_range = positive("acc_range", acc_range)
        self.mag_range = positive("mag_range", mag_range)
        self.max_dt = positive("max_dt", max_dt)

    def reset(self, keep_bias: bool = False, gap: float = math.inf) -> None:
        bias = self._bias if keep_bias and getattr(self, "_bias", None) is not None else None
        if self.q0 is None:
            self._q = [1.0, 0.0, 0.0, 0.0]
            self._initialised = False
        else:
            self._q = [float(v) for v in self.q0]
            self._initialised = True
        self._bias = [float(v) for v in self.bias0] if bias is None else list(bias)
        self._flags = (False, False, False, False)  # gyr, acc, mag rejected; dt replaced
        self._acc_error = 0.0
        self._mag_error = 0.0

    @property
    def quaternion(self) -> np.ndarray:
        return np.array(self._q)

    @property
    def state(self) -> dict[str, Any]:
        return self._get_state()

    @state.setter
    def state(self, value: dict[str, Any]) -> None:
        self._set_state(self._unpack_state(value))

    def _get_state(self) -> dict[str, Any]:
        return {"q": np.array(self._q), "bias": np.array(self._bias), "initialized": self._initialised}

    def _unpack_state(self, value: Any) -> dict[str, Any]:
        """The entries of ``value`` under :attr:`_STATE_KEYS`; ``ValueError`` listing them if any is missing."""
        try:
            return {k: value[k] for k in self._STATE_KEYS}
        except (KeyError, TypeError):
            keys = ", ".join(repr(k) for k in self._STATE_KEYS)
            raise ValueError(f"state must be a dict with keys {keys}") from None

    def _set_state(self, v: dict[str, Any]) -> None:
        self._q = [float(x) for x in unit_quaternion("state['q']", v["q"])]
        self._bias = [float(x) for x in vector3("state['bias']", v["bias"])]
        self._initialised = bool(v["initialized"])

    @property
    def internals(self) -> dict[str, Any]:
        return {
            "bias": np.array(self._bias),
            "acc_error": self._acc_error,
            "mag_error": self._mag_error,
            **self._flag_internals(),
            "initialized": self._initialised,
        }

    def _flag_internals(self) -> dict[str, bool]:
        """The sensor flags of the last sample, as :attr:`internals` entries."""
        gyr_rej, acc_rej, mag_rej, dt_bad = self._flags
        return {
            "gyr_invalid": gyr_rej,
            "acc_invalid": acc_rej,
            "mag_invalid": mag_rej,
            "acc_rejected": acc_rej,
            "mag_rejected": mag_rej,
            "dt_replaced": dt_bad,
        }

    def _read(self, gyr: Any, acc: Any, mag: Any, dt: float | None):
        """The checked readings (each float64 (3,) or ``None``) and the time step, s; sets the flags.

        :returns: ``(g, a, m, step)``.
        """
        g = check_vector(gyr, None, allow_zero=True)
        a = check_vector(acc, self.acc_range)
        m = check_vector(mag, self.mag_range)
        step, dt_bad = resolve_dt(dt, self.sample_rate, self.max_dt)
        # the magnetometer is only used together with the accelerometer
        self._flags = (g is None, a is None, mag is not None and (m is None or a is None), dt_bad)
        return g, a, m, step

    def _initialise(self, a: np.ndarray, m: np.ndarray | None) -> None:
        """Start from the orientation the accelerometer (and magnetometer) reading gives."""
        self._q = [float(v) for v in quat.from_acc_mag(a, m)]
        self._initialised = True
        self._acc_error = self._mag_error = 0.0
