"""``hmcs simulate`` end to end: the files it writes feed ``hmcs fuse`` and match the truth."""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon import metrics
from hmcs_daemon.cli.main import main


def test_simulate_writes_frames_truth_and_fuse_input_that_fuse_reads(tmp_path, capsys):
    assert main(["simulate", "static", "-o", str(tmp_path), "--duration", "20", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "static_node.bin" in out and "10 s" in out
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["static_node.bin", "static_node.csv", "static_node.dump", "static_node_truth.csv"]
    assert (tmp_path / "static_node.bin").stat().st_size == 35 * 2000
    fused = tmp_path / "fused.csv"
    assert main(["fuse", str(tmp_path / "static_node.csv"), "-o", str(fused), "-q"]) == 0
    est = np.genfromtxt(fused, delimiter=",", names=True)
    ref = np.genfromtxt(tmp_path / "static_node_truth.csv", delimiter=",", names=True)
    q_est = np.stack([est[c] for c in ("qw", "qx", "qy", "qz")], axis=1)
    q_ref = np.stack([ref[c] for c in ("qw", "qx", "qy", "qz")], axis=1)
    assert np.allclose(est["t"], ref["t"])
    # after the convergence window a still sensor is tracked to well under a degree
    err = metrics.summarize(q_est, q_ref, ref["t"] >= 10.0)
    assert err.total_rmse < 1.0


def test_simulate_rejects_unknown_scenarios(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "nope"])
