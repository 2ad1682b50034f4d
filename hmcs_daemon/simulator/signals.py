"""Smooth scalar signals of time with exact first and second derivatives.

A signal is called with a time array ``t`` (seconds, shape (N,)) and returns ``(f, df, ddf)``, three
arrays of shape (N,): the value and its first and second time derivatives. Signals add (``a + b``),
multiply (``a * b``) and scale (``2.0 * a``), so the motion of every scenario is written as a sum of
a few smooth terms and its angular rate is exact, not finite-differenced.
"""

from __future__ import annotations

import math

import numpy as np

Triple = tuple[np.ndarray, np.ndarray, np.ndarray]


class Signal:
    """Base class: a C2 function of time with analytic derivatives."""

    def __call__(self, t) -> Triple:
        raise NotImplementedError

    def value(self, t) -> np.ndarray:
        """Only the value ``f(t)``."""
        return self(t)[0]

    def __add__(self, other: "Signal | float") -> "Signal":
        return _Sum(self, _as_signal(other))

    __radd__ = __add__

    def __mul__(self, other: "Signal | float") -> "Signal":
        if isinstance(other, Signal):
            return _Product(self, other)
        return _Scaled(self, float(other))

    __rmul__ = __mul__

    def __neg__(self) -> "Signal":
        return _Scaled(self, -1.0)

    def __sub__(self, other: "Signal | float") -> "Signal":
        return _Sum(self, -_as_signal(other))


def _as_signal(x: "Signal | float") -> Signal:
    return x if isinstance(x, Signal) else Const(float(x))


class Const(Signal):
    """A constant ``c``."""

    def __init__(self, c: float) -> None:
        self.c = float(c)

    def __call__(self, t) -> Triple:
        t = np.asarray(t, dtype=float)
        z = np.zeros_like(t)
        return z + self.c, z, z.copy()


class Linear(Signal):
    """``rate * (t - t0)``."""

    def __init__(self, rate: float, t0: float = 0.0) -> None:
        self.rate, self.t0 = float(rate), float(t0)

    def __call__(self, t) -> Triple:
        t = np.asarray(t, dtype=float)
        return self.rate * (t - self.t0), np.full_like(t, self.rate), np.zeros_like(t)


class Sine(Signal):
    """``amp * sin(2 pi freq t + phase)``; ``freq`` in Hz, ``phase`` in radians."""

    def __init__(self, amp: float, freq: float, phase: float = 0.0) -> None:
        self.amp, self.w, self.phase = float(amp), 2.0 * math.pi * float(freq), float(phase)

    def __call__(self, t) -> Triple:
        x = self.w * np.asarray(t, dtype=float) + self.phase
        s, c = np.sin(x), np.cos(x)
        return self.amp * s, self.amp * self.w * c, -self.amp * self.w**2 * s


class SmoothStep(Signal):
    """A minimum-jerk step from ``a`` (before ``t0``) to ``b`` (after ``t1``); C2 everywhere."""

    def __init__(self, t0: float, t1: float, a: float = 0.0, b: float = 1.0) -> None:
        if not t1 > t0:
            raise ValueError(f"SmoothStep needs t1 > t0, got t0={t0}, t1={t1}")
        self.t0, self.t1, self.a, self.b = float(t0), float(t1), float(a), float(b)

    def __call__(self, t) -> Triple:
        T = self.t1 - self.t0
        u = np.clip((np.asarray(t, dtype=float) - self.t0) / T, 0.0, 1.0)
        d = self.b - self.a
        s = u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
        ds = 30.0 * u**2 * (1.0 - u) ** 2 / T
        dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / T**2
        return self.a + d * s, d * ds, d * dds


class Window(Signal):
    """0 outside ``[t0, t1]``, 1 inside, with minimum-jerk ramps of ``ramp`` seconds at both ends."""

    def __init__(self, t0: float, t1: float, ramp: float) -> None:
        if not (ramp > 0 and t1 - t0 >= 2 * ramp):
            raise ValueError(f"Window needs ramp > 0 and t1 - t0 >= 2*ramp, got {t0}, {t1}, {ramp}")
        self._sig = SmoothStep(t0, t0 + ramp) * SmoothStep(t1 - ramp, t1, 1.0, 0.0)

    def __call__(self, t) -> Triple:
        return self._sig(t)


class Burst(Signal):
    """``amp * hann(t) * sin(2 pi freq (t - t0) + phase)`` on ``[t0, t0 + duration]``, 0 elsewhere.

    With ``phase = 0`` the value, slope and curvature are all zero at both ends (C2 bursts), which is
    what a shake or a jolt of the sensor looks like in position.
    """

    def __init__(self, t0: float, duration: float, freq: float, amp: float, phase: float = 0.0) -> None:
        if not duration > 0:
            raise ValueError(f"Burst duration must be > 0, got {duration}")
        self.t0, self.T, self.w, self.amp, self.phase = float(t0), float(duration), 2 * math.pi * freq, float(amp), phase

    def __call__(self, t) -> Triple:
        t = np.asarray(t, dtype=float)
        u = (t - self.t0) / self.T
        inside = (u >= 0.0) & (u <= 1.0)
        k = 2.0 * math.pi / self.T
        h = 0.5 * (1.0 - np.cos(k * (t - self.t0)))
        dh = 0.5 * k * np.sin(k * (t - self.t0))
        ddh = 0.5 * k * k * np.cos(k * (t - self.t0))
        x = self.w * (t - self.t0) + self.phase
        s, c = np.sin(x), np.cos(x)
        f = h * s
        df = dh * s + h * self.w * c
        ddf = ddh * s + 2.0 * dh * self.w * c - h * self.w**2 * s
        z = np.zeros_like(t)
        return (np.where(inside, self.amp * f, z), np.where(inside, self.amp * df, z),
                np.where(inside, self.amp * ddf, z))


class _Sum(Signal):
    def __init__(self, a: Signal, b: Signal) -> None:
        self.a, self.b = a, b

    def __call__(self, t) -> Triple:
        fa, da, dda = self.a(t)
        fb, db, ddb = self.b(t)
        return fa + fb, da + db, dda + ddb


class _Scaled(Signal):
    def __init__(self, a: Signal, k: float) -> None:
        self.a, self.k = a, k

    def __call__(self, t) -> Triple:
        f, d, dd = self.a(t)
        return self.k * f, self.k * d, self.k * dd


class _Product(Signal):
    def __init__(self, a: Signal, b: Signal) -> None:
        self.a, self.b = a, b

    def __call__(self, t) -> Triple:
        fa, da, dda = self.a(t)
        fb, db, ddb = self.b(t)
        return fa * fb, da * fb + fa * db, dda * fb + 2.0 * da * db + fa * ddb


def total(terms: list[Signal]) -> Signal:
    """The sum of ``terms`` (0 when empty)."""
    out: Signal = Const(0.0)
    for s in terms:
        out = out + s
    return out
