"""``tools/bench_midstart.py``: filters started in the middle of a motion, as after a reconnect."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

_TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench_midstart.py"
_spec = importlib.util.spec_from_file_location("bench_midstart", _TOOL)
ms = importlib.util.module_from_spec(_spec)
sys.modules["bench_midstart"] = ms
_spec.loader.exec_module(ms)


def test_a_cut_starts_at_its_sample_and_counts_from_the_window():
    from hmcs_daemon.simulator import tuning

    n = 1000
    rec = tuning.Recording(np.arange(3 * n, dtype=float).reshape(n, 3), np.ones((n, 3)), np.ones((n, 3)), 100.0,
                           np.tile([1.0, 0, 0, 0], (n, 1)), np.ones(n, bool))
    cut = ms._cut(rec, 300, 500)
    assert cut.gyr.shape == (700, 3) and cut.gyr[0, 0] == 900.0
    assert not cut.mask[:200].any() and cut.mask[200:].all()
    assert rec.mask.all()  # the recording's own mask is left alone


def test_the_table_has_a_row_per_start_and_a_column_per_filter(tmp_path, monkeypatch):
    monkeypatch.setattr(ms, "SCENARIO_CUTS", {"arm_swing": (30.0,)})
    assert ms.main(["--seeds", "1", "--broad", str(tmp_path / "none"), "--ahf", "bias_motion_mean=false",
                    "-o", str(tmp_path)]) == 0
    md = (tmp_path / "midstart.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| arm_swing")]
    assert [r.split(" | ")[0] for r in rows] == ["| arm_swing/upper_arm from 30 s", "| arm_swing/forearm from 30 s"]
    head = next(line for line in md.splitlines() if line.startswith("| start"))
    assert "| AHF | AHF* | GDA |" in head
    # the AHF started 30 s into the swing is within a few degrees 10 s later (measured 2.7 / 2.1 deg)
    for r in rows:
        ahf = float(r.split(" | ")[1].split(" ")[0])
        assert 0.0 < ahf < 5.0


def test_a_gap_loses_its_samples_and_marks_them():
    from hmcs_daemon.simulator import tuning

    n = 1000
    rec = tuning.Recording(np.arange(3 * n, dtype=float).reshape(n, 3), np.ones((n, 3)), np.ones((n, 3)), 100.0,
                           np.tile([1.0, 0, 0, 0], (n, 1)), np.ones(n, bool))
    g = ms._with_gap(rec, 300, 600, 700)
    assert g.gyr.shape == (701, 3) and np.isnan(g.gyr[300]).all() and g.gyr[301, 0] == 1800.0
    assert g.gyr[299, 0] == 897.0 and not g.mask[:401].any() and g.mask[401:].all()


def test_the_gap_table_compares_warm_and_cold(tmp_path, monkeypatch):
    monkeypatch.setattr(ms, "GAP_CUTS", {"gyro_bias_moving": (30.0,)})
    assert ms.main(["--seeds", "1", "--gap", "3", "--broad", str(tmp_path / "none"), "-o", str(tmp_path)]) == 0
    md = (tmp_path / "reconnect.md").read_text()
    head = next(line for line in md.splitlines() if line.startswith("| start"))
    assert "| AHF warm | AHF cold | GDA warm |" in head
    row = next(line for line in md.splitlines() if line.startswith("| gyro_bias_moving gap at 30 s"))
    warm, cold = (float(c.split(" ")[0]) for c in row.split(" | ")[1:3])
    # the 5 deg/s bias the first rest measured is kept: measured 0.84 against 7.38 deg (seed 100)
    assert warm < 2.0 and cold > 2.0 * warm
