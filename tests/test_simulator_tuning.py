"""The parameter search and leave-one-out, on toy objectives whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator import tuning


def test_coordinate_descent_finds_the_grid_minimum_of_a_separable_objective():
    calls = []

    def f(p):
        calls.append(dict(p))
        return (p["a"] - 2) ** 2 + (p["b"] - 30) ** 2

    res = tuning.coordinate_descent(f, {"a": (0, 1, 2, 3), "b": (10, 20, 30)}, {"a": 0, "b": 10, "c": "kept"})
    assert res.params == {"a": 2, "b": 30, "c": "kept"} and res.value == 0
    assert res.sweeps == 2  # the second sweep confirms nothing changes
    assert all(c["c"] == "kept" for c in calls)


def test_coordinate_descent_needs_several_sweeps_on_a_coupled_objective_and_respects_the_limit():
    grid = {"x": tuple(range(6)), "y": tuple(range(6))}

    def f(p):  # a valley along x == y, lowest at (5, 5): each sweep can climb only a step or two
        return (p["x"] - p["y"]) ** 2 * 0.3 + (10 - p["x"] - p["y"])

    full = tuning.coordinate_descent(f, grid, {"x": 0, "y": 0}, max_sweeps=20)
    assert full.params == {"x": 5, "y": 5} and full.sweeps > 2
    short = tuning.coordinate_descent(f, grid, {"x": 0, "y": 0}, max_sweeps=1)
    assert short.sweeps == 1 and short.value > full.value
    with pytest.raises(ValueError):
        tuning.coordinate_descent(f, grid, {"x": 0})
    with pytest.raises(ValueError):
        tuning.coordinate_descent(f, grid, {"x": 0, "y": 0}, max_sweeps=0)


def test_ties_keep_the_start_value():
    res = tuning.coordinate_descent(lambda p: 1.0, {"a": (1, 2, 3)}, {"a": 2})
    assert res.params == {"a": 2} and res.sweeps == 1


def _toy_recording(pref: float, n: int = 50) -> tuning.Recording:
    """A recording whose 'filter' error is |p - pref| + 0.5 degrees (``pref`` carried as the rate)."""
    return tuning.Recording(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), pref,
                            np.tile(quat.IDENTITY, (n, 1)), np.ones(n, dtype=bool))


def _toy_run(counter: list):
    def run(params, rec):
        counter.append(1)
        ang = math.radians(abs(params["p"] - rec.rate) + 0.5)
        return np.tile(quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), ang), (rec.gyr.shape[0], 1))

    return run


def test_objective_scores_pooled_rmse_per_item_and_caches_each_parameter_set():
    counter: list = []
    obj = tuning.Objective({"a": [_toy_recording(1.0), _toy_recording(3.0)], "b": [_toy_recording(2.0)]},
                           _toy_run(counter))
    s = obj.scores({"p": 2.0})
    assert s["a"] == pytest.approx(1.5) and s["b"] == pytest.approx(0.5)
    assert obj.mean({"p": 2.0}) == pytest.approx(1.0) and obj.mean({"p": 2.0}, ["b"]) == pytest.approx(0.5)
    assert len(counter) == 3 and obj.evaluations == 1
    obj.scores({"p": 2.0})
    assert len(counter) == 3  # cached
    # pooled RMSE, not the mean of RMSEs: errors 0.5 and 2.5 on equal sample counts
    assert obj.scores({"p": 1.0})["a"] == pytest.approx(math.sqrt((0.5**2 + 2.5**2) / 2))
    with pytest.raises(ValueError):
        tuning.Objective({})


def test_leave_one_out_chooses_without_the_fold_and_scores_it_on_the_report_data():
    counter: list = []
    run = _toy_run(counter)
    prefs = {"A": 1.0, "B": 1.0, "C": 3.0}
    tune = tuning.Objective({k: [_toy_recording(v)] for k, v in prefs.items()}, run)
    # the report data of C prefer 3 as well; of A, 1
    report = tuning.Objective({k: [_toy_recording(v)] for k, v in prefs.items()}, run)
    items = [tuning.Item(k, k) for k in prefs]
    msgs: list[str] = []
    res = tuning.leave_one_out(tune, report, items, {"p": (1.0, 2.0, 3.0)}, {"p": 2.0}, "toy",
                               progress=msgs.append)
    assert res.all_params == {"p": 1.0}
    rows = {r.group: r for r in res.rows}
    # without A, B and C disagree (1 vs 3): a tie keeps the default 2
    assert rows["A"].params == {"p": 2.0} and rows["A"].loo_error == pytest.approx(1.5)
    assert rows["A"].in_sample_error == pytest.approx(0.5)  # the gap leave-one-out exists to show
    # without C, everything left prefers 1, which is wrong for C
    assert rows["C"].params == {"p": 1.0} and rows["C"].loo_error == pytest.approx(2.5)
    assert rows["C"].default_error == pytest.approx(1.5)
    assert len(msgs) == 2 + 3 and "without C" in msgs[-1]
    table = tuning.loo_markdown(res)
    assert "| C | 1 | 1.50 | 2.50 | **2.50** | p=1 |" in table and "mean of 3 folds" in table
    with pytest.raises(ValueError):
        tuning.leave_one_out(tune, report, [tuning.Item("A", "A"), tuning.Item("Z", "Z")], {"p": (1.0,)},
                             {"p": 2.0}, progress=msgs.append)


def test_grids_and_defaults_come_from_the_filter():
    grid, source = tuning.free_parameters()
    assert source in ("ahf.FREE_PARAMETERS", "provisional") and 1 <= len(grid) <= 11
    defaults = tuning.ahf_defaults(grid)
    for name, values in grid.items():
        assert len(values) >= 2
        assert defaults[name] in values, f"the default of {name} is not one of its candidates"


def test_objective_runs_the_real_ahf_on_a_short_scenario():
    from hmcs_daemon.simulator import simulate

    r = simulate("static", duration=15.0, seed=0)
    tr = r.nodes["node"]
    rec = tuning.Recording(tr.gyr, tr.acc, tr.mag, tr.rate, tr.q, r.after_convergence())
    obj = tuning.Objective({"static": [rec]})
    grid, _ = tuning.free_parameters()
    d = tuning.ahf_defaults(grid)
    assert 0.0 < obj.mean(d) < 1.0
