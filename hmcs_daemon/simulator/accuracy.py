"""The accuracy benchmark: every filter on every simulated scenario and on the BROAD trials.

Used by ``tools/bench_accuracy.py`` and ``hmcs bench accuracy``. Rows:

- the project's filters from the registry (``ahf``, ``gda``, ``hf``, ``ekf``) with their default
  parameters, and the AHF as the paper has it (every extension off, ``AHF-paper``); a filter that
  cannot be imported gets a row saying so;
- the optional peers when installed (bench extras): VQF 9D (``vqf.VQF``, online, defaults) and
  x-io Fusion (``imufusion``) with acceleration and magnetic rejection at 10 deg, a 5 s rejection
  timeout and its at-rest gyroscope bias estimator (the settings of x-io's own examples; a bare
  ``AhrsSettings()`` has rejection off). Units and frames are converted for each (Fusion wants deg/s
  and g and its ``convention`` property set to ENU after construction), and each peer is checked on
  the ``static`` scenario, where a correct one has an error well under a degree.

Scenario errors count after each scenario's convergence window (10 s), on the report seeds (by default
100-102), which are distinct from the seeds the leave-one-out tuner (:mod:`.tuning`) and the filter's
own defaults were chosen on (0-4). BROAD is scored with the
dataset's own metric (its README): run from the first sample, RMSE over the ``movement`` samples,
NaN reference rows skipped; trials are at their native 285.7 Hz.

This module imports the bench extras (vqf, imufusion, matplotlib) lazily; it is not used at run time.
"""

from __future__ import annotations

import functools
import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from hmcs_daemon import metrics
from hmcs_daemon.simulator import tuning
from hmcs_daemon.simulator.scenarios import SCENARIOS, simulate

log = logging.getLogger(__name__)

HMCS_FILTERS = ("ahf", "gda", "hf", "ekf")

#: seeds the tables report on, and seeds tuning may use: disjoint, so reported errors are held out
REPORT_SEED, REPORT_SEEDS = 100, 3
TUNING_SEEDS = (0, 1)

#: the paper's AHF while ``ahf.PAPER_PARAMETERS`` does not exist: every extension of docs/ahf.md off
PROVISIONAL_PAPER_PARAMETERS = dict(
    gain=1.0, limit_step=False, decouple_heading=False, correct_predicted=False, acc_tau=0.0, acc_raw_angle=0.0,
    gyr_average=False, bias_mode="paper", reject=False, lambda_smoothing=0.9, reinit_angle=180.0,
    recovery_time=1e9,
)


def paper_parameters() -> tuple[dict, str]:
    """The AHF parameters that turn every extension off, and where they come from."""
    from hmcs_daemon.fusion import ahf

    p = getattr(ahf, "PAPER_PARAMETERS", None)
    if p:
        return dict(p), "ahf.PAPER_PARAMETERS"
    out = dict(PROVISIONAL_PAPER_PARAMETERS)
    from hmcs_daemon.fusion.base import create

    if "continuous" in create("ahf").params:  # the filter's smooth-weights mode is an extension too
        out["continuous"] = False
    return out, "provisional"

#: the paper's Table 1 (degrees): filter -> column -> (max roll, pitch, head), (mean roll, pitch, head)
PAPER_TABLE1 = {
    "HF": {"Static/Nonmagnetic": ((1.23, 1.96, 3.13), (0.75, 0.89, 1.43)),
           "Static/Magnetic": ((1.48, 3.12, 5.61), (1.52, 1.47, 3.53)),
           "Dynamic": ((15.63, 22.95, 19.05), (13.91, 18.87, 15.11))},
    "EKF": {"Static/Nonmagnetic": ((0.56, 0.42, 0.84), (0.20, 0.25, 0.56)),
            "Static/Magnetic": ((0.63, 0.45, 1.51), (0.31, 0.27, 1.07)),
            "Dynamic": ((2.26, 4.94, 2.15), (1.86, 3.54, 0.91))},
    "GDA": {"Static/Nonmagnetic": ((7.72, 7.91, 8.68), (4.52, 5.50, 6.11)),
            "Static/Magnetic": ((8.15, 7.48, 10.22), (6.43, 6.76, 7.81)),
            "Dynamic": ((10.21, 9.92, 15.92), (7.78, 8.57, 10.43))},
    "AHF": {"Static/Nonmagnetic": ((0.41, 0.52, 0.91), (0.23, 0.26, 0.48)),
            "Static/Magnetic": ((0.58, 0.62, 1.04), (0.27, 0.29, 0.94)),
            "Dynamic": ((0.92, 0.82, 0.98), (0.65, 0.69, 0.85))},
}
PAPER_COLUMNS = ("Static/Nonmagnetic", "Static/Magnetic", "Dynamic")

#: BROAD README: VQF 2.1.2 (9D, defaults) total-error RMSE per development trial, degrees
BROAD_VQF_PUBLISHED = {
    "01_undisturbed_slow_rotation_A": 1.99, "06_undisturbed_fast_rotation_A": 4.03,
    "10_undisturbed_slow_translation_A": 1.80, "15_undisturbed_fast_translation_A": 2.31,
    "24_disturbed_tapping_A": 1.55, "26_disturbed_phone_vibration_A": 1.75,
    "28_disturbed_stationary_magnet_A": 4.04, "32_disturbed_attached_magnet_1cm": 7.67,
}

RunFn = Callable[[np.ndarray, np.ndarray, np.ndarray, float], np.ndarray]


@dataclass
class Estimator:
    """One row of the tables: ``run(gyr, acc, mag, rate) -> q (N, 4)`` or ``missing`` saying why not.

    Inputs are (N, 3) rad/s, m/s^2 and uT (NaN rows = no magnetometer sample), body frame; the output
    is body to ENU, ``[w, x, y, z]``.
    """

    name: str
    run: RunFn | None
    kind: str = "hmcs"  # or "peer"
    missing: str = ""
    note: str = ""
    #: ``run`` takes ``limits=`` (the node's full scales, :attr:`tuning.Recording.limits`)
    takes_limits: bool = False


def parse_params(items: list[str]) -> dict:
    """``["gain=0.01", "reject=false"]`` to ``{"gain": 0.01, "reject": False}`` (numbers, booleans, strings)."""
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"expected KEY=VALUE, got {item!r}")
        raw = raw.strip()
        low = raw.lower()
        if low in ("true", "false"):
            val: object = low == "true"
        else:
            try:
                val = int(raw)
            except ValueError:
                try:
                    val = float(raw)
                except ValueError:
                    val = raw
        out[key.strip()] = val
    return out


def hmcs_estimator(name: str, params: dict | None = None, label: str | None = None) -> Estimator:
    """A registry filter with ``params`` (default: none, i.e. its documented defaults)."""
    from hmcs_daemon.fusion.base import filter_class

    params = dict(params or {})
    try:
        cls = filter_class(name)
    except (ImportError, AttributeError) as err:
        return Estimator(label or name.upper(), None, missing=f"not available ({err})")
    try:
        cls(sample_rate=100.0, **params)  # a bad parameter fails here, before any run
    except ValueError:
        if params:
            raise
        return Estimator(label or name.upper(), None, missing="cannot be created with its defaults")
    except Exception as err:  # a broken build of a filter is a row saying so, not the end of the run
        return Estimator(label or name.upper(), None, missing=f"cannot be created ({type(err).__name__}: {err})")

    accepted = _parameter_names(cls)

    def run(gyr, acc, mag, rate, limits=None):
        # the node's full scales, as the daemon passes them (config.node_filter_params)
        kw = {k: v for k, v in (limits or {}).items() if k in accepted and k not in params}
        return cls(sample_rate=rate, **kw, **params).update_batch(gyr, acc, mag)

    return Estimator(label or name.upper(), run, takes_limits=True,
                     note=", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items()))


def _parameter_names(cls) -> set[str]:
    """The keyword parameters a filter class takes (its signature, or its ``params`` for ``**params``)."""
    import inspect

    sig = inspect.signature(cls).parameters.values()
    names = {p.name for p in sig if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    if any(p.kind is p.VAR_KEYWORD for p in sig):
        names |= set(getattr(cls(sample_rate=100.0), "params", {}))
    return names


def _mag_zeros(mag: np.ndarray) -> np.ndarray:
    """NaN rows to zeros: VQF skips a zero magnetometer sample."""
    return np.ascontiguousarray(np.where(np.isnan(mag), 0.0, mag))


def vqf_estimator() -> Estimator:
    try:
        from vqf import VQF
    except ImportError as err:
        return Estimator("VQF", None, kind="peer", missing=f"vqf not installed ({err})")
    # VQF.updateBatch runs the online (causal) filter over the arrays; offlineVQF would look ahead

    def run(gyr, acc, mag, rate):
        v = VQF(1.0 / rate)
        out = v.updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc), _mag_zeros(mag))
        return out["quat9D"]

    return Estimator("VQF", run, kind="peer", note="vqf.VQF 9D online (causal), defaults")


def fusion_estimator() -> Estimator:
    try:
        import imufusion
    except ImportError as err:
        return Estimator("Fusion", None, kind="peer", missing=f"imufusion not installed ({err})")

    def run(gyr, acc, mag, rate, limits=None):
        settings = imufusion.AhrsSettings()
        settings.convention = imufusion.CONVENTION_ENU  # the constructor argument is ignored (1.3.3)
        settings.gain = 0.5
        # the node's configured range (deg/s): Fusion's overrange recovery needs it
        settings.gyroscope_range = float(np.degrees((limits or {}).get("gyr_range", np.radians(2000.0))))
        settings.acceleration_rejection = 10.0
        settings.magnetic_rejection = 10.0
        settings.rejection_timeout = int(5 * rate)  # samples
        settings.sample_rate = rate  # the sample period comes from here (update takes no dt in 1.3.3)
        ahrs = imufusion.Ahrs()
        ahrs.set_settings(settings)
        bias = imufusion.Bias()
        bs = imufusion.BiasSettings()
        bs.sample_rate = rate
        bias.set_settings(bs)
        g_dps = np.degrees(gyr)
        a_g = acc / 9.80665
        n = gyr.shape[0]
        out = np.empty((n, 4))
        have_mag = ~np.any(np.isnan(mag), axis=1)
        last = None
        for i in range(n):
            g = bias.update(g_dps[i])
            if have_mag[i]:
                last = mag[i]
            if last is None:
                ahrs.update_no_magnetometer(g, a_g[i])
            else:
                # the held reading, as a 100 Hz reader of the 75 Hz HMC5883L sees it: Fusion's
                # update_no_magnetometer zeroes the heading while initialising, which would undo it
                ahrs.update(g, a_g[i], last)
            out[i] = ahrs.get_quaternion()
        return out

    return Estimator("Fusion", run, kind="peer", takes_limits=True,
                     note="imufusion, gain 0.5, rejection 10/10 deg, timeout 5 s, Bias at rest, held magnetometer, "
                          "gyroscope range of the node")


def paper_ahf_estimator() -> Estimator:
    """The AHF with every extension off: the paper's filter as docs/ahf.md reads it."""
    params, source = paper_parameters()
    est = hmcs_estimator("ahf", params, label="AHF-paper")
    est.note = f"every extension off ({source}: {est.note})" if est.run is not None else est.note
    return est


def all_estimators(filters: tuple[str, ...] = HMCS_FILTERS, peers: bool = True, paper: bool = True) -> list[Estimator]:
    """The rows: each of ``filters`` with defaults (``AHF-paper`` right after ``ahf`` when ``paper``),
    then VQF and Fusion when ``peers``."""
    est = []
    for n in filters:
        est.append(hmcs_estimator(n))
        if n == "ahf" and paper:
            est.append(paper_ahf_estimator())
    if peers:
        est += [vqf_estimator(), fusion_estimator()]
    return est


# ---- running ------------------------------------------------------------------------------------

@dataclass
class Run:
    """One estimator on one data set (a scenario node or a BROAD trial)."""

    estimator: str
    dataset: str
    summary: metrics.ErrorSummary | None
    seconds: float = 0.0
    error: str = ""
    t: np.ndarray | None = None
    total: np.ndarray | None = None  # deg, per sample
    heading: np.ndarray | None = None
    inclination: np.ndarray | None = None


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def evaluate(est: Estimator, dataset: str, gyr, acc, mag, rate, q_ref, mask, t=None, keep_series=True,
             limits=None) -> Run:
    """Run ``est`` on one data set and score it against ``q_ref`` over ``mask``; ``limits``: the
    node's full scales (:attr:`tuning.Recording.limits`), for estimators that take them."""
    if est.run is None:
        return Run(est.name, dataset, None, error=est.missing)
    t0 = time.perf_counter()
    try:
        if limits is not None and est.takes_limits:
            q = np.asarray(est.run(gyr, acc, mag, rate, limits=limits), dtype=float)
        else:
            q = np.asarray(est.run(gyr, acc, mag, rate), dtype=float)
    except Exception as err:  # a failing filter is a row of the table, not the end of the benchmark
        log.exception("%s failed on %s", est.name, dataset)
        return Run(est.name, dataset, None, time.perf_counter() - t0, error=f"failed: {type(err).__name__}: {err}")
    secs = time.perf_counter() - t0
    summ = metrics.summarize(q, q_ref, mask)
    run = Run(est.name, dataset, summ, secs)
    if keep_series:
        run.t = t
        run.total = np.degrees(metrics.total_error(q, q_ref))
        run.heading = np.degrees(np.abs(metrics.heading_error(q, q_ref)))
        run.inclination = np.degrees(metrics.inclination_error(q, q_ref))
    return run


@dataclass
class DataSet:
    """One row of the tables: a scenario node (one recording per seed) or a BROAD trial (one).

    ``group`` is its leave-one-out fold: the scenario's family, or the trial itself.
    """

    name: str
    group: str
    recordings: list[tuning.Recording]
    seeds: list[int] = field(default_factory=list)
    t: np.ndarray | None = None  # the first recording's sample times (pictures)


def scenario_datasets(scenarios: list[str], seeds: list[int], duration: float | None = None,
                      progress: bool = True, node_ranges: bool = False) -> list[DataSet]:
    """Simulate every scenario with every seed; one :class:`DataSet` per scenario node, named
    ``scenario`` or ``scenario/node`` for multi-node scenarios, errors counted after convergence.

    :param node_ranges: give each recording its node's full scales (:func:`node_limits`), which the
        filters then get as the daemon passes them; False (default) runs them as ``hmcs fuse`` does,
        with their default limits.
    """
    if not seeds:
        raise ValueError("need at least one seed")
    out: dict[str, DataSet] = {}
    for name in scenarios:
        for seed in seeds:
            res = simulate(name, duration=duration, seed=seed)
            mask = res.after_convergence()
            for node, tr in res.nodes.items():
                ds = name if len(res.nodes) == 1 else f"{name}/{node}"
                if ds not in out:
                    out[ds] = DataSet(ds, SCENARIOS[name].group, [], [], tr.t)
                out[ds].recordings.append(tuning.Recording(tr.gyr, tr.acc, tr.mag, tr.rate, tr.q, mask,
                                                           node_limits(tr.config) if node_ranges else None))
                out[ds].seeds.append(seed)
        if progress:
            _progress(f"  simulated {name} (seeds {seeds[0]}-{seeds[-1]})" if len(seeds) > 1
                      else f"  simulated {name} (seed {seeds[0]})")
    return list(out.values())


def node_limits(sensor) -> dict[str, float]:
    """The saturation limits (SI) of a simulated node's configured ranges, as the daemon derives them."""
    from hmcs_daemon.config import Ranges, range_limits

    return range_limits(Ranges(gyro_dps=sensor.gyro_range_dps, accel_g=sensor.accel_range_g, mag_gain=sensor.mag_gain))


def broad_datasets(broad_dir: Path, limit: int | None = None) -> list[DataSet]:
    """The BROAD trials in ``broad_dir`` (the dataset's metric: the ``movement`` samples count)."""
    out = []
    for path in broad_trials(broad_dir)[:limit]:
        d = np.load(path)
        rate = float(d["sampling_rate"])
        gyr, acc, mag = (np.ascontiguousarray(d[k], dtype=float) for k in ("imu_gyr", "imu_acc", "imu_mag"))
        rec = tuning.Recording(gyr, acc, mag, rate, np.asarray(d["opt_quat"], dtype=float),
                               np.asarray(d["movement"], dtype=bool).ravel())
        out.append(DataSet(path.stem, f"BROAD {path.stem[:2]}", [rec], [], np.arange(gyr.shape[0]) / rate))
    return out


#: the rows measured on the foreign conditions (:func:`foreign_datasets`): the issue's comparison
FOREIGN_ROWS = ("AHF", "AHF-paper", "GDA", "VQF", "Fusion")


def foreign_datasets(seeds: list[int], progress: bool = True) -> list[DataSet]:
    """The conditions nobody tuned for (:mod:`.foreign`), one :class:`DataSet` per row and node: the
    independent arm-swing generator's rows (``foreign_arm_*``) and the project's scenarios under
    other noise, fields and gyroscope sensitivities (``arm_swing_*/node``, ``fast_spin_*``), errors
    counted from 10 s. Never used for tuning."""
    from hmcs_daemon.simulator import foreign

    out: dict[str, DataSet] = {}
    for name, cfg in foreign.FOREIGN_ARM.items():
        for seed in seeds:
            r = foreign.simulate_arm(cfg, seed)
            ds = out.setdefault(name, DataSet(name, "foreign", [], [], r.t))
            ds.recordings.append(tuning.Recording(r.gyr, r.acc, r.mag, r.rate, r.q, r.t >= foreign.SCORED_FROM_S))
            ds.seeds.append(seed)
    for name, (scenario, kw) in foreign.scenario_conditions().items():
        for seed in seeds:
            res = simulate(scenario, seed=seed, **kw)
            mask = res.t >= foreign.SCORED_FROM_S
            for node, tr in res.nodes.items():
                row = name if len(res.nodes) == 1 else f"{name}/{node}"
                ds = out.setdefault(row, DataSet(row, "foreign", [], [], tr.t))
                ds.recordings.append(tuning.Recording(tr.gyr, tr.acc, tr.mag, tr.rate, tr.q, mask))
                ds.seeds.append(seed)
    if progress:
        _progress(f"  simulated {len(out)} foreign-condition data sets (seeds {seeds[0]}-{seeds[-1]})")
    return list(out.values())


def evaluate_datasets(estimators: list[Estimator], datasets: list[DataSet], label: str = "") -> list[Run]:
    """Every estimator on every data set: one :class:`Run` per pair, seeds merged (:func:`merge_runs`)."""
    out = []
    for ds in datasets:
        for est in estimators:
            per_seed = []
            for k, rec in enumerate(ds.recordings):
                r = evaluate(est, ds.name, rec.gyr, rec.acc, rec.mag, rec.rate, rec.q_ref, rec.mask, t=ds.t,
                             keep_series=k == 0, limits=rec.limits)
                per_seed.append([r])
            run = per_seed[0][0] if len(per_seed) == 1 else merge_runs(per_seed)[0]
            out.append(run)
            _progress(f"  {label}{ds.name:<34} {est.name:<9} "
                      + (f"total RMSE {run.summary.total_rmse:7.2f} deg ({run.seconds:.1f} s)"
                         if run.summary else run.error))
    return out


def run_scenarios(estimators: list[Estimator], scenarios: list[str], seed: int = 0,
                  duration: float | None = None, seeds: int = 1) -> list[Run]:
    """Every estimator on every node of every scenario; datasets are named ``scenario`` or
    ``scenario/node`` for multi-node scenarios.

    With ``seeds`` > 1 each scenario runs with seeds ``seed .. seed + seeds - 1`` and each row is
    their aggregate (:func:`merge_runs`); the error series kept for the pictures are the first seed's.
    """
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    return evaluate_datasets(estimators, scenario_datasets(scenarios, list(range(seed, seed + seeds)), duration,
                                                           progress=False))


def merge_runs(per_seed: list[list[Run]]) -> list[Run]:
    """One row per (estimator, data set) from several seeds: means averaged, maxima the largest,
    RMSEs pooled (root of the mean square over all seeds' samples); a failure in any seed fails the row."""
    out = []
    for rows in zip(*per_seed):
        first = rows[0]
        bad = next((r for r in rows if r.summary is None), None)
        if bad is not None:
            out.append(Run(first.estimator, first.dataset, None, error=bad.error, t=first.t))
            continue
        ss = [r.summary for r in rows]
        w = np.array([s.samples for s in ss], dtype=float)
        mean = functools.partial(_sample_weighted_mean, ss, w)
        pooled = functools.partial(_sample_weighted_rms, ss, w)
        summ = metrics.ErrorSummary(
            roll_mean=mean("roll_mean"), roll_max=max(s.roll_max for s in ss),
            pitch_mean=mean("pitch_mean"), pitch_max=max(s.pitch_max for s in ss),
            heading_mean=mean("heading_mean"), heading_max=max(s.heading_max for s in ss),
            inclination_rmse=pooled("inclination_rmse"), heading_rmse=pooled("heading_rmse"),
            total_rmse=pooled("total_rmse"), samples=int(w.sum()))
        out.append(Run(first.estimator, first.dataset, summ, sum(r.seconds for r in rows), t=first.t,
                       total=first.total, heading=first.heading, inclination=first.inclination))
    return out


def _sample_weighted_mean(summaries: list, weights: np.ndarray, field: str) -> float:
    """The mean of one error field over seeds, each seed weighted by its samples."""
    return float(np.average([getattr(s, field) for s in summaries], weights=weights))


def _sample_weighted_rms(summaries: list, weights: np.ndarray, field: str) -> float:
    """An RMS error field pooled over seeds: the root of the sample-weighted mean square."""
    return float(np.sqrt(np.average([getattr(s, field) ** 2 for s in summaries], weights=weights)))


def broad_trials(broad_dir: Path) -> list[Path]:
    return sorted(Path(broad_dir).glob("*.npz"))


def run_broad(estimators: list[Estimator], broad_dir: Path, limit: int | None = None) -> list[Run]:
    """Every estimator on the BROAD trials in ``broad_dir`` (the dataset's metric)."""
    return evaluate_datasets(estimators, broad_datasets(broad_dir, limit))


def run_leave_one_out(scenarios: list[str], report_sets: list[DataSet], broad_sets: list[DataSet],
                      tuning_seeds: tuple[int, ...] = TUNING_SEEDS, duration: float | None = None,
                      max_sweeps: int = 2, node_ranges: bool = False) -> tuning.LooResult:
    """Leave-one-out over every scenario family and BROAD trial: tune on ``tuning_seeds`` (and the
    trials), score each fold on ``report_sets`` (held-out seeds) or on its trial."""
    grid, source = tuning.free_parameters()
    defaults = tuning.ahf_defaults(grid)
    report_seeds = {s for d in report_sets for s in d.seeds}
    if report_seeds & set(tuning_seeds):
        raise ValueError(f"tuning seeds {sorted(set(tuning_seeds) & report_seeds)} are also report seeds")
    _progress(f"leave-one-out: simulating the tuning seeds {', '.join(map(str, tuning_seeds))} ...")
    tune_sets = scenario_datasets(scenarios, list(tuning_seeds), duration, node_ranges=node_ranges) + broad_sets
    items = [tuning.Item(d.name, d.group) for d in tune_sets]
    tune = tuning.Objective({d.name: d.recordings for d in tune_sets})
    report = tuning.Objective({d.name: d.recordings for d in report_sets + broad_sets})
    return tuning.leave_one_out(tune, report, items, grid, defaults, source, max_sweeps)


def check_peers(estimators: list[Estimator], seed: int = 0) -> dict[str, float]:
    """Total-error RMSE (deg) of each peer on the static scenario: a sanity check of units and frames."""
    res = simulate("static", seed=seed)
    tr = res.nodes["node"]
    out = {}
    for est in estimators:
        if est.kind == "peer" and est.run is not None:
            r = evaluate(est, "static", tr.gyr, tr.acc, tr.mag, tr.rate, tr.q, res.after_convergence(),
                         keep_series=False)
            out[est.name] = r.summary.total_rmse if r.summary else float("nan")
    return out


# ---- tables -------------------------------------------------------------------------------------

def _f(x: float | None, nd: int = 2) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def _index(runs: list[Run]) -> dict[tuple[str, str], Run]:
    return {(r.estimator, r.dataset): r for r in runs}


def table1_markdown(runs: list[Run], estimators: list[Estimator]) -> str:
    """The paper's Table 1 layout, measured: max and mean absolute Euler errors per column."""
    idx = _index(runs)
    col_ds = {SCENARIOS[s].paper_column: s for s in SCENARIOS if SCENARIOS[s].paper_column}
    cols = [c for c in PAPER_COLUMNS if c in col_ds]
    head = "| Method | Errors (deg) | " + " | ".join(f"{c} roll | pitch | head" for c in cols) + " |"
    sep = "|---|---|" + "---|---|---|" * len(cols)
    lines = [head, sep]
    for est in estimators:
        for stat in ("max", "mean"):
            cells = []
            for c in cols:
                r = idx.get((est.name, col_ds[c]))
                s = r.summary if r else None
                if s is None:
                    cells += ["n/a"] * 3
                else:
                    vals = ((s.roll_max, s.pitch_max, s.heading_max) if stat == "max"
                            else (s.roll_mean, s.pitch_mean, s.heading_mean))
                    cells += [_f(v) for v in vals]
            label = est.name if stat == "max" else ""
            lines.append(f"| {label} | {stat} | " + " | ".join(cells) + " |")
    for name, row in PAPER_TABLE1.items():
        for k, stat in enumerate(("max", "mean")):
            cells = [_f(v) for c in cols for v in row[c][k]]
            lines.append(f"| {'paper ' + name if k == 0 else ''} | {stat} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rmse_markdown(runs: list[Run], estimators: list[Estimator], datasets: list[str]) -> str:
    """Inclination / heading / total RMSE (deg) per estimator and data set."""
    idx = _index(runs)
    lines = ["| Data set | " + " | ".join(e.name for e in estimators) + " |",
             "|---|" + "---|" * len(estimators)]
    for ds in datasets:
        cells = []
        for e in estimators:
            r = idx.get((e.name, ds))
            s = r.summary if r else None
            cells.append("n/a" if s is None else
                         f"{_f(s.inclination_rmse)} / {_f(s.heading_rmse)} / **{_f(s.total_rmse)}**")
        lines.append(f"| {ds} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def broad_markdown(runs: list[Run], estimators: list[Estimator]) -> str:
    """Total-error RMSE per BROAD trial, mean of the trials, and VQF's published number."""
    idx = _index(runs)
    trials = sorted({r.dataset for r in runs})
    lines = ["| Trial | " + " | ".join(e.name for e in estimators) + " | VQF (README) |",
             "|---|" + "---|" * (len(estimators) + 1)]
    for tr in trials:
        cells = []
        for e in estimators:
            r = idx.get((e.name, tr))
            cells.append("n/a" if r is None or r.summary is None else _f(r.summary.total_rmse))
        lines.append(f"| {tr} | " + " | ".join(cells) + f" | {_f(BROAD_VQF_PUBLISHED.get(tr))} |")
    means = []
    for e in estimators:
        vals = [idx[(e.name, tr)].summary.total_rmse for tr in trials
                if (e.name, tr) in idx and idx[(e.name, tr)].summary is not None]
        means.append(_f(float(np.mean(vals))) if len(vals) == len(trials) and vals else "n/a")
    pub = [BROAD_VQF_PUBLISHED[t] for t in trials if t in BROAD_VQF_PUBLISHED]
    lines.append(f"| **mean of {len(trials)}** | " + " | ".join(f"**{m}**" for m in means)
                 + f" | **{_f(float(np.mean(pub))) if len(pub) == len(trials) else 'n/a'}** |")
    return "\n".join(lines)


def foreign_markdown(runs: list[Run], estimators: list[Estimator]) -> str:
    """The foreign-condition rows: what they are, their RMSE table, and where the AHF stands against VQF."""
    ests = [e for e in estimators if e.name in FOREIGN_ROWS]
    datasets = list(dict.fromkeys(r.dataset for r in runs))
    idx = _index(runs)
    pairs = [(d, idx.get(("AHF", d)), idx.get(("VQF", d))) for d in datasets]
    pairs = [(d, a.summary, v.summary) for d, a, v in pairs if a and v and a.summary and v.summary]
    behind = [f"{d} ({_f(a.total_rmse)} vs {_f(v.total_rmse)})" for d, a, v in pairs if not a.total_rmse < v.total_rmse]
    return "\n".join([
        "Held out: no default was chosen on these rows (`hmcs_daemon/simulator/foreign.py`). "
        "`foreign_arm_*`: an arm swing simulated apart from the scenarios' motion and sensor models (a "
        "shoulder pendulum, sum of sinusoids; noise from the MPU6050 / HMC5883L datasheet densities at "
        "each rate; +-1000 deg/s, +-8 g; magnetometer read at every sample; g = 9.81; 48 uT at 65 deg dip), "
        "at 50 / 100 / 200 Hz, a gentle swing (a fifth of the amplitude) and one that starts in motion; its "
        "rates are read at the instant (no low-pass delay). "
        "`arm_swing_*`: the project's `arm_swing` with a third of the noise, in a 25 uT field at 0 deg dip, "
        "and in a 65 uT field at 75 deg dip. `*_gyro_tolerance`: `arm_swing` and `fast_spin` with the "
        "MPU6050's gyroscope sensitivity tolerance (scale factor +-3 %, cross-axis +-2 %, as three sigma; "
        "no calibration here removes it). Errors from 10 s; same seeds as the scenarios.", "",
        rmse_markdown(runs, ests, datasets), "",
        f"AHF ahead of VQF on {len(pairs) - len(behind)} of {len(pairs)}"
        + (f"; behind on {', '.join(behind)}" if behind else "") + "."])


def broad_mean(runs: list[Run], name: str) -> float:
    vals = [r.summary.total_rmse for r in runs if r.estimator == name and r.summary is not None]
    return float(np.mean(vals)) if vals else float("nan")


def _mechanism_names() -> set[str]:
    from hmcs_daemon.simulator.mechanisms import MECHANISM_SCENARIOS

    return {sc.name for sc in MECHANISM_SCENARIOS}


def claims_markdown(runs: list[Run], broad_runs: list[Run], ahf: str = "AHF") -> str:
    """Each target of the benchmark for the row ``ahf``, checked against the measurement, with numbers."""
    idx = _index(runs)
    out = []

    def s(est, ds):
        r = idx.get((est, ds))
        return r.summary if r else None

    for col, ds in (("Static/Nonmagnetic", "static"), ("Static/Magnetic", "static_magnetic"), ("Dynamic", "sudden")):
        a = s(ahf, ds)
        paper = PAPER_TABLE1["AHF"][col][1]
        if a is None:
            continue
        got = (a.roll_mean, a.pitch_mean, a.heading_mean)
        ok = all(g <= p for g, p in zip(got, paper))
        out.append(f"- {ahf} mean roll/pitch/heading in {col} ({ds}): {'/'.join(_f(g) for g in got)} deg against "
                   f"the paper's {'/'.join(_f(p) for p in paper)}: **{'reproduced' if ok else 'not reproduced'}**.")
    for ds in ("static_magnetic", "sudden"):
        a = s(ahf, ds)
        others = {n: s(n, ds) for n in ("GDA", "HF")}
        if a is None or any(v is None for v in others.values()):
            continue
        ok = all(a.total_rmse < v.total_rmse for v in others.values())
        out.append(f"- {ahf} ahead of GDA and HF in {ds} (total RMSE): {ahf} {_f(a.total_rmse)}, "
                   + ", ".join(f"{n} {_f(v.total_rmse)}" for n, v in others.items())
                   + f" deg: **{'yes' if ok else 'no'}**.")
    datasets = list(dict.fromkeys(r.dataset for r in runs))
    mech = _mechanism_names()
    pairs = [(ds, s(ahf, ds), s("VQF", ds)) for ds in datasets if ds.split("/")[0] in mech]
    pairs = [(ds, a, v) for ds, a, v in pairs if a is not None and v is not None]
    if pairs:
        behind = [f"{ds} ({_f(a.total_rmse)} vs {_f(v.total_rmse)})" for ds, a, v in pairs
                  if not a.total_rmse < v.total_rmse]
        out.append(f"- {ahf} ahead of VQF (total RMSE) on every mechanism scenario: ahead on "
                   f"{len(pairs) - len(behind)} of {len(pairs)}"
                   + (f"; behind on {', '.join(behind)}" if behind else "")
                   + f": **{'yes' if not behind else 'no'}**.")
    pairs = [(ds, s(ahf, ds), s("GDA", ds)) for ds in datasets]
    pairs = [(ds, a, g) for ds, a, g in pairs if a is not None and g is not None]
    if pairs:
        worse = [f"{ds} ({_f(a.total_rmse)} vs {_f(g.total_rmse)})" for ds, a, g in pairs
                 if a.total_rmse > g.total_rmse]
        out.append(f"- {ahf} never worse than GDA (Madgwick) on any scenario (total RMSE): worse on {len(worse)} of "
                   f"{len(pairs)}" + (f": {', '.join(worse)}" if worse else "")
                   + f": **{'yes' if not worse else 'no'}**.")
    arm = [s(ahf, f"arm_swing/{n}") for n in ("upper_arm", "forearm")]
    if all(a is not None for a in arm):
        ok = all(a.total_rmse <= 1.0 for a in arm)
        out.append(f"- {ahf} within 1 deg total RMSE in arm_swing: upper arm {_f(arm[0].total_rmse)}, forearm "
                   f"{_f(arm[1].total_rmse)} deg: **{'yes' if ok else 'no'}**.")
    if broad_runs:
        a, v, g = (broad_mean(broad_runs, n) for n in (ahf, "VQF", "GDA"))
        if np.isfinite(a) and np.isfinite(v):
            out.append(f"- {ahf} mean total RMSE on the BROAD trials ahead of VQF measured in the same run: "
                       f"{ahf} {_f(a)}, VQF {_f(v)} deg: **{'yes' if a < v else 'no'}**.")
        if np.isfinite(a) and np.isfinite(g):
            trials = sorted({r.dataset for r in broad_runs})
            bidx = _index(broad_runs)
            worse = [t for t in trials if (ahf, t) in bidx and ("GDA", t) in bidx and bidx[(ahf, t)].summary
                     and bidx[("GDA", t)].summary
                     and bidx[(ahf, t)].summary.total_rmse > bidx[("GDA", t)].summary.total_rmse]
            out.append(f"- {ahf} never worse than GDA on a BROAD trial: worse on {len(worse)} of {len(trials)}"
                       + (f" ({', '.join(worse)})" if worse else "") + f": **{'yes' if not worse else 'no'}**.")
    return "\n".join(out)


# ---- pictures -----------------------------------------------------------------------------------

def _envelope(t: np.ndarray, x: np.ndarray, points: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """At most ``points`` samples of ``x(t)``: the maximum of each bin, so peaks stay visible."""
    k = max(1, int(np.ceil(t.shape[0] / points)))
    n = (t.shape[0] // k) * k
    if k == 1 or n == 0:
        return t, x
    xb = x[:n].reshape(-1, k)
    with np.errstate(all="ignore"):
        peak = np.where(np.all(np.isnan(xb), axis=1), np.nan, np.nanmax(np.where(np.isnan(xb), -np.inf, xb), axis=1))
    return t[:n].reshape(-1, k)[:, 0], peak


#: the rows drawn in the error-over-time pictures (every row would be unreadable; the tables have all)
PLOT_ROWS = ("AHF", "AHF*", "AHF-paper", "GDA", "VQF", "Fusion")


def _save_png(fig, path: Path) -> None:
    """Save at 72 dpi as a 128-colour palette PNG: a quarter of the size of the RGBA file, which
    matters for pictures that are committed with every regeneration of the docs."""
    import io

    from PIL import Image  # matplotlib's own dependency

    buf = io.BytesIO()
    fig.savefig(buf, dpi=72, format="png")
    buf.seek(0)
    with Image.open(buf) as im:
        im.convert("RGB").quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def plot_scenarios(runs: list[Run], out_dir: Path, convergence: dict[str, float]) -> list[Path]:
    """One picture per scenario data set: heading and inclination error over time, one line per filter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    datasets = list(dict.fromkeys(r.dataset for r in runs))
    for ds in datasets:
        rs = [r for r in runs if r.dataset == ds and r.total is not None and r.estimator in PLOT_ROWS]
        if not rs:
            continue
        fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
        for r in rs:
            axes[0].plot(*_envelope(r.t, r.inclination), lw=0.9, label=r.estimator)
            axes[1].plot(*_envelope(r.t, r.heading), lw=0.9, label=r.estimator)
        for ax, what in zip(axes, ("inclination", "heading")):
            ax.set_ylabel(f"{what} error (deg)")
            ax.set_yscale("symlog", linthresh=1.0)
            ax.set_ylim(bottom=0.0)
            ax.axvline(convergence.get(ds.split("/")[0], 0.0), color="grey", ls=":", lw=1)
            ax.grid(True, alpha=0.3)
        axes[0].legend(ncol=len(rs), fontsize=8, loc="upper right")
        axes[1].set_xlabel("time (s); dotted line: end of the convergence window")
        fig.suptitle(f"{ds}: {SCENARIOS[ds.split('/')[0]].description}", fontsize=10)
        fig.tight_layout()
        p = out_dir / f"accuracy_{ds.replace('/', '_')}.png"
        _save_png(fig, p)
        plt.close(fig)
        paths.append(p)
    return paths


def plot_broad(runs: list[Run], out_dir: Path) -> Path | None:
    """Total-error RMSE per BROAD trial, grouped bars per filter."""
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trials = sorted({r.dataset for r in runs})
    names = list(dict.fromkeys(r.estimator for r in runs if r.summary is not None))
    idx = _index(runs)
    fig, ax = plt.subplots(figsize=(11, 4.5))
    w = 0.8 / max(len(names), 1)
    for k, n in enumerate(names):
        vals = [idx[(n, t)].summary.total_rmse if (n, t) in idx and idx[(n, t)].summary else np.nan for t in trials]
        ax.bar(np.arange(len(trials)) + k * w, vals, w, label=n)
    ax.set_xticks(np.arange(len(trials)) + 0.4 - w / 2)
    ax.set_xticklabels([t[:30] for t in trials], rotation=20, ha="right", fontsize=7)
    ax.set_ylabel("total-error RMSE (deg, log scale)")
    ax.set_yscale("log")
    ax.set_title("BROAD development trials (Laidig et al. 2021, CC BY 4.0)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    p = out_dir / "accuracy_broad.png"
    _save_png(fig, p)
    plt.close(fig)
    return p


# ---- the report ---------------------------------------------------------------------------------

BEGIN, END = "<!-- BEGIN MEASURED (tools/bench_accuracy.py) -->", "<!-- END MEASURED -->"


@dataclass
class Report:
    estimators: list[Estimator]
    scenario_runs: list[Run]
    broad_runs: list[Run] = field(default_factory=list)
    peer_check: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    duration: float | None = None
    seeds: int = 1
    images: list[Path] = field(default_factory=list)
    broad_dir: str = ""
    #: the options the benchmark was run with, quoted in the report
    options: list[str] = field(default_factory=list)
    tuning_seeds: tuple[int, ...] = ()
    loo: tuning.LooResult | None = None
    #: the filters got each node's configured full scales (``--node-ranges``)
    node_ranges: bool = False
    #: CPU time (user + system, s) of the whole run and the 1/5/15 min load averages at its end
    cpu_s: float | None = None
    load: tuple[float, float, float] | None = None
    #: the conditions nobody tuned for (:func:`foreign_datasets`), rows :data:`FOREIGN_ROWS`
    foreign_runs: list[Run] = field(default_factory=list)

    def _seed_text(self) -> str:
        if self.seeds == 1:
            return f"seed {self.seed}"
        return (f"seeds {self.seed}-{self.seed + self.seeds - 1}: means averaged, maxima the largest, RMSEs pooled; "
                f"pictures from seed {self.seed}")

    def markdown(self, image_prefix: str = "images/") -> str:
        ds = list(dict.fromkeys(r.dataset for r in self.scenario_runs))
        cmd = f"python3 tools/bench_accuracy.py{''.join(' ' + o for o in self.options)}"
        parts = [
            f"Measured by `{cmd}` ({self._seed_text()}, "
            f"{'default' if self.duration is None else f'{self.duration:g} s'} scenario length, 100 Hz; "
            f"errors after each scenario's {SCENARIOS['static'].convergence_s:g} s convergence window; "
            + ("each node's configured full scales passed to the filters, as the daemon does)."
               if self.node_ranges else "filters run as `hmcs fuse` runs them, with their default full scales).")
            + (f" Tuning (leave-one-out below) used seeds {', '.join(map(str, self.tuning_seeds))}, "
               "none of them reported here." if self.loo is not None and self.tuning_seeds else "")
            + (f" CPU time {self.cpu_s:.0f} s (user + system)" if self.cpu_s is not None else "")
            + (f", load average {self.load[0]:.1f} / {self.load[1]:.1f} / {self.load[2]:.1f} at the end"
               if self.load else "") + ("." if self.cpu_s is not None or self.load else ""),
            "",
            "Rows:",
        ]
        for e in self.estimators:
            parts.append(f"- **{e.name}**: " + (e.missing if e.run is None else (e.note or "default parameters")))
        if self.peer_check:
            parts.append("")
            parts.append("Peer sanity check on `static`, 60 s (total RMSE after 10 s; a unit or frame mistake "
                         "shows as tens of degrees): "
                         + ", ".join(f"{k} {_f(v)} deg" for k, v in self.peer_check.items()) + ".")
        parts += ["", "### Table 1, measured on the simulator", "",
                  "Mean and max absolute Euler-angle errors (deg). Columns: `static` (Static/Nonmagnetic), "
                  "`static_magnetic` (Static/Magnetic), `sudden` (Dynamic). The paper's own rows follow "
                  "for comparison.", "", table1_markdown(self.scenario_runs, self.estimators), "",
                  "### Every scenario: inclination / heading / **total** RMSE (deg)", "",
                  rmse_markdown(self.scenario_runs, self.estimators, ds), ""]
        if self.broad_runs:
            n = len({r.dataset for r in self.broad_runs})
            parts += ["### BROAD development trials: total-error RMSE (deg)", "",
                      f"{n} trials of BROAD (Laidig, Caruso, Cereatti, Seel, Data 6(7):72, 2021, CC BY 4.0), "
                      "the dataset's metric: run from the first sample, RMSE over `movement`, NaN reference "
                      "rows skipped, native 285.7 Hz.", "", broad_markdown(self.broad_runs, self.estimators), ""]
        else:
            parts += ["BROAD trials: not found, not measured.", ""]
        if self.loo is not None:
            parts += ["### Leave-one-out: do the AHF's parameters carry over?", "",
                      "Mean total RMSE (deg) of each left-out fold (a BROAD trial, or a scenario family with all "
                      "its variants). *In-sample*: the parameters chosen on every fold, this one included; "
                      "*leave-one-out*: chosen on all the others (objective: mean total RMSE of the AHF over "
                      "their items; coordinate descent over the grids from the defaults), then scored on this "
                      "fold. Scenarios are tuned on the tuning seeds and scored on the report seeds above; a "
                      "BROAD trial has one recording, so its scores are on the same data.", "",
                      tuning.loo_markdown(self.loo), "",
                      f"{self.loo.evaluations} distinct parameter sets run, {self.loo.cpu_s:.0f} s of CPU.", ""]
        if self.foreign_runs:
            parts += ["### Conditions nobody tuned for: inclination / heading / **total** RMSE (deg)", "",
                      foreign_markdown(self.foreign_runs, self.estimators), ""]
        parts += ["### Targets (default parameters)", "", claims_markdown(self.scenario_runs, self.broad_runs), ""]
        if any(e.name == "AHF*" and e.run is not None for e in self.estimators):
            parts += ["The same targets for the AHF* row (not the defaults):", "",
                      claims_markdown(self.scenario_runs, self.broad_runs, "AHF*"), ""]
        if self.images:
            parts += ["### Errors over time", ""]
            parts += [f"![{p.stem}]({image_prefix}{p.name})" for p in self.images]
            parts.append("")
        return "\n".join(parts)

    def to_json(self) -> dict:
        """Every number of the report, for scripts: per row and data set the summary, and the LOO."""
        def runs(rs):
            return [{"estimator": r.estimator, "dataset": r.dataset, "error": r.error, "seconds": r.seconds,
                     "summary": None if r.summary is None else asdict(r.summary)} for r in rs]

        out = {"options": self.options, "seed": self.seed, "seeds": self.seeds, "duration": self.duration,
               "tuning_seeds": list(self.tuning_seeds), "cpu_s": self.cpu_s, "load": self.load,
               "estimators": [{"name": e.name, "note": e.note, "missing": e.missing} for e in self.estimators],
               "peer_check": self.peer_check, "scenarios": runs(self.scenario_runs), "broad": runs(self.broad_runs),
               "foreign": runs(self.foreign_runs)}
        if self.loo is not None:
            out["loo"] = {"grid": {k: list(v) for k, v in self.loo.grid.items()}, "grid_source": self.loo.grid_source,
                          "defaults": self.loo.defaults, "all_params": self.loo.all_params,
                          "rows": [asdict(r) for r in self.loo.rows], "evaluations": self.loo.evaluations,
                          "cpu_s": self.loo.cpu_s}
        return out


README_BEGIN, README_END = "<!-- BEGIN ACCURACY (tools/bench_accuracy.py) -->", "<!-- END ACCURACY -->"
#: the rows the README shows (the issue's comparison); docs/accuracy.md has every row
README_ROWS = ("AHF", "AHF-paper", "GDA", "VQF", "Fusion")


def readme_markdown(report: Report) -> str:
    """The README's accuracy tables: Table 1 means, total RMSE per data set for :data:`README_ROWS`,
    and the leave-one-out summary, from one run."""
    ests = [e for e in report.estimators if e.name in README_ROWS and e.run is not None]
    idx = _index(report.scenario_runs + report.broad_runs)
    lines = [f"Measured in one run by `python3 tools/bench_accuracy.py{''.join(' ' + o for o in report.options)}` "
             f"({report._seed_text().split(':')[0]}); every row and picture in `docs/accuracy.md`.", ""]
    measured = {r.dataset for r in report.scenario_runs}
    col_ds = [(c, d) for c, d in (("static", "static"), ("static, magnet waved nearby", "static_magnetic"),
                                  ("sudden fast movement", "sudden")) if d in measured]
    t1 = [e for e in report.estimators if e.name in ("AHF", "AHF-paper", "GDA", "HF", "EKF") and e.run is not None]
    if col_ds:
        lines += ["**The paper's Table 1 on the simulator** (mean absolute error, deg, roll / pitch / heading):", "",
                  "| | " + " | ".join(c for c, _ in col_ds) + " |", "|---|" + "---|" * len(col_ds)]
        for e in t1:
            cells = []
            for _, d in col_ds:
                r = idx.get((e.name, d))
                s_ = r.summary if r else None
                cells.append("n/a" if s_ is None else
                             f"{_f(s_.roll_mean)} / {_f(s_.pitch_mean)} / {_f(s_.heading_mean)}")
            lines.append(f"| {e.name} | " + " | ".join(cells) + " |")
        paper = PAPER_TABLE1["AHF"]
        cols = {"static": "Static/Nonmagnetic", "static_magnetic": "Static/Magnetic", "sudden": "Dynamic"}
        lines.append("| AHF, the paper's Table 1 | " + " | ".join(" / ".join(_f(v) for v in paper[cols[d]][1])
                                                          for _, d in col_ds) + " |")
        lines.append("")
    lines += ["**Total-error RMSE, deg** (scenarios: errors after the 10 s convergence window; BROAD: the "
              "dataset's metric):", "", "| data set | " + " | ".join(e.name for e in ests) + " |",
              "|---|" + "---|" * len(ests)]

    def row(label, vals):
        ok = [v for v in vals if v is not None and np.isfinite(v)]
        best = min(ok) if ok else None
        return f"| {label} | " + " | ".join("n/a" if v is None or not np.isfinite(v) else
                                            (f"**{_f(v)}**" if v == best else _f(v)) for v in vals) + " |"

    for ds in dict.fromkeys(r.dataset for r in report.scenario_runs):
        vals = [idx[(e.name, ds)].summary.total_rmse if (e.name, ds) in idx and idx[(e.name, ds)].summary else None
                for e in ests]
        lines.append(row(f"`{ds}`", vals))
    trials = sorted({r.dataset for r in report.broad_runs})
    for tr in trials:
        vals = [idx[(e.name, tr)].summary.total_rmse if (e.name, tr) in idx and idx[(e.name, tr)].summary else None
                for e in ests]
        lines.append(row(f"BROAD {tr}", vals))
    if trials:
        lines.append(row(f"BROAD, mean of {len(trials)}", [broad_mean(report.broad_runs, e.name) for e in ests]))
    if report.loo is not None and report.loo.rows:
        rows = report.loo.rows
        lines += ["", "**Leave-one-out** (AHF; each fold's mean total RMSE, deg, with the defaults, with the free "
                  "parameters chosen on everything, and chosen without that fold):", "",
                  "| left out | defaults | in-sample | leave-one-out |", "|---|---|---|---|"]
        lines += [f"| {r.group} | {r.default_error:.2f} | {r.in_sample_error:.2f} | {r.loo_error:.2f} |" for r in rows]
        m = [float(np.mean([getattr(r, f) for r in rows])) for f in ("default_error", "in_sample_error", "loo_error")]
        lines.append(f"| mean of {len(rows)} folds | {m[0]:.2f} | {m[1]:.2f} | {m[2]:.2f} |")
    return "\n".join(lines)


def replace_between(path: Path, begin: str, end: str, body: str) -> bool:
    """Replace the text between the markers ``begin`` and ``end`` of ``path``; False if they are absent."""
    text = path.read_text()
    if begin not in text or end not in text:
        return False
    pre, rest = text.split(begin, 1)
    path.write_text(pre + begin + "\n" + body + "\n" + end + rest.split(end, 1)[1])
    return True


def write_markdown(report: Report, path: Path) -> None:
    """Write the measured section into ``path``, keeping any text outside the markers."""
    body = f"{BEGIN}\n{report.markdown()}\n{END}"
    if path.exists():
        text = path.read_text()
        if BEGIN in text and END in text:
            pre, rest = text.split(BEGIN, 1)
            post = rest.split(END, 1)[1]
            path.write_text(pre + body + post)
            return
        path.write_text(text.rstrip() + "\n\n" + body + "\n")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# Accuracy\n\n" + body + "\n")
