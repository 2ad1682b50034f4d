"""Choosing the AHF's free parameters, and leave-one-out: do the choices carry over to unseen data?

The objective is the mean total-error RMSE (degrees) of the AHF over a set of *items*: each BROAD
trial is one item, and each node of each simulated scenario is one item (its RMSE pooled over the
tuning seeds). Items are grouped into *folds*: a BROAD trial is its own fold, and a scenario is
grouped with the other variants of its mechanism (:attr:`Scenario.group`, e.g. the three attached-
magnet distances), so leaving one out removes the whole mechanism.

The search (:func:`coordinate_descent`) starts from the filter's defaults and, one parameter at a time,
takes the grid value with the lowest objective, sweeping until nothing changes. Every parameter set it
runs is scored on every item once and cached (:class:`Objective`), so the many folds of a leave-one-out,
whose searches mostly visit the same parameter sets, cost little more than one search.

:func:`leave_one_out` then, for each fold, chooses the parameters on everything else and scores them
on the fold; for scenarios that score is taken on held-out seeds, distinct from the tuning seeds, so a
scenario family is new twice over (mechanism and motion). Beside it are the fold's error with the
defaults and with the parameters chosen on everything (in-sample): a large gap between in-sample and
leave-one-out is overfitting.

The grids come from ``hmcs_daemon.fusion.ahf.FREE_PARAMETERS`` (name -> candidate values) when the
filter defines it; otherwise from :data:`PROVISIONAL_FREE_PARAMETERS`.
"""

from __future__ import annotations

import functools
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from hmcs_daemon import metrics

#: used while ``ahf.FREE_PARAMETERS`` does not exist: a few of the AHF's own parameters, each grid
#: spanning about a factor of two either side of the default
PROVISIONAL_FREE_PARAMETERS: dict[str, tuple] = {
    "gain": (0.005, 0.01, 0.02),
    "acc_tau": (1.0, 2.0, 4.0),
    "bias_motion_gain": (0.02, 0.07, 0.15),
    "mag_norm_tol": (0.04, 0.06, 0.1),
    "mag_dip_tol": (3.0, 5.0, 8.0),
}


def free_parameters() -> tuple[dict[str, tuple], str]:
    """The grids to search and where they come from (``"ahf.FREE_PARAMETERS"`` or ``"provisional"``)."""
    from hmcs_daemon.fusion import ahf

    grid = getattr(ahf, "FREE_PARAMETERS", None)
    if grid:
        return {k: tuple(v) for k, v in dict(grid).items()}, "ahf.FREE_PARAMETERS"
    return dict(PROVISIONAL_FREE_PARAMETERS), "provisional"


def ahf_defaults(names: Iterable[str]) -> dict:
    """The AHF's default value of each parameter in ``names``."""
    from hmcs_daemon.fusion.base import create

    p = create("ahf").params
    return {n: p[n] for n in names}


# ---- data and the objective -----------------------------------------------------------------------

@dataclass(frozen=True)
class Recording:
    """One node's data: (N, 3) gyroscope rad/s, accelerometer m/s^2, magnetometer uT (NaN rows: none),
    the rate in Hz, the reference orientation (N, 4) and the samples that count (N,) bool.

    ``limits``: the node's configured full scales as the filters' saturation parameters (``gyr_range``
    rad/s, ``acc_range`` m/s^2, ``mag_range`` uT, see :func:`hmcs_daemon.config.range_limits`), passed
    to a filter as the daemon does; ``None`` when unknown (the filters' defaults then).
    """

    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    rate: float
    q_ref: np.ndarray
    mask: np.ndarray
    limits: Mapping[str, float] | None = None


@dataclass(frozen=True)
class Item:
    """One term of the objective: ``name`` a BROAD trial or a scenario data set, ``group`` its fold."""

    name: str
    group: str


def squared_errors(q: np.ndarray, rec: Recording) -> np.ndarray:
    """Total error (deg) squared over the samples that count, NaN reference rows left out."""
    e = np.degrees(metrics.total_error(q, rec.q_ref))[rec.mask]
    e = e[np.isfinite(e)]
    return e * e


def run_ahf(params: Mapping, rec: Recording) -> np.ndarray:
    """The AHF with ``params`` (and the recording's saturation limits) over a recording, through its
    batch entry point."""
    from hmcs_daemon.fusion.base import create

    kw = {**dict(rec.limits or {}), **dict(params)}
    return create("ahf", sample_rate=rec.rate, **kw).update_batch(rec.gyr, rec.acc, rec.mag)


def _key(params: Mapping) -> tuple:
    return tuple(sorted((k, v) for k, v in params.items()))


class Objective:
    """Per-item total RMSE (deg) of one estimator for any parameter set, cached per parameter set.

    :param data: item name -> its recordings (several seeds of one scenario data set pool into one RMSE).
    :param run: ``run(params, recording) -> q (N, 4)``; default: the AHF.
    """

    def __init__(self, data: Mapping[str, Sequence[Recording]],
                 run: Callable[[Mapping, Recording], np.ndarray] = run_ahf) -> None:
        if not data:
            raise ValueError("the objective needs at least one item")
        self.data = dict(data)
        self.run = run
        self._cache: dict[tuple, dict[str, float]] = {}
        self.cpu_s = 0.0

    @property
    def evaluations(self) -> int:
        """How many distinct parameter sets have been run on every item."""
        return len(self._cache)

    def scores(self, params: Mapping) -> dict[str, float]:
        """Item name -> total RMSE (deg) with ``params``; a failing run scores infinity."""
        key = _key(params)
        if key not in self._cache:
            t0 = time.process_time()
            out = {}
            for name, recs in self.data.items():
                try:
                    sq = np.concatenate([squared_errors(self.run(params, r), r) for r in recs])
                    out[name] = float(np.sqrt(np.mean(sq))) if sq.size else float("nan")
                except ValueError:
                    out[name] = float("inf")
            self._cache[key] = out
            self.cpu_s += time.process_time() - t0
        return self._cache[key]

    def mean(self, params: Mapping, items: Iterable[str] | None = None) -> float:
        """Mean RMSE over ``items`` (default: all)."""
        s = self.scores(params)
        names = list(self.data) if items is None else list(items)
        if not names:
            raise ValueError("no items to average")
        return float(np.mean([s[n] for n in names]))


# ---- the search ------------------------------------------------------------------------------------

@dataclass
class SearchResult:
    params: dict
    value: float
    sweeps: int
    #: objective evaluations asked for (cached ones included)
    calls: int


def coordinate_descent(f: Callable[[dict], float], grid: Mapping[str, Sequence], start: Mapping,
                       max_sweeps: int = 3) -> SearchResult:
    """Minimise ``f(params)`` over ``grid`` one parameter at a time, starting at ``start``.

    Each sweep tries every grid value of each parameter in turn (the others held) and keeps the best;
    a value replaces the current one only if it lowers ``f`` by more than 1e-9 (ties keep the current
    value, so the result does not depend on the order of a grid). Stops after a sweep that changed
    nothing, or after ``max_sweeps``. Parameters of ``start`` not in ``grid`` are held fixed.
    """
    if max_sweeps < 1:
        raise ValueError(f"max_sweeps must be >= 1, got {max_sweeps}")
    cur = dict(start)
    for name in grid:
        if name not in cur:
            raise ValueError(f"grid parameter {name!r} has no start value")
    best = f(dict(cur))
    calls = 1
    sweeps = 0
    for sweeps in range(1, max_sweeps + 1):
        changed = False
        for name, values in grid.items():
            for v in values:
                if v == cur[name]:
                    continue
                trial = dict(cur)
                trial[name] = v
                val = f(trial)
                calls += 1
                if val < best - 1e-9:
                    best, cur, changed = val, trial, True
        if not changed:
            break
    return SearchResult(cur, best, sweeps, calls)


# ---- leave-one-out ---------------------------------------------------------------------------------

@dataclass
class LooRow:
    """One fold: its items, the parameters chosen without it, and its error three ways (deg)."""

    group: str
    items: list[str]
    params: dict
    default_error: float
    in_sample_error: float
    loo_error: float


@dataclass
class LooResult:
    grid: dict
    grid_source: str
    defaults: dict
    all_params: dict  # chosen on every item
    rows: list[LooRow] = field(default_factory=list)
    evaluations: int = 0
    cpu_s: float = 0.0


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def leave_one_out(tune: Objective, report: Objective, items: Sequence[Item], grid: Mapping[str, Sequence],
                  defaults: Mapping, grid_source: str = "", max_sweeps: int = 3,
                  progress: Callable[[str], None] = _progress) -> LooResult:
    """For each fold, choose the parameters on the other folds' items (``tune``) and score them on the
    fold's items (``report``: the same data for a BROAD trial, held-out seeds for a scenario).

    :param items: every item, each naming its fold; ``tune`` and ``report`` must both hold them all.
    """
    for it in items:
        if it.name not in tune.data or it.name not in report.data:
            raise ValueError(f"item {it.name!r} is missing from the tuning or the report data")
    groups = list(dict.fromkeys(it.group for it in items))
    names = [it.name for it in items]
    t0 = time.process_time()
    progress(f"tuning on all {len(names)} items ({len(grid)} parameters) ...")
    full = coordinate_descent(lambda p: tune.mean(p, names), grid, defaults, max_sweeps)
    progress(f"  chosen on all: {_fmt(full.params, defaults)} (mean {full.value:.3f} deg, {tune.evaluations} runs)")
    res = LooResult(dict(grid), grid_source, dict(defaults), full.params)
    for k, g in enumerate(groups, 1):
        held = [it.name for it in items if it.group == g]
        rest = [n for n in names if n not in held]
        if not rest:
            raise ValueError("leave-one-out needs at least two folds")
        found = coordinate_descent(functools.partial(tune.mean, items=rest), grid, defaults, max_sweeps)
        row = LooRow(g, held, found.params, report.mean(defaults, held), report.mean(full.params, held),
                     report.mean(found.params, held))
        res.rows.append(row)
        progress(f"  loo {k}/{len(groups)} without {g}: {_fmt(found.params, defaults)}; held-out "
                 f"{row.loo_error:.2f} deg (in-sample {row.in_sample_error:.2f}, defaults {row.default_error:.2f}); "
                 f"{tune.evaluations} distinct runs so far")
    res.evaluations = tune.evaluations + report.evaluations
    res.cpu_s = time.process_time() - t0
    return res


def _fmt(params: Mapping, defaults: Mapping) -> str:
    diff = [f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items() if defaults.get(k) != v]
    return ", ".join(diff) if diff else "the defaults"


def loo_markdown(res: LooResult) -> str:
    """The leave-one-out table: per fold, error with defaults, in-sample and held out, and the choice."""
    lines = [
        f"Free parameters ({res.grid_source}): "
        + "; ".join(f"`{k}` {{{', '.join(f'{v:g}' if isinstance(v, float) else str(v) for v in vals)}}}"
                    for k, vals in res.grid.items())
        + f". Defaults: {', '.join(f'{k}={v}' for k, v in res.defaults.items())}. "
        f"Chosen on every item: {_fmt(res.all_params, res.defaults)}.",
        "",
        "| left out | items | AHF defaults | tuned with it (in-sample) | tuned without it (leave-one-out) | "
        "chosen without it |",
        "|---|---|---|---|---|---|",
    ]
    for r in res.rows:
        lines.append(f"| {r.group} | {len(r.items)} | {r.default_error:.2f} | {r.in_sample_error:.2f} | "
                     f"**{r.loo_error:.2f}** | {_fmt(r.params, res.defaults)} |")
    if res.rows:
        m = [np.mean([getattr(r, f) for r in res.rows]) for f in ("default_error", "in_sample_error", "loo_error")]
        lines.append(f"| **mean of {len(res.rows)} folds** | | **{m[0]:.2f}** | **{m[1]:.2f}** | **{m[2]:.2f}** | |")
    return "\n".join(lines)
