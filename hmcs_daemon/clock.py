"""Mapping a node's device clock onto host time.

The decoder already unwraps the device timestamp (``Sample.t_dev``, seconds). What is left is the
relation between that clock and the host's ``time.monotonic()``: ``t_host = t_dev + offset(t_dev)``.
Every transport only ever *adds* delay (Bluetooth bursts, OS scheduling), so the arrival times lie on or
above the true relation and the best estimate of it is the *lower envelope* of ``t_host - t_dev``
(sensor-facts.md section 3.5). The two clocks also drift apart (crystal tolerance, tens of ppm), so the
envelope is a line: the minima of ``d = t_host - t_dev`` over fixed windows of device time are fitted
by least squares for the slope (the drift), and the line is then lowered until no window minimum
lies below it. A sample arriving below the line (which the transport cannot cause) lowers the line at
once. The mapping is deterministic: the same samples give the same mapping, so a replay of a recorded
run maps exactly as the live run did.
"""

from __future__ import annotations

import math
from collections import deque


class ClockMapper:
    """Lower-envelope fit of host time against device time for one node.

    :param window_s: device-time length of one envelope window, seconds.
    :param n_windows: how many past window minima the drift fit uses (about ``window_s * n_windows``
        seconds of history).
    :param max_drift: largest believable relative clock drift (1e-3 = 1000 ppm); fitted slopes are
        clipped to it so a few odd windows cannot tilt the mapping.
    """

    def __init__(self, window_s: float = 2.0, n_windows: int = 30, max_drift: float = 1e-3) -> None:
        if not (window_s > 0 and math.isfinite(window_s)):
            raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
        if n_windows < 2:
            raise ValueError(f"n_windows must be at least 2, got {n_windows!r}")
        if not (max_drift >= 0):
            raise ValueError(f"max_drift must be >= 0, got {max_drift!r}")
        self.window_s = float(window_s)
        self.n_windows = int(n_windows)
        self.max_drift = float(max_drift)
        self.reset()

    def reset(self) -> None:
        """Forget the mapping (after a reconnect, or when the device clock jumped)."""
        self._minima: deque[tuple[float, float]] = deque(maxlen=self.n_windows)
        self._win_start = math.nan
        self._win_min = (math.nan, math.inf)  # (t_dev, d) of the current window's minimum
        self._t_ref = math.nan  # device time the line is expressed around (numerical conditioning)
        self._a = math.inf  # offset at t_ref
        self._b = 0.0  # drift: d(offset)/d(t_dev)
        self.samples = 0

    @property
    def valid(self) -> bool:
        """True once at least one sample has been seen."""
        return self.samples > 0

    @property
    def drift(self) -> float:
        """Fitted relative drift of the host clock against the device clock (dimensionless)."""
        return self._b

    def offset(self, t_dev: float) -> float:
        """Estimated ``t_host - t_dev`` at device time ``t_dev``, seconds (NaN before the first sample)."""
        if not self.valid:
            return math.nan
        return self._a + self._b * (t_dev - self._t_ref)

    def to_host(self, t_dev: float) -> float:
        """Host time (``time.monotonic()`` domain) at which device time ``t_dev`` happened."""
        return t_dev + self.offset(t_dev)

    def update(self, t_dev: float, t_host: float) -> float:
        """Add one observation and return the mapped host time of ``t_dev``.

        :param t_dev: device time of the sample, seconds.
        :param t_host: arrival time of the sample's bytes, seconds. NaN (offline data) leaves the
            mapping untouched.
        """
        if not (math.isfinite(t_dev) and math.isfinite(t_host)):
            return self.to_host(t_dev) if self.valid else math.nan
        d = t_host - t_dev
        if self.samples == 0:
            self._t_ref = t_dev
            self._win_start = t_dev
            self._a = d
        self.samples += 1
        if t_dev - self._win_start >= self.window_s:
            self._close_window(t_dev)
        if d < self._win_min[1]:
            self._win_min = (t_dev, d)
        # the line may never lie above an observation: transports only add delay
        below = self.offset(t_dev) - d
        if below > 0.0:
            self._a -= below
        return self.to_host(t_dev)

    def _close_window(self, t_dev: float) -> None:
        if math.isfinite(self._win_min[1]):
            self._minima.append(self._win_min)
        # windows are aligned to the first sample so every run of the same data closes them identically
        n = math.floor((t_dev - self._win_start) / self.window_s)
        self._win_start += n * self.window_s
        self._win_min = (math.nan, math.inf)
        if len(self._minima) >= 2:
            self._fit()

    def _fit(self) -> None:
        ts = [t - self._t_ref for t, _ in self._minima]
        ds = [d for _, d in self._minima]
        n = len(ts)
        mt = sum(ts) / n
        md = sum(ds) / n
        var = sum((t - mt) ** 2 for t in ts)
        b = 0.0 if var <= 0 else sum((t - mt) * (d - md) for t, d in zip(ts, ds)) / var
        b = max(-self.max_drift, min(self.max_drift, b))
        # lower the line onto the envelope: no window minimum below it
        self._b = b
        self._a = min(d - b * t for t, d in zip(ts, ds))
