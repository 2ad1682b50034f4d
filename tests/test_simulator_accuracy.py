"""The accuracy benchmark's plumbing: rows for missing filters, scoring, tables, the Markdown section."""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.simulator import accuracy as acc


def _truth_estimator() -> acc.Estimator:
    """A near-perfect estimator for a still sensor: the orientation from the mean acc/mag readings."""

    def run(gyr, acc_, mag, rate):
        q = quat.from_acc_mag(acc_.mean(axis=0), np.nanmean(mag, axis=0))
        return np.tile(q, (gyr.shape[0], 1))

    return acc.Estimator("TRUTHY", run)


def _failing_estimator() -> acc.Estimator:
    def run(gyr, acc_, mag, rate):
        raise RuntimeError("boom")

    return acc.Estimator("BROKEN", run)


def test_scenario_runs_score_rows_and_keep_going_past_failures():
    missing = acc.Estimator("GONE", None, missing="not available (no module)")
    ests = [_truth_estimator(), _failing_estimator(), missing]
    runs = acc.run_scenarios(ests, ["static"], seed=0, duration=15.0)
    by = {r.estimator: r for r in runs}
    assert by["TRUTHY"].summary is not None and by["TRUTHY"].summary.total_rmse < 0.5
    assert by["BROKEN"].summary is None and "boom" in by["BROKEN"].error
    assert by["GONE"].summary is None and "not available" in by["GONE"].error
    table = acc.rmse_markdown(runs, ests, ["static"])
    assert "| static |" in table and "n/a" in table
    t1 = acc.table1_markdown(runs, ests)
    assert "paper AHF" in t1 and "| TRUTHY | max |" in t1


def test_missing_registry_filter_is_a_row_not_an_error():
    est = acc.hmcs_estimator("gda")
    assert est.run is not None or est.missing
    with pytest.raises(ValueError):
        acc.hmcs_estimator("not-a-filter")


def test_parse_params():
    assert acc.parse_params(["gain=0.01", "reject=false", "bias_mode=off", "n=3"]) == {
        "gain": 0.01, "reject": False, "bias_mode": "off", "n": 3}
    with pytest.raises(ValueError):
        acc.parse_params(["gain"])


def test_markdown_section_is_replaced_between_markers(tmp_path):
    ests = [_truth_estimator()]
    runs = acc.run_scenarios(ests, ["static"], seed=0, duration=15.0)
    report = acc.Report(ests, runs)
    path = tmp_path / "accuracy.md"
    path.write_text(f"# Title\n\nintro\n\n{acc.BEGIN}\nold\n{acc.END}\n\nnotes after\n")
    acc.write_markdown(report, path)
    text = path.read_text()
    assert text.startswith("# Title\n\nintro") and text.endswith("notes after\n")
    assert "old" not in text and "TRUTHY" in text
    acc.write_markdown(report, path)  # idempotent
    assert text == path.read_text()


def test_several_seeds_merge_into_one_row_per_dataset():
    ests = [_truth_estimator()]
    one = acc.run_scenarios(ests, ["static"], seed=0, duration=15.0)
    two = acc.run_scenarios(ests, ["static"], seed=0, duration=15.0, seeds=2)
    assert len(one) == len(two) == 1
    a, b = one[0].summary, two[0].summary
    assert b.samples == 2 * a.samples
    assert b.roll_max >= a.roll_max and b.total_rmse > 0
    assert two[0].total is not None  # the first seed's series is kept for the pictures
    with pytest.raises(ValueError):
        acc.run_scenarios(ests, ["static"], seeds=0)


def test_node_ranges_reach_the_filters_as_the_daemon_passes_them():
    """With node_ranges, a +-500 deg/s node's range reaches the AHF (so its clipped samples are
    flagged); without, the filters keep their default limits, as ``hmcs fuse`` runs them."""
    import math

    with_r = acc.scenario_datasets(["gyro_clipping"], [0], duration=20.0, progress=False, node_ranges=True)[0]
    without = acc.scenario_datasets(["gyro_clipping"], [0], duration=20.0, progress=False)[0]
    rec = with_r.recordings[0]
    assert rec.limits["gyr_range"] == pytest.approx(math.radians(500.0))
    assert rec.limits["acc_range"] == pytest.approx(4 * 9.80665)
    assert without.recordings[0].limits is None
    ahf = acc.hmcs_estimator("ahf")
    gda = acc.hmcs_estimator("gda")  # takes acc_range and mag_range only: gyr_range is not passed to it
    for est in (ahf, gda):
        assert est.takes_limits
        est.run(rec.gyr, rec.acc, rec.mag, rec.rate, limits=rec.limits)
    a = ahf.run(rec.gyr, rec.acc, rec.mag, rec.rate, limits=rec.limits)
    b = ahf.run(rec.gyr, rec.acc, rec.mag, rec.rate)
    clipped = np.any(np.abs(rec.gyr) >= 0.98 * math.radians(500.0), axis=1)
    assert clipped.any()
    first = int(np.argmax(clipped))
    assert np.array_equal(a[:first], b[:first]) and not np.allclose(a[first:], b[first:])


def test_pictures_are_small_palette_pngs_of_the_compared_rows(tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image

    ests = [_truth_estimator(), acc.hmcs_estimator("ahf")]
    runs = acc.run_scenarios(ests, ["static"], seed=0, duration=15.0)
    paths = acc.plot_scenarios(runs, tmp_path, {"static": 10.0})
    assert [p.name for p in paths] == ["accuracy_static.png"]
    with Image.open(paths[0]) as im:
        assert im.mode == "P" and im.size == (720, 432)
    # the TRUTHY row is not one of the compared rows: a run with only it draws nothing
    assert acc.plot_scenarios([r for r in runs if r.estimator == "TRUTHY"], tmp_path / "none", {}) == []
