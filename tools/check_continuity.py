#!/usr/bin/env python3
"""Continuity of a filter: does its accuracy jump when its input changes by float noise?

    python3 tools/check_continuity.py [--shared DIR] [--scenario NAME ...] [--no-broad] [--no-scenarios]
        [--filter ahf|gda|hf|ekf|vqf] [--mode default|paper] [--param NAME=VALUE ...] [--duration S]
        [--seed N] [--perturb-seed N] [--perturb gam] [--count-scale C] [--also-scale C ...] [--seeds K]
        [--split] [--diagnose] [--json PATH]

For every recording (the simulator's benchmark scenarios, one row per node, and the BROAD trials in
``DIR/datasets/broad``; ``DIR`` defaults to ``../shared`` beside the repository and is skipped when
absent) the filter runs three times from the same start:

- as recorded, ``dt`` the differences of the exact sample grid ``t_i = i / rate``;
- with every timestamp moved by a seeded uniform random amount within +-1e-12 s (``--time-jitter``);
- with every sensor reading moved by one count of its chip, a seeded random sign per component: the
  scales of the MPU6050 and HMC5883L as the simulator configures them (gyroscope +-2000 deg/s,
  16.4 LSB per deg/s; accelerometer +-4 g, 8192 LSB/g; HMC5883L gain 1, 1090 LSB/G), used for the
  BROAD trials too.

It prints the change of the total-error RMSE (:func:`hmcs_daemon.metrics.summarize`, degrees, over
each recording's scored samples) per recording. A continuous filter changes it by far less than
0.01 deg (the criterion); a filter with hard switches (thresholds, timers, latches) turns the noise
into different decisions and the error jumps.

``--split`` says where in the recording the response enters: per recording, the RMS over the
``--seeds`` of the change when the readings move only at rest, only in motion, or only in the last
3 s of each rest (the rest from the default AHF's unperturbed rest weight, so the same samples for
every filter; :func:`split_changes`). For a noise response the rest's and the motion's changes add
up to the whole.

``--diagnose`` (AHF only) also says where: the first sample at which the flags of the perturbed run
differ from the unperturbed one (and which bits), and the first sample at which each state field
(``STATE_FIELDS``) differs by more than ``--tol``, earliest first.

``--mode paper`` runs the AHF with every extension switched off (:data:`PAPER_MODE`); ``--filter gda``
runs Madgwick's filter, ``--filter vqf`` VQF online (the ``vqf`` package, causal, defaults; it takes a
fixed sample time, so its timestamp column is 0 by construction). ``--perturb`` names the sensors whose
readings move (``g``, ``a``, ``m``; the others draw the same signs and leave them unused, so the
columns of ``--perturb g``, ``a`` and ``m`` split the default one by sensor), ``--perturb-seed`` draws
other perturbations of the same recordings (``--seed`` also seeds the scenarios); ``--also-scale``
adds columns at other perturbation sizes with the same signs (how the change scales). ``--seeds K``
repeats the reading perturbation with K perturbation seeds (the first is ``--perturb-seed``) at the
count scale and every ``--also-scale`` and prints, per recording, the spread of the change over the
seeds (:func:`seed_spread`): its mean, standard deviation and range, how many seeds miss, the signs,
and the order ``p`` in which the RMS change over the seeds grows with the scale (``rms(c) ~ c^p``
between the largest and the smallest scale), and how many recordings meet the criterion at each
seed. A continuous filter's noise response has ``p`` about 1 (a random first-order response: signs
that follow the draw) or 2 (a systematic one: more noise, a little more averaging; one sign); a
decision that flips on the noise does not shrink with the perturbation (``p`` well below 1). Exit code 1 when a recording misses the criterion at the first
seed, 0 otherwise (the spread is information, not part of the pass/fail).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from drivers.chips import hmc5883l, mpu6050  # noqa: E402
from hmcs_daemon import metrics  # noqa: E402
from hmcs_daemon.fusion import ahf  # noqa: E402
from hmcs_daemon.fusion.base import create  # noqa: E402
from hmcs_daemon.simulator.scenarios import SCENARIOS, simulate  # noqa: E402
from hmcs_daemon.simulator.sensors import SensorConfig  # noqa: E402

#: the criterion, degrees of total-RMSE change
CRITERION_DEG = 0.01
#: largest timestamp perturbation, seconds
TIME_JITTER_S = 1e-12

#: the AHF with every extension off: the paper's filter as docs/ahf.md reads it
#: (ahf.PAPER_PARAMETERS at the default gain: the literal gain 1 chatters by a fixed-size step)
PAPER_MODE: dict[str, Any] = dict(ahf.PAPER_PARAMETERS, gain=ahf.AdaptiveHybridFilter._DEFAULTS["gain"])

_FLAG_NAMES = {v: k for k, v in vars(ahf).items()
               if k.isupper() and isinstance(v, int) and v > 0 and (v & (v - 1)) == 0
               and not k.startswith(("P_", "S_", "N_"))}


@dataclass
class Recording:
    """Sensor readings (N, 3) in rad/s, m/s^2, uT (``mag`` NaN rows: no fresh reading), the reference
    orientation ``q_ref`` (N, 4), the scored samples ``mask`` (N,), and one sensor count per sensor
    (``lsb``: rad/s, m/s^2, uT)."""

    name: str
    rate: float
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    q_ref: np.ndarray
    mask: np.ndarray
    lsb: tuple[float, float, float]


def counts_of(cfg: SensorConfig) -> tuple[float, float, float]:
    """One count of the gyroscope (rad/s), accelerometer (m/s^2) and magnetometer (uT) as ``cfg`` sets the chips."""
    return mpu6050.gyro_scale(cfg.fs_sel), mpu6050.accel_scale(cfg.afs_sel), hmc5883l.mag_scale(cfg.mag_gain)


def scenario_recordings(names: list[str], duration: float | None, seed: int) -> list[Recording]:
    """One recording per node of each simulated scenario (``scenario`` or ``scenario/node``)."""
    out = []
    for name in names:
        res = simulate(name, duration=duration, seed=seed)
        mask = res.after_convergence()
        for node, tr in res.nodes.items():
            label = name if len(res.nodes) == 1 else f"{name}/{node}"
            out.append(Recording(label, tr.rate, tr.gyr, tr.acc, tr.mag, tr.q, mask, counts_of(tr.config)))
    return out


def broad_recordings(broad_dir: Path, limit: int | None = None) -> list[Recording]:
    """The BROAD trials (Laidig et al. 2021, CC BY 4.0) in ``broad_dir``, with MPU6050/HMC5883L counts."""
    lsb = counts_of(SensorConfig())
    out = []
    for path in sorted(Path(broad_dir).glob("*.npz"))[:limit]:
        d = np.load(path)
        gyr, acc, mag = (np.ascontiguousarray(d[k], dtype=float) for k in ("imu_gyr", "imu_acc", "imu_mag"))
        out.append(Recording(path.stem, float(d["sampling_rate"]), gyr, acc, mag,
                             np.asarray(d["opt_quat"], dtype=float), np.asarray(d["movement"], dtype=bool).ravel(), lsb))
    return out


def grid_dt(n: int, rate: float, jitter: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """``dt`` (N,) from timestamps ``i / rate`` moved by up to ``jitter`` s (uniform); ``dt[0]`` NaN (nominal)."""
    t = np.arange(n) / rate
    if jitter:
        t = t + rng.uniform(-jitter, jitter, n)
    dt = np.full(n, np.nan)
    dt[1:] = np.diff(t)
    return dt


def one_count(x: np.ndarray, lsb: float, rng: np.random.Generator) -> np.ndarray:
    """``x`` with every component moved by one count ``lsb``, a random sign each (NaN stays NaN)."""
    return x + lsb * rng.choice(np.array([-1.0, 1.0]), size=x.shape)


Factory = Callable[[float], Any]


class VqfOnline:
    """VQF online (causal, its defaults) behind ``update_batch``, as the accuracy benchmark runs it.

    VQF takes a fixed sample time (``1 / rate``): ``dt`` is ignored."""

    def __init__(self, rate: float) -> None:
        from hmcs_daemon.simulator.accuracy import vqf_estimator

        est = vqf_estimator()
        if est.run is None:
            raise ValueError(f"--filter vqf: {est.missing}")
        self._run, self.rate = est.run, rate

    def update_batch(self, gyr, acc, mag, dt=None) -> np.ndarray:
        return np.asarray(self._run(gyr, acc, mag, self.rate), dtype=float)


def factory(filter_name: str, params: dict[str, Any]) -> Factory:
    """A function of the sample rate that creates the filter afresh (``"vqf"``: :class:`VqfOnline`)."""
    if filter_name == "vqf":
        if params:
            raise ValueError("--filter vqf takes no parameters")
        return VqfOnline
    return lambda rate: create(filter_name, sample_rate=rate, **params)


def _run(make: Factory, rec: Recording, gyr, acc, mag, dt, states: bool):
    """Quaternions (N, 4) and, with ``states`` and an AHF, the state after every sample (N, N_STATE)."""
    f = make(rec.rate)
    if states and isinstance(f, ahf.AdaptiveHybridFilter):
        gyr, acc, mag, dt = (np.ascontiguousarray(a, dtype=float) for a in (gyr, acc, mag, dt))
        q = np.empty((len(gyr), 4))
        s = np.empty((len(gyr), ahf.N_STATE))
        f._batchfn(f._pp, f._s, gyr, acc, mag, dt, q, s)  # the batch entry point update_batch uses
        return q, s
    return f.update_batch(gyr, acc, mag, dt), None


def total_rmse(q: np.ndarray, rec: Recording) -> float:
    return metrics.summarize(q, rec.q_ref, rec.mask).total_rmse


@dataclass
class Divergence:
    """Where a perturbed run first differs from the unperturbed one."""

    flags_index: int | None = None  # first sample whose flags differ
    flags_bits: list[str] = field(default_factory=list)  # the bits that differ there
    flags_count: int = 0  # samples whose flags differ
    bits: dict[str, tuple[int, int]] = field(default_factory=dict)  # bit -> (first index, samples) where it differs
    fields: list[tuple[str, int, float]] = field(default_factory=list)  # (field, first index, |diff| there)


def diverge(base: np.ndarray, pert: np.ndarray, tol: float) -> Divergence:
    """Compare two AHF state histories (N, N_STATE): first flag difference and first field jumps."""
    fb = _field(base, "flags").astype(np.int64)
    fp = _field(pert, "flags").astype(np.int64)
    out = Divergence()
    bad = np.flatnonzero(fb != fp)
    out.flags_count = int(bad.size)
    if bad.size:
        i = int(bad[0])
        x = int(fb[i] ^ fp[i])
        out.flags_index = i
        out.flags_bits = [f"{name}({'set' if fp[i] & bit else 'cleared'} when perturbed)"
                          for bit, name in sorted(_FLAG_NAMES.items()) if x & bit]
        xor = fb ^ fp
        for bit, name in sorted(_FLAG_NAMES.items()):
            hits = np.flatnonzero(xor & bit)
            if hits.size:
                out.bits[name] = (int(hits[0]), int(hits.size))
    for name, _ in ahf.STATE_FIELDS:
        if name == "flags":
            continue
        d = np.abs(_field(pert, name) - _field(base, name))
        if d.ndim > 1:
            d = d.max(axis=1)
        hit = np.flatnonzero(d > tol)
        if hit.size:
            out.fields.append((name, int(hit[0]), float(d[hit[0]])))
    out.fields.sort(key=lambda f: f[1])
    return out


def _field(S: np.ndarray, name: str) -> np.ndarray:
    return ahf._field(S, name)


@dataclass
class Result:
    name: str
    samples: int
    rmse: float
    d_time: float
    d_count: float
    time_div: Divergence | None = None
    count_div: Divergence | None = None

    @property
    def passed(self) -> bool:
        return abs(self.d_time) < CRITERION_DEG and abs(self.d_count) < CRITERION_DEG


#: the sensors ``check`` may perturb, in the order their signs are drawn
SENSORS = "gam"


def check(make: Factory, rec: Recording, seed: int = 0, diagnose: bool = False, tol: float = 1e-6,
          count_scale: float = 1.0, sensors: str = SENSORS) -> Result:
    """Run ``rec`` unperturbed, with jittered timestamps and with one-count readings (``count_scale``
    counts) of the sensors named in ``sensors`` (``g`` gyroscope, ``a`` accelerometer, ``m``
    magnetometer; every sensor's signs are drawn either way, so a subset moves its readings exactly
    as the full perturbation does); the RMSE changes."""
    bad = set(sensors) - set(SENSORS)
    if bad:
        raise ValueError(f"sensors must be letters of {SENSORS!r}, got {sensors!r}")
    n = len(rec.gyr)
    dt0 = grid_dt(n, rec.rate)
    rng = np.random.default_rng([seed, 17])
    dt1 = grid_dt(n, rec.rate, TIME_JITTER_S, rng)
    g_lsb, a_lsb, m_lsb = (count_scale * x * (k in sensors) for x, k in zip(rec.lsb, SENSORS))
    gyr1, acc1, mag1 = one_count(rec.gyr, g_lsb, rng), one_count(rec.acc, a_lsb, rng), one_count(rec.mag, m_lsb, rng)
    q0, s0 = _run(make, rec, rec.gyr, rec.acc, rec.mag, dt0, diagnose)
    qt, st = _run(make, rec, rec.gyr, rec.acc, rec.mag, dt1, diagnose)
    qc, sc = _run(make, rec, gyr1, acc1, mag1, dt0, diagnose)
    base = total_rmse(q0, rec)
    res = Result(rec.name, n, base, total_rmse(qt, rec) - base, total_rmse(qc, rec) - base)
    if diagnose and s0 is not None:
        res.time_div = diverge(s0, st, tol)
        res.count_div = diverge(s0, sc, tol)
    return res


def reading_changes(make: Factory, rec: Recording, scales, seed: int = 0, sensors: str = SENSORS,
                    base: float | None = None) -> list[float]:
    """The change of ``rec``'s total RMSE (deg) with the readings moved by each of ``scales`` counts, the
    same signs as :func:`check` draws for ``seed`` (so the value at a scale is ``check``'s ``d_count``
    there): a noise response shrinks with the scale (in proportion, or faster for a systematic one), a
    decision that flips on the noise does not. ``base``: the unperturbed run's total RMSE (deg), when
    it is known already (``check``'s ``rmse``); ``None``: it is run here."""
    n = len(rec.gyr)
    dt0 = grid_dt(n, rec.rate)
    if base is None:
        base = total_rmse(_run(make, rec, rec.gyr, rec.acc, rec.mag, dt0, False)[0], rec)
    out = []
    for scale in scales:
        rng = np.random.default_rng([seed, 17])
        grid_dt(n, rec.rate, TIME_JITTER_S, rng)  # the timestamp draws come first, as in check
        g_lsb, a_lsb, m_lsb = (scale * x * (k in sensors) for x, k in zip(rec.lsb, SENSORS))
        q = _run(make, rec, one_count(rec.gyr, g_lsb, rng), one_count(rec.acc, a_lsb, rng),
                 one_count(rec.mag, m_lsb, rng), dt0, False)[0]
        out.append(total_rmse(q, rec) - base)
    return out


@dataclass
class Spread:
    """The change of one recording's total RMSE (deg) over perturbation seeds, at several count scales."""

    name: str
    seeds: list[int]
    scales: list[float]
    changes: np.ndarray  # (len(scales), len(seeds)) deg

    def at(self, i: int = 0) -> np.ndarray:
        return self.changes[i]

    @property
    def rms(self) -> np.ndarray:
        """RMS change over the seeds at each scale (deg)."""
        return np.sqrt(np.mean(self.changes ** 2, axis=1))

    @property
    def order(self) -> float:
        """``p`` in ``rms(c) ~ c^p`` between the largest and the smallest scale (NaN with one scale, or
        when the smaller RMS is 0): about 1 for a random first-order noise response, 2 for a systematic
        second-order one, well below 1 for a switch."""
        if len(self.scales) < 2:
            return float("nan")
        i, j = int(np.argmax(self.scales)), int(np.argmin(self.scales))
        r = self.rms
        if r[j] <= 0 or r[i] <= 0 or self.scales[i] == self.scales[j]:
            return float("nan")
        return float(np.log(r[i] / r[j]) / np.log(self.scales[i] / self.scales[j]))

    def misses(self, i: int = 0) -> int:
        return int(np.sum(np.abs(self.changes[i]) >= CRITERION_DEG))

    def signs(self, i: int = 0) -> str:
        d = self.changes[i]
        return f"{int(np.sum(d > 0))}+/{int(np.sum(d < 0))}-"


def seed_spread(make: Factory, rec: Recording, seeds, scales, sensors: str = SENSORS,
                base: float | None = None, first=None) -> Spread:
    """The change of ``rec``'s total RMSE with the readings moved by each of ``scales`` counts, for each
    perturbation seed of ``seeds`` (the draws :func:`check` makes for that seed): :func:`reading_changes`
    per seed, the unperturbed run once. ``base``: that run's total RMSE (deg) when it is known already;
    ``first``: the changes of ``seeds[0]`` at ``scales`` when they are known already (``check``'s
    ``d_count`` and the ``--also-scale`` columns), not run again."""
    seeds, scales = [int(s) for s in seeds], [float(c) for c in scales]
    if base is None:
        base = total_rmse(_run(make, rec, rec.gyr, rec.acc, rec.mag, grid_dt(len(rec.gyr), rec.rate), False)[0], rec)
    rows = [] if first is None else [[float(d) for d in first]]
    if rows and len(rows[0]) != len(scales):
        raise ValueError(f"first must hold one change per scale ({len(scales)}), got {len(rows[0])}")
    rows += [reading_changes(make, rec, scales, s, sensors, base) for s in seeds[len(rows):]]
    ch = np.array(rows).T.reshape(len(scales), len(seeds))
    return Spread(rec.name, seeds, scales, ch)


#: the parts of a recording ``split_changes`` perturbs alone, by the default AHF's unperturbed rest weight
PARTS = ("all", "rest", "motion", "rest end")
#: "rest end": the last this many seconds of each rest (the rest bias's mean is made of them)
REST_END_S = 3.0


def rest_parts(rec: Recording) -> dict[str, np.ndarray]:
    """Sample masks (N,) of ``rec`` for :data:`PARTS`: the rest is where the default AHF's rest weight,
    unperturbed, is above 0 (whatever filter is checked: the same samples for every filter), the
    motion the rest of the samples, the rest end the last ``REST_END_S`` s of each rest."""
    n = len(rec.gyr)
    s = _run(factory("ahf", {}), rec, rec.gyr, rec.acc, rec.mag, grid_dt(n, rec.rate), True)[1]
    rest = _field(s, "rest_weight") > 0.0
    end = np.zeros(n, bool)
    for e in np.flatnonzero(rest & ~np.append(rest[1:], False)):
        end[max(0, e + 1 - int(round(REST_END_S * rec.rate))):e + 1] = True
    return {"all": np.ones(n, bool), "rest": rest, "motion": ~rest, "rest end": end & rest}


def split_changes(make: Factory, rec: Recording, seed: int = 0, count_scale: float = 1.0,
                  sensors: str = SENSORS, parts: dict[str, np.ndarray] | None = None) -> dict[str, float]:
    """The change of ``rec``'s total RMSE (deg) with the readings moved by ``count_scale`` counts (the
    draws of :func:`check` for ``seed``) only on the samples of each part (:func:`rest_parts`): where in
    the recording the response enters. For a noise response (linear) "rest" and "motion" add up to
    "all"."""
    parts = rest_parts(rec) if parts is None else parts
    n = len(rec.gyr)
    dt0 = grid_dt(n, rec.rate)
    base = total_rmse(_run(make, rec, rec.gyr, rec.acc, rec.mag, dt0, False)[0], rec)
    rng = np.random.default_rng([seed, 17])
    grid_dt(n, rec.rate, TIME_JITTER_S, rng)  # the timestamp draws come first, as in check
    raw = (rec.gyr, rec.acc, rec.mag)
    moved = [one_count(x, count_scale * lsb * (k in sensors), rng) - x for x, lsb, k in zip(raw, rec.lsb, SENSORS)]
    out = {}
    for name, m in parts.items():
        g, a, mg = (x + np.where(m[:, None], d, 0.0) for x, d in zip(raw, moved))
        out[name] = total_rmse(_run(make, rec, g, a, mg, dt0, False)[0], rec) - base
    return out


def _describe(div: Divergence | None, rate: float) -> str:
    if div is None:
        return ""
    parts = []
    if div.flags_index is not None:
        parts.append(f"flags differ first at sample {div.flags_index} (t={div.flags_index / rate:.2f} s): "
                     f"{', '.join(div.flags_bits)}; {div.flags_count} samples differ ("
                     + ", ".join(f"{b} {c} from {i}" for b, (i, c) in div.bits.items()) + ")")
    else:
        parts.append("flags never differ")
    if div.fields:
        parts.append("first fields: " + ", ".join(f"{n}@{i}" for n, i, _ in div.fields[:6]))
    return "; ".join(parts)


def _value(text: str):
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return float(text)
    except ValueError:
        return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared",
                    help="folder holding datasets/broad (default ../shared)")
    ap.add_argument("--scenario", action="append", default=None, metavar="NAME",
                    help=f"scenario to check, repeatable (default: every benchmark scenario: "
                         f"{', '.join(s for s in SCENARIOS if SCENARIOS[s].benchmark)})")
    ap.add_argument("--no-scenarios", action="store_true", help="skip the simulated scenarios")
    ap.add_argument("--no-broad", action="store_true", help="skip the BROAD trials")
    ap.add_argument("--broad-limit", type=int, default=None, help="at most this many BROAD trials")
    ap.add_argument("--filter", default="ahf", help="filter name (default ahf)")
    ap.add_argument("--mode", choices=("default", "paper"), default="default",
                    help="AHF parameters: its defaults, or every extension off (paper)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="filter parameter, repeatable")
    ap.add_argument("--duration", type=float, default=None, help="scenario length, s (default: each scenario's own)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scenarios and of the perturbations")
    ap.add_argument("--perturb-seed", type=int, default=None,
                    help="seed of the perturbations alone (default: --seed): other draws, same recordings")
    ap.add_argument("--perturb", default=SENSORS, metavar="SENSORS",
                    help="whose readings move by a count: letters of g (gyroscope), a (accelerometer), "
                         "m (magnetometer); default gam")
    ap.add_argument("--count-scale", type=float, default=1.0,
                    help="perturb readings by this many counts (default 1; a continuous filter's change "
                         "shrinks in proportion, a hard switch's does not)")
    ap.add_argument("--also-scale", type=float, action="append", default=[], metavar="C",
                    help="also print the change with the readings moved by C counts (same signs), repeatable: "
                         "how the change scales with the perturbation (not part of the pass/fail)")
    ap.add_argument("--seeds", type=int, default=1, metavar="K",
                    help="also run K perturbation seeds (from --perturb-seed) at the count scale and every "
                         "--also-scale and print the spread of the change over them (default 1: no spread table)")
    ap.add_argument("--split", action="store_true",
                    help="also print, per recording, the RMS change over the --seeds when the readings move only at "
                         "rest, only in motion, or only in the last 3 s of each rest (the default AHF's rest weight)")
    ap.add_argument("--diagnose", action="store_true", help="AHF: where the perturbed runs first differ")
    ap.add_argument("--tol", type=float, default=1e-6, help="state difference that counts as diverged (--diagnose)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    args = ap.parse_args(argv)

    params: dict[str, Any] = dict(PAPER_MODE) if args.mode == "paper" else {}
    for item in args.param:
        k, sep, v = item.partition("=")
        if not sep:
            ap.error(f"--param expects NAME=VALUE, got {item!r}")
        params[k.strip()] = _value(v)
    if args.mode == "paper" and args.filter != "ahf":
        ap.error("--mode paper is for --filter ahf")
    if args.seeds < 1:
        ap.error(f"--seeds must be at least 1, got {args.seeds}")
    if not args.perturb or set(args.perturb) - set(SENSORS):
        ap.error(f"--perturb takes letters of {SENSORS!r}, got {args.perturb!r}")
    try:
        make = factory(args.filter, params)
        make(100.0)  # a bad parameter fails here, before any work
    except ValueError as err:
        ap.error(str(err))
    pseed = args.seed if args.perturb_seed is None else args.perturb_seed

    recs: list[Recording] = []
    if not args.no_scenarios:
        names = args.scenario or [s for s in SCENARIOS if SCENARIOS[s].benchmark]
        recs += scenario_recordings(names, args.duration, args.seed)
    broad = args.shared / "datasets" / "broad"
    if not args.no_broad:
        if broad.is_dir():
            recs += broad_recordings(broad, args.broad_limit)
        else:
            print(f"(no BROAD trials: {broad} not found)", file=sys.stderr)
    if not recs:
        print("check_continuity: nothing to check", file=sys.stderr)
        return 2

    label = args.filter + (" (paper mode)" if args.mode == "paper" else "") + (
        " " + " ".join(args.param) if args.param else "")
    if args.perturb != SENSORS or args.perturb_seed is not None:
        label += f" (readings perturbed: {args.perturb}, perturbation seed {pseed})"
    print(f"## Continuity of {label}: change of total RMSE, deg (criterion < {CRITERION_DEG})\n")
    extra = "".join(f" +-{c:g} count |" for c in args.also_scale)
    print(f"| recording | samples | total RMSE | t +-1e-12 s | readings +-{args.count_scale:g} count |{extra} pass |")
    print("|---|---:|---:|---:|---:|" + "---:|" * len(args.also_scale) + "---|")
    results = []
    for rec in recs:
        r = check(make, rec, pseed, args.diagnose, args.tol, args.count_scale, args.perturb)
        more = reading_changes(make, rec, args.also_scale, pseed, args.perturb, r.rmse) if args.also_scale else []
        results.append((rec, r, more))
        print(f"| {r.name} | {r.samples} | {r.rmse:.4f} | {r.d_time:+.4f} | {r.d_count:+.4f} |"
              + "".join(f" {d:+.4f} |" for d in more) + f" {'yes' if r.passed else 'NO'} |", flush=True)
    failed = [r for _, r, _ in results if not r.passed]
    print(f"\n{len(results) - len(failed)} of {len(results)} recordings meet the criterion")
    spreads: list[Spread] = []
    if args.seeds > 1:
        seeds = list(range(pseed, pseed + args.seeds))
        scales = [args.count_scale] + list(args.also_scale)
        print(f"\n## Spread over perturbation seeds {seeds[0]}-{seeds[-1]}: change of total RMSE, deg\n")
        more = "".join(f" rms at {c:g} |" for c in scales[1:])
        order = " order p |" if len(scales) > 1 else ""
        print(f"| recording | +-{args.count_scale:g} count: mean | sd | min .. max | misses | signs |{more}{order}")
        print("|---|---:|---:|---:|---:|---:|" + "---:|" * (len(scales) - 1) + "---:|" * (len(scales) > 1))
        for rec, r, more in results:  # the first seed's changes are the table's above
            sp = seed_spread(make, rec, seeds, scales, args.perturb, r.rmse, [r.d_count] + more)
            spreads.append(sp)
            d = sp.at(0)
            print(f"| {sp.name} | {d.mean():+.4f} | {d.std():.4f} | {d.min():+.4f} .. {d.max():+.4f} |"
                  f" {sp.misses()}/{len(seeds)} | {sp.signs()} |" + "".join(f" {r:.4f} |" for r in sp.rms[1:])
                  + (f" {sp.order:.2f} |" if order else ""), flush=True)
        runs = sum(sp.misses() for sp in spreads)
        allmiss = sum(sp.misses() == len(seeds) for sp in spreads)
        print(f"\nover {len(seeds)} seeds: {runs} of {len(seeds) * len(spreads)} runs miss at "
              f"+-{args.count_scale:g} count; {sum(sp.misses() == 0 for sp in spreads)} recordings never miss, "
              f"{allmiss} always; mean |change| {np.mean([np.abs(sp.at(0)).mean() for sp in spreads]):.4f}")
        per_seed = np.sum([np.abs(sp.at(0)) < CRITERION_DEG for sp in spreads], axis=0)
        print("recordings meeting the criterion per seed: "
              + ", ".join(f"seed {s} {int(k)} of {len(spreads)}" for s, k in zip(seeds, per_seed)))
    splits: list[dict[str, float]] = []
    if args.split:
        seeds = list(range(pseed, pseed + args.seeds))
        print(f"\n## Where the response enters: RMS over perturbation seeds {seeds[0]}-{seeds[-1]} of the change "
              f"with the readings moved by {args.count_scale:g} count only on these samples, deg\n")
        print("| recording | rest share | " + " | ".join(PARTS) + " |")
        print("|---|---:|" + "---:|" * len(PARTS))
        for rec, _, _ in results:
            parts = rest_parts(rec)
            ch = [split_changes(make, rec, s, args.count_scale, args.perturb, parts) for s in seeds]
            rms = {k: float(np.sqrt(np.mean([c[k] ** 2 for c in ch]))) for k in PARTS}
            splits.append(rms)
            print(f"| {rec.name} | {parts['rest'].mean():.2f} | " + " | ".join(f"{rms[k]:.4f}" for k in PARTS) + " |",
                  flush=True)
    if args.diagnose:
        print("\n## Where the perturbed runs first differ (sample index from 0)\n")
        for rec, r, _ in results:
            if r.time_div is None:
                continue
            print(f"- {r.name}: time jitter: {_describe(r.time_div, rec.rate)}")
            print(f"  {' ' * len(r.name)}  one count:   {_describe(r.count_div, rec.rate)}")
    if args.json is not None:
        rows = []
        for rec, r, more in results:
            row = {"recording": r.name, "samples": r.samples, "rmse": r.rmse, "d_time": r.d_time,
                   "d_count": r.d_count, "passed": r.passed}
            if more:
                row["d_count_at"] = {f"{c:g}": d for c, d in zip(args.also_scale, more)}
            for key, div in (("time", r.time_div), ("count", r.count_div)):
                if div is not None:
                    row[f"{key}_divergence"] = {"flags_index": div.flags_index, "flags_bits": div.flags_bits,
                                                "flags_count": div.flags_count, "bits": div.bits,
                                                "fields": div.fields}
            rows.append(row)
        for row, sp in zip(rows, splits):
            row["split_rms"] = sp
        for row, sp in zip(rows, spreads):
            row["seed_spread"] = {"seeds": sp.seeds, "scales": sp.scales, "changes": sp.changes.tolist(),
                                  "order": sp.order}
        args.json.write_text(json.dumps({"filter": label, "results": rows}, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
