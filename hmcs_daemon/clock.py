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
run maps exactly as the live run did. A device clock may run up to +-0.5 % off nominal (an Arduino's
ceramic resonator, ``../shared/decisions.md``), so the fitted drift is allowed up to +-1 %.

Formats without a device clock (WitMotion without time packets, i2cdevlib and CSV text lines) have
only arrival times, and a Bluetooth link delivers them in bursts (100 ms, up to a second): every
sample of a chunk shares one arrival time. :class:`ArrivalClock` gives such samples a device clock of
their own: one step of the device's *real* sample period per sample, the period estimated from the
arrivals with the same lower-envelope fit (arrivals against sample count), so a burst loses nothing
and the times do not drift from the host clock.
"""

from __future__ import annotations

import math
from collections import deque
from math import isfinite


#: largest relative drift any clock mapping follows (1 %: twice a ceramic resonator's +-0.5 %)
MAX_DRIFT = 0.01


class ClockMapper:
    """Lower-envelope fit of host time against device time for one node.

    :param window_s: device-time length of one envelope window, seconds.
    :param n_windows: how many past window minima the drift fit uses (about ``window_s * n_windows``
        seconds of history).
    :param max_drift: largest believable relative clock drift (0.01 = 1 %, twice the +-0.5 % a ceramic
        resonator may be off); fitted slopes are clipped to it so a few odd windows cannot tilt the mapping.
    """

    def __init__(self, window_s: float = 2.0, n_windows: int = 30, max_drift: float = MAX_DRIFT) -> None:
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
        if not (isfinite(t_dev) and isfinite(t_host)):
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
        # the line may never lie above an observation: transports only add delay (offset() and
        # to_host() written out: this runs for every sample)
        off = self._a + self._b * (t_dev - self._t_ref)
        below = off - d
        if below > 0.0:
            self._a -= below
            off = self._a + self._b * (t_dev - self._t_ref)
        return t_dev + off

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


class ArrivalClock:
    """A device clock for samples that carry none, from their arrival times alone.

    Sample ``n`` gets ``t_dev(n) = t_dev(n - 1) + P``, where ``P`` is the device's real sample period:
    the nominal period ``1 / rate_hz`` corrected by the drift of the lower envelope of the arrivals
    against the nominal sample times ``n / rate_hz`` (a :class:`ClockMapper`). Samples that arrive
    together (a Bluetooth burst) therefore get evenly spaced, increasing times, and the device clock
    keeps pace with the host clock even when the device runs up to +-1 % off its nominal rate. The
    first sample's time is its arrival time, so ``t_dev`` lives near the host clock.

    Gaps: a sample known to be lost (a rejected text line, an incomplete WitMotion period) is counted
    with :meth:`skip`, so the times after it stay right. When a sample arrives more than ``resync_s``
    later than the envelope predicts, after a silence of the link of at least half that, samples were
    lost unseen (a link that broke and came back): the clock jumps forward to the arrival and counts
    the missing periods in :attr:`lost`.

    The same arrivals always give the same times, so a replay of a recording times its samples
    exactly as the live run did.

    :param rate_hz: the device's nominal sample rate, Hz.
    :param resync_s: lateness beyond the envelope (seconds) taken as lost samples rather than link
        delay; longer than any burst a link holds back (Bluetooth SPP: up to about 1 s).
    """

    def __init__(self, rate_hz: float = 100.0, resync_s: float = 3.0, window_s: float = 2.0,
                 n_windows: int = 30, max_drift: float = MAX_DRIFT) -> None:
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 100_000):
            raise ValueError(f"rate_hz must be a sample rate in (0, 100000] Hz, got {rate_hz!r}")
        if not (math.isfinite(resync_s) and resync_s > 0):
            raise ValueError(f"resync_s must be a positive number of seconds, got {resync_s!r}")
        self.period_nominal = 1.0 / float(rate_hz)
        self.resync_s = float(resync_s)
        self._mapper = ClockMapper(window_s=window_s, n_windows=n_windows, max_drift=max_drift)
        self.reset()

    def reset(self) -> None:
        """Start over (the next sample's time is its arrival time); :attr:`lost` is kept."""
        self._mapper.reset()
        self._n = 0  # samples (seen or skipped) since the start
        self._t = math.nan  # time given to the last sample
        self._t0 = math.nan
        self._last_arrival = math.nan
        if not hasattr(self, "lost"):
            self.lost = 0

    @property
    def period(self) -> float:
        """The estimated real sample period, seconds."""
        return self.period_nominal * (1.0 + self._mapper.drift)

    def skip(self, count: int = 1) -> None:
        """``count`` samples existed but were not decoded: their periods pass all the same."""
        if math.isfinite(self._t):
            self._n += count
            self._t += count * self.period

    def next(self, t_arrival: float) -> float:
        """The device time of the next sample, which arrived at host time ``t_arrival`` (seconds).
        NaN arrival times (offline data) step by the nominal period."""
        if not math.isfinite(self._t):
            self._t = self._t0 = t_arrival if math.isfinite(t_arrival) else 0.0
            if math.isfinite(t_arrival):
                self._mapper.update(0.0, t_arrival)
                self._last_arrival = t_arrival
            return self._t
        self._n += 1
        u = self._n * self.period_nominal
        if math.isfinite(t_arrival):
            late = t_arrival - self._mapper.to_host(u)
            silence = t_arrival - self._last_arrival if math.isfinite(self._last_arrival) else 0.0
            self._last_arrival = t_arrival
            # samples lost unseen: the link fell silent and the device went on meanwhile (a steady
            # lateness without a silence is a rate the drift fit cannot follow, not a loss)
            if late > self.resync_s and silence > 0.5 * self.resync_s:
                missing = int(late / self.period)
                self.lost += missing
                self._n += missing
                self._t += missing * self.period
                u = self._n * self.period_nominal
            self._mapper.update(u, t_arrival)
        self._t += self.period
        return self._t
