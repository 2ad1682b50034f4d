"""``hmcs bench accuracy``: output folder, --update-docs, the extras checked before computing, usage errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hmcs_daemon.cli import bench
from hmcs_daemon.cli.main import main
from hmcs_daemon.simulator import accuracy as acc

#: the smallest real run: one short scenario, the AHF only, nothing optional
TINY = ["bench", "accuracy", "--quick", "--no-broad", "--no-peers", "--no-plots", "--no-paper",
        "--no-foreign", "--filters", "ahf", "--scenarios", "static"]


def _fake_checkout(tmp_path: Path) -> Path:
    repo = tmp_path / "checkout"
    (repo / "docs" / "images").mkdir(parents=True)
    (repo / "docs" / "accuracy.md").write_text(f"# Accuracy\n\nintro\n\n{acc.BEGIN}\nold numbers\n{acc.END}\n\nnotes\n")
    (repo / "README.md").write_text(
        f"# HMCS\n\n## Accuracy\n\n{acc.README_BEGIN}\nold table\n{acc.README_END}\n\n## Speed\n")
    return repo


def test_writes_to_the_output_folder_and_leaves_the_docs_alone(tmp_path, monkeypatch, capsys):
    repo = _fake_checkout(tmp_path)
    monkeypatch.setattr(bench, "_REPO", repo)
    before = (repo / "docs" / "accuracy.md").read_text()
    readme = (repo / "README.md").read_text()
    out = tmp_path / "out"
    assert main(TINY + ["-o", str(out)]) == 0
    assert (repo / "docs" / "accuracy.md").read_text() == before
    assert (repo / "README.md").read_text() == readme
    assert "| `static` |" in (out / "readme_accuracy.md").read_text()
    text = (out / "accuracy.md").read_text()
    assert acc.BEGIN in text and "| static |" in text and "--quick" in text
    data = json.loads((out / "results.json").read_text())
    row = next(r for r in data["scenarios"] if r["estimator"] == "AHF" and r["dataset"] == "static")
    assert 0 < row["summary"]["total_rmse"] < 1.0
    assert data["cpu_s"] > 0 and len(data["load"]) == 3
    err = capsys.readouterr().err
    assert "CPU time" in err and "load average" in err


def test_update_docs_rewrites_only_the_measured_section(tmp_path, monkeypatch):
    repo = _fake_checkout(tmp_path)
    monkeypatch.setattr(bench, "_REPO", repo)
    assert main(TINY + ["-o", str(tmp_path / "out"), "--update-docs"]) == 0
    text = (repo / "docs" / "accuracy.md").read_text()
    assert text.startswith("# Accuracy\n\nintro\n\n") and text.endswith("\n\nnotes\n")
    assert "old numbers" not in text and "| static |" in text
    readme = (repo / "README.md").read_text()
    assert readme.startswith("# HMCS\n\n## Accuracy\n\n") and readme.endswith("\n\n## Speed\n")
    assert "old table" not in readme and "| `static` |" in readme


def test_missing_extras_fail_before_anything_is_computed(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "missing_extras", lambda peers, plots: (["vqf", "imufusion"] if peers else [])
                        + (["matplotlib"] if plots else []))

    def computed(*a, **k):
        raise AssertionError("computed before checking the extras")

    monkeypatch.setattr(acc, "check_peers", computed)
    monkeypatch.setattr(acc, "scenario_datasets", computed)
    out = tmp_path / "out"
    assert main(["bench", "accuracy", "--no-broad", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'pip install -e ".[bench]"' in err[0] and "matplotlib" in err[0] and "vqf" in err[0]
    assert "--no-peers --no-plots" in err[0]
    assert not out.exists()
    # peers only, or plots only, name just what is missing
    assert main(["bench", "accuracy", "--no-broad", "--no-peers", "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "matplotlib" in err and "vqf" not in err


def test_missing_extras_are_really_looked_up():
    assert bench.missing_extras(False, False) == []
    assert set(bench.missing_extras(True, True)) <= {"vqf", "imufusion", "matplotlib"}


@pytest.mark.parametrize("extra,msg", [
    (["--scenarios", "nope"], "unknown scenario 'nope'"),
    (["--broad", "/nonexistent/broad"], "no BROAD trials"),
    (["--loo", "--seed", "0", "--tuning-seeds", "0,1"], "overlap the report seeds"),
    (["--ahf", "gain"], "KEY=VALUE"),
    (["--duration", "5"], "at least 15 s"),
    (["--filters", "ahf,nope"], "unknown filter 'nope'"),
])
def test_bad_usage_is_one_line_and_exit_2(tmp_path, extra, msg, capsys):
    argv = [a for a in TINY if a != "--no-broad"] if "--broad" in extra else TINY
    assert main(argv + ["-o", str(tmp_path / "out")] + extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0] and err[0].startswith("hmcs bench accuracy: ")


def test_unwritable_output_folder_is_refused_before_computing(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(TINY + ["-o", str(blocker / "sub")]) == 2
    assert "cannot write to the output folder" in capsys.readouterr().err


def test_the_foreign_conditions_are_a_section_of_their_own(tmp_path, capsys):
    argv = [a for a in TINY if a != "--no-foreign"]
    assert main(argv + ["-o", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    section = out.split("### Conditions nobody tuned for", 1)[1].split("###", 1)[0]
    assert "Held out" in section and "| foreign_arm_200hz |" in section and "| arm_swing_25ut_dip0/forearm |" in section
    assert "AHF ahead of VQF on 0 of 0" in section  # no peers in this run: nothing to compare
    data = json.loads((tmp_path / "out" / "results.json").read_text())
    rows = {r["dataset"]: r for r in data["foreign"] if r["estimator"] == "AHF"}
    assert len(rows) == 14 and all(0 < r["summary"]["total_rmse"] < 30 for r in rows.values())
    assert not any(r["dataset"].startswith("foreign") for r in data["scenarios"])


def test_leave_one_out_table_smoke(tmp_path, capsys):
    argv = [a if a != "static" else "static,sudden" for a in TINY]
    assert main(argv + ["-o", str(tmp_path / "out"), "--loo"]) == 0
    out = capsys.readouterr().out
    assert "### Leave-one-out" in out and "| static | 1 |" in out and "| sudden | 1 |" in out
    assert "mean of 2 folds" in out
    data = json.loads((tmp_path / "out" / "results.json").read_text())
    assert {r["group"] for r in data["loo"]["rows"]} == {"static", "sudden"}


def test_the_tool_script_runs_the_same_command(tmp_path, capsys):
    import runpy
    import sys

    tool = Path(__file__).resolve().parents[1] / "tools" / "bench_accuracy.py"
    argv = sys.argv
    sys.argv = [str(tool)] + TINY[2:] + ["-o", str(tmp_path / "out")]
    try:
        with pytest.raises(SystemExit) as ex:
            runpy.run_path(str(tool), run_name="__main__")
    finally:
        sys.argv = argv
    assert ex.value.code == 0
    assert "| static |" in capsys.readouterr().out and (tmp_path / "out" / "results.json").exists()
