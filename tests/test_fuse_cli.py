"""``hmcs fuse`` and the offline library behind it."""

from __future__ import annotations

import csv
import importlib
import math

import numpy as np
import pytest

from hmcs_daemon import offline
from hmcs_daemon.cli import fuse as fuse_cli
from hmcs_daemon.cli.main import main
from hmcs_daemon.fusion import available
from hmcs_daemon.fusion.base import filter_class
from hmcs_daemon.fusion import quaternion as Q

FIELD = 50.0 * np.array([0.0, math.cos(math.radians(60.0)), -math.sin(math.radians(60.0))])
Q0 = Q.from_euler(math.radians(10.0), math.radians(-20.0), math.radians(30.0))


def write_log(path, n=300, rate=100.0, with_t=True, six_axis_every=0, extra_col=False):
    acc = Q.rotate_inverse(Q0, [0.0, 0.0, 9.81])
    mag = Q.rotate_inverse(Q0, FIELD)
    cols = (["t"] if with_t else []) + ["gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz"]
    if extra_col:
        cols.insert(1, "temp")
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in range(n):
            row = ([f"{i / rate:.6f}"] if with_t else []) + ["0", "0", "0"] + [repr(float(x)) for x in acc]
            if six_axis_every and i % six_axis_every == 1:
                row += ["", "", ""]
            else:
                row += [repr(float(x)) for x in mag]
            if extra_col:
                row.insert(1, "25.0")
            w.writerow(row)
    return path


def read_out(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def test_fuses_a_log_to_orientation_and_internals(tmp_path, capsys):
    src = write_log(tmp_path / "in.csv", six_axis_every=5, extra_col=True)
    dst = tmp_path / "out.csv"
    assert main(["fuse", str(src), "-o", str(dst), "--filter", "ahf"]) == 0
    header, rows = read_out(dst)
    assert header[:8] == ["t", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw"]
    for name in ("lambda", "acc_error", "mag_error", "bias_x", "bias_z", "acc_rejected", "mag_rejected", "flags"):
        assert name in header
    assert len(rows) == 300
    last = np.array(rows[-1][:8], dtype=float)
    assert math.degrees(Q.angle_between(last[1:5], Q0)) < 0.5
    np.testing.assert_allclose(last[5:8], [10.0, -20.0, 30.0], atol=0.5)
    assert float(rows[-1][header.index("t")]) == pytest.approx(2.99)
    assert "300 rows" in capsys.readouterr().out
    missing = header.index("mag_missing")
    assert rows[1][missing] == "1" and rows[2][missing] == "0"


def test_rate_without_time_column(tmp_path):
    src = write_log(tmp_path / "in.csv", with_t=False)
    dst = tmp_path / "out.csv"
    assert main(["fuse", str(src), "-o", str(dst), "--rate", "50"]) == 0
    _, rows = read_out(dst)
    assert float(rows[10][0]) == pytest.approx(0.2)


def test_no_time_and_no_rate_is_an_error(tmp_path, capsys):
    src = write_log(tmp_path / "in.csv", with_t=False)
    assert main(["fuse", str(src), "-o", str(tmp_path / "out.csv")]) == 2
    assert "--rate" in capsys.readouterr().err


def test_rate_is_estimated_from_t():
    log = offline.Log(t=np.arange(10) / 200.0, gyr=np.zeros((10, 3)), acc=np.zeros((10, 3)),
                      mag=np.full((10, 3), np.nan), lines=np.arange(10))
    assert offline.nominal_rate(log, None) == pytest.approx(200.0)
    assert offline.nominal_rate(log, 50.0) == 50.0
    dt = offline.time_steps(log)
    assert math.isnan(dt[0]) and dt[1] == pytest.approx(0.005)


@pytest.mark.parametrize("bad, message", [
    ("0.1,0,0,abc,0,0,9.8,1,2,3", "column 'gz' is not a number"),
    ("0.1,0,0,0,0,0,9.8,1,,3", "mx,my,mz must be all given or all empty"),
    ("0.1,0,0,0,0,0", "expected 10 columns"),
    ("0.1,0,0,0,,0,9.8,1,2,3", "column 'ax' is empty"),
])
def test_malformed_rows_name_file_and_line(tmp_path, capsys, bad, message):
    src = tmp_path / "bad.csv"
    src.write_text("t,gx,gy,gz,ax,ay,az,mx,my,mz\n# a comment\n0,0,0,0,0,0,9.8,1,2,3\n" + bad + "\n")
    assert main(["fuse", str(src), "-o", str(tmp_path / "out.csv")]) == 1
    err = capsys.readouterr().err
    assert f"{src}:4" in err and message in err


def test_missing_header_columns(tmp_path, capsys):
    src = tmp_path / "bad.csv"
    src.write_text("t,gx,gy,ax,ay,az\n0,0,0,0,0,9.8\n")
    assert main(["fuse", str(src), "-o", str(tmp_path / "out.csv")]) == 1
    err = capsys.readouterr().err
    assert f"{src}:1" in err and "gz" in err


def test_unknown_filter_and_bad_params(tmp_path, capsys):
    src = write_log(tmp_path / "in.csv", n=5)
    assert main(["fuse", str(src), "-o", str(tmp_path / "o.csv"), "--filter", "kalman9000"]) == 2
    assert "kalman9000" in capsys.readouterr().err
    assert main(["fuse", str(src), "-o", str(tmp_path / "o.csv"), "--param", "gain=-1"]) == 2
    assert "gain" in capsys.readouterr().err
    assert main(["fuse", str(src), "-o", str(tmp_path / "o.csv"), "--param", "gain"]) == 2


def test_params_reach_the_filter(tmp_path):
    src = write_log(tmp_path / "in.csv", n=50)
    dst = tmp_path / "o.csv"
    assert main(["fuse", str(src), "-o", str(dst), "--param", "lambda_max=1.5", "--param", "reject=false",
                 "--param", "backend=python"]) == 0
    header, rows = read_out(dst)
    assert float(rows[0][header.index("lambda")]) == 1.5


def _importable(name):
    try:
        filter_class(name)
    except (ImportError, AttributeError):
        return False
    return True


@pytest.mark.parametrize("name", available())
def test_every_registered_filter_runs(tmp_path, name):
    if not _importable(name):
        pytest.skip(f"filter {name!r} not implemented yet")
    src = write_log(tmp_path / "in.csv", n=400)
    dst = tmp_path / "o.csv"
    assert main(["fuse", str(src), "-o", str(dst), "--filter", name, "-q"]) == 0
    header, rows = read_out(dst)
    assert len(rows) == 400 and header[:8] == list(offline.OUTPUT_HEAD)
    q = np.array(rows[-1][1:5], dtype=float)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-6


def test_progress_bar_on_long_files(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(fuse_cli, "_PROGRESS_ROWS", 100)
    src = write_log(tmp_path / "in.csv", n=150)
    assert main(["fuse", str(src), "-o", str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert "150/150 rows" in err and "#" in err
    assert main(["fuse", str(src), "-o", str(tmp_path / "o.csv"), "-q"]) == 0
    assert capsys.readouterr().err == ""


def test_library_progress_and_empty_file(tmp_path):
    src = write_log(tmp_path / "in.csv", n=10)
    calls = []
    n = offline.fuse_file(src, tmp_path / "o.csv", progress=lambda d, t: calls.append((d, t)))
    assert n == 10 and calls[-1] == (10, 10)
    empty = tmp_path / "empty.csv"
    empty.write_text("t,gx,gy,gz,ax,ay,az\n")
    assert offline.fuse_file(empty, tmp_path / "e.csv", rate=100.0) == 0
    assert read_out(tmp_path / "e.csv")[0] == list(offline.OUTPUT_HEAD)
    with pytest.raises(offline.FormatError, match="empty file"):
        (tmp_path / "nothing.csv").write_text("")
        offline.read_log(tmp_path / "nothing.csv")


def test_cli_module_is_thin():
    mod = importlib.import_module("hmcs_daemon.cli.fuse")
    assert mod.HELP and callable(mod.add_arguments) and callable(mod.run)
