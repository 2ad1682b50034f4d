"""The one interface of every orientation filter, and the registry that creates them by name.

A filter is pure: arrays in, quaternion out; ``dt`` is passed in; no I/O, threads, clocks or logging.
Settings (tuning, validated once), coefficients derived from them, and per-sample state are kept apart,
so a run can be split and resumed by carrying :attr:`OrientationFilter.state` over.
"""

from __future__ import annotations

import abc
import importlib
import math
from typing import Any, Callable, Mapping

import numpy as np


class OrientationFilter(abc.ABC):
    """Base class of the AHF and its baselines.

    Quaternions are ``[w, x, y, z]``, body to ENU earth. Units: gyroscope rad/s, accelerometer m/s^2,
    magnetometer microtesla, time seconds.
    """

    #: registry name ("ahf", "gda", "hf", "ekf")
    name: str = ""

    def __init__(self, sample_rate: float = 100.0) -> None:
        if not np.isfinite(sample_rate) or sample_rate <= 0:
            raise ValueError(f"sample_rate must be a positive number of Hz, got {sample_rate!r}")
        self.sample_rate = float(sample_rate)

    @abc.abstractmethod
    def update(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        """Advance one sample and return the new orientation (4,).

        :param gyr: angular rate, rad/s, (3,).
        :param acc: specific force, m/s^2, (3,).
        :param mag: magnetic field, microtesla, (3,), or ``None`` for a 6-axis update.
        :param dt: time since the previous sample, seconds; ``None`` means ``1 / sample_rate``.
        """

    def update_batch(self, gyr, acc, mag=None, dt=None, internals: bool = False):
        """Run :meth:`update` over ``(N, 3)`` arrays and return ``(N, 4)`` quaternions.

        ``mag`` rows of NaN mean "no magnetometer for this sample"; ``dt`` may be a scalar, ``None``
        or an ``(N,)`` array whose NaN entries mean the nominal step (as ``dt=None`` does in
        :meth:`update`, so they raise no flag). Subclasses may override with a faster path that gives the same results.

        With ``internals=True`` returns ``(q, values)`` where ``values`` maps each name of
        :attr:`internals` to an array with one row per sample holding what :attr:`internals` gives
        after that sample (see :func:`stack_internals`).
        """
        gyr = np.asarray(gyr, dtype=float)
        acc = np.asarray(acc, dtype=float)
        n = gyr.shape[0]
        out = np.empty((n, 4))
        dts = np.broadcast_to(np.asarray(np.nan if dt is None else dt, dtype=float), (n,))
        rows: list[dict[str, Any]] = []
        for i in range(n):
            m = None
            if mag is not None:
                row = mag[i]
                if not np.any(np.isnan(row)):
                    m = row
            d = dts[i]
            out[i] = self.update(gyr[i], acc[i], m, None if np.isnan(d) else float(d))
            if internals:
                rows.append(self.internals)
        if not internals:
            return out
        return out, stack_internals(rows, self.internals)

    @abc.abstractmethod
    def reset(self, keep_bias: bool = False, gap: float = math.inf) -> None:
        """Start over: the next sample initialises the orientation again.

        ``keep_bias=False`` (a first start) forgets everything learned. ``keep_bias=True`` is a warm
        start after ``gap`` seconds without data (a link that dropped and came back; ``inf``: unknown):
        the orientation and what is tied to it start over, but what the filter learned of the chip,
        its gyroscope bias, is kept, trusted less by the gap's time as the filter's own bias model
        says. A filter without a learned bias starts over either way.
        """

    @property
    @abc.abstractmethod
    def quaternion(self) -> np.ndarray:
        """Current orientation (4,), ``[w, x, y, z]``, body to ENU earth."""

    @property
    @abc.abstractmethod
    def state(self) -> dict[str, Any]:
        """A copy of the per-sample state; assigning it back resumes the run exactly."""

    @state.setter
    @abc.abstractmethod
    def state(self, value: dict[str, Any]) -> None: ...

    @property
    @abc.abstractmethod
    def internals(self) -> dict[str, Any]:
        """Read-only internal values for display (for example ``lambda``, ``acc_error``,
        ``mag_error``, ``bias`` in rad/s, ``acc_rejected``, ``mag_rejected``)."""

    def internals_snapshot(self) -> Mapping[str, Any]:
        """What :attr:`internals` gives now, kept for a reader that comes later (the daemon's outputs):
        a copy by default; a filter whose state is one array may return a
        :class:`hmcs_daemon.fusion.snapshot.StateInternals`, which builds the values only when read."""
        return dict(self.internals)


def stack_internals(rows: list[dict[str, Any]], template: dict[str, Any]) -> dict[str, np.ndarray]:
    """Per-sample :attr:`OrientationFilter.internals` dicts as one array per name, a row per sample.

    Booleans become a bool array (N,), integers int64 (N,), other numbers float (N,), arrays (N, ...).
    A value that is None for some samples (for example ``mag_ref`` before a reference exists) is a row
    of NaN there; one that is None for every sample is an (N, 3) array of NaN. ``template`` (the
    internals of any sample) gives the names when ``rows`` is empty.
    """
    n = len(rows)
    out: dict[str, np.ndarray] = {}
    for key in (rows[0] if rows else template):
        values = [r[key] for r in rows]
        given = next((v for v in values if v is not None), template.get(key))
        if isinstance(given, (bool, np.bool_)):
            out[key] = np.array(values, dtype=bool).reshape(n)
        elif isinstance(given, (int, np.integer)):
            out[key] = np.array(values, dtype=np.int64).reshape(n)
        elif given is None or isinstance(given, np.ndarray):
            shape = (3,) if given is None else np.shape(given)
            a = np.full((n,) + shape, np.nan)
            for i, v in enumerate(values):
                if v is not None:
                    a[i] = v
            out[key] = a
        else:
            out[key] = np.array(values, dtype=float).reshape(n)
    return out


_REGISTRY: dict[str, str] = {
    "ahf": "hmcs_daemon.fusion.ahf:AdaptiveHybridFilter",
    "gda": "hmcs_daemon.fusion.gda:GradientDescentFilter",
    "hf": "hmcs_daemon.fusion.hf:HybridFilter",
    "ekf": "hmcs_daemon.fusion.ekf:QuaternionEKF",
}


def available() -> list[str]:
    """Names accepted by :func:`create`."""
    return sorted(_REGISTRY)


def filter_class(name: str) -> Callable[..., OrientationFilter]:
    """The class registered under ``name`` (imported lazily)."""
    try:
        target = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown filter {name!r}; choose one of {', '.join(available())}") from None
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def create(name: str, sample_rate: float = 100.0, **params: Any) -> OrientationFilter:
    """Create the filter ``name`` ("ahf", "gda", "hf" or "ekf") with its parameters.

    Unknown or invalid parameters raise ``ValueError`` naming the parameter.
    """
    return filter_class(name)(sample_rate=sample_rate, **params)
