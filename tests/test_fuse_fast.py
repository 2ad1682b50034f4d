"""``hmcs fuse`` on the batch path with whole-column CSV I/O: the same output as the per-sample path,
cell for cell, for every filter and both I/O backends; and a clear one-line error for each bad input."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from hmcs_daemon import csv_columns, offline
from hmcs_daemon.cli.main import main
from hmcs_daemon.fusion import available
from hmcs_daemon.fusion import quaternion as Q

HEADER = "t,gx,gy,gz,ax,ay,az,mx,my,mz"
BACKENDS = ["compiled", "python"] if csv_columns.compiled() else ["python"]


@pytest.fixture(params=BACKENDS)
def io_backend(request, monkeypatch):
    """Run a test with the compiled CSV module and with its pure-Python twin."""
    if request.param == "python":
        monkeypatch.setattr(csv_columns, "_csv_accel", None)
    return request.param


def rough_log(n: int = 2500, seed: int = 4) -> str:
    """CSV text of a turning sensor with 6-axis rows, a magnet, a jolt, bad and missing timestamps,
    a comment, a blank line, an extra column and CRLF line ends on some rows."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01
    rates = np.stack((np.sin(0.9 * t), 0.5 * np.cos(0.4 * t), 0.7 * np.sin(0.3 * t)), axis=1)
    q = np.empty((n, 4))
    q[0] = Q.from_euler(0.3, -0.2, 1.0)
    for i in range(1, n):
        q[i] = Q.normalize(Q.multiply(q[i - 1], Q.from_rotation_vector(rates[i] * 0.01)))
    acc = Q.rotate_inverse(q, [0.0, 0.0, 9.81]) + rng.normal(0, 0.05, (n, 3))
    mag = Q.rotate_inverse(q, [0.0, 24.0, -41.0]) + rng.normal(0, 0.3, (n, 3))
    gyr = rates + rng.normal(0, 0.003, (n, 3)) + 0.005
    k = n // 10
    acc[4 * k:4 * k + 30] *= 1.7
    mag[5 * k:6 * k] += 25.0
    t[3 * k] = t[3 * k - 1]  # repeated timestamp
    t[7 * k] += 3.0  # gap, then backwards
    out = io.StringIO()
    out.write("# a logger's comment\n" + HEADER + ",temp\n")
    for i in range(n):
        cells = [f"{t[i]:.6f}" if i != 300 else ""] + [repr(float(x)) for x in gyr[i]]
        cells += [f"{x:.7g}" for x in acc[i]]
        cells += ["", "", ""] if i % 4 == 1 else [f"{x:.5f}" for x in mag[i]]
        cells.append("21.5")
        out.write(",".join(cells) + ("\r\n" if i % 97 == 0 else "\n"))
        if i == n // 2:
            out.write("\n# halfway\n")
    return out.getvalue()


def reference_output(src, filter_name: str, **kw) -> str:
    """What today's per-sample path writes (csv.writer over :func:`offline.fuse` rows)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerows(offline.fuse(offline.read_log(src), filter_name, **kw))
    return out.getvalue()


@pytest.mark.parametrize("name", available())
def test_batch_output_equals_per_sample_output(tmp_path, monkeypatch, io_backend, name):
    src = tmp_path / "in.csv"
    src.write_text(rough_log(1200 if name != "ahf" else 2500), newline="")
    monkeypatch.setattr(offline, "BLOCK_ROWS", 517)  # blocks that do not divide the rows
    dst = tmp_path / "out.csv"
    n = offline.fuse_file(src, dst, name)
    got = dst.read_text()
    assert n == len(got.splitlines()) - 1
    assert got == reference_output(src, name)


def test_paper_like_params_and_no_time_column(tmp_path, io_backend):
    text = rough_log(800).replace("\r\n", "\n")
    lines = [ln for ln in text.split("\n") if ln and not ln.startswith("#")]
    no_t = "\n".join(",".join(ln.split(",")[1:]) for ln in lines) + "\n"
    src = tmp_path / "in.csv"
    src.write_text(no_t)
    params = {"reject": False, "acc_tau": 0.0, "backend": "python"}
    dst = tmp_path / "out.csv"
    offline.fuse_file(src, dst, "ahf", rate=100.0, params=params)
    assert dst.read_text() == reference_output(src, "ahf", rate=100.0, params=params)


def test_fast_and_csv_readers_agree(tmp_path, monkeypatch):
    src = tmp_path / "in.csv"
    src.write_text(rough_log(1500), newline="")
    fast = offline.read_log(src)
    monkeypatch.setattr(csv_columns, "_csv_accel", None)
    slow = offline.read_log(src)
    for key in ("t", "gyr", "acc", "mag", "lines"):
        np.testing.assert_array_equal(getattr(fast, key), getattr(slow, key), err_msg=key)
    assert math.isnan(fast.t[300]) and np.isnan(fast.mag[1]).all() and fast.lines[0] == 3


def test_quoted_and_spaced_cells_take_the_csv_path(tmp_path):
    src = tmp_path / "in.csv"
    src.write_text(HEADER + '\n"0.0", 0 ,0,0,0,0,9.81,20,0,-40\n0.01,0,0,0,0,0,9.81,20,0,-40\n')
    log = offline.read_log(src)
    assert len(log) == 2 and log.t[0] == 0.0 and log.acc[1, 2] == 9.81


def test_utf8_bom_is_stripped(tmp_path, capsys):
    plain = tmp_path / "plain.csv"
    plain.write_text(rough_log(300))
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    assert main(["fuse", str(bom), "-o", str(tmp_path / "a.csv"), "-q"]) == 0
    assert main(["fuse", str(plain), "-o", str(tmp_path / "b.csv"), "-q"]) == 0
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert "no sample rate" not in capsys.readouterr().err


def _one_line_error(capsys, argv, code=1):
    assert main(argv) == code
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


@pytest.mark.parametrize("column", ["gx", "temp"])
def test_ten_megabyte_field_is_a_one_line_error(tmp_path, capsys, io_backend, column):
    src = tmp_path / "big.csv"
    big = "1" * (10 * 1024 * 1024)
    row = ["0.02", "0", "0", "0", "0", "0", "9.81", "20", "0", "-40", "1"]
    row[1 if column == "gx" else 10] = big
    src.write_text(HEADER + ",temp\n0.01,0,0,0,0,0,9.81,20,0,-40,1\n" + ",".join(row) + "\n")
    err = _one_line_error(capsys, ["fuse", str(src), "-o", str(tmp_path / "o.csv")])
    assert f"{src}:3" in err and "field" in err and len(err) < 300
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.parametrize("row, message", [
    ("0.01,0,0,0,0,0,9.81,20,0", "expected 10 columns, got 9"),
    ("0.01,0,0,0,0,0,9.81,20,0,-40,7", "expected 10 columns, got 11"),
])
def test_ragged_line_is_a_one_line_error(tmp_path, capsys, io_backend, row, message):
    src = tmp_path / "ragged.csv"
    src.write_text(HEADER + "\n0,0,0,0,0,0,9.81,20,0,-40\n" + row + "\n0.02,0,0,0,0,0,9.81,20,0,-40\n")
    err = _one_line_error(capsys, ["fuse", str(src), "-o", str(tmp_path / "o.csv")])
    assert f"{src}:3" in err and message in err


def test_trailing_empty_fields_are_accepted(tmp_path):
    src = tmp_path / "trailing.csv"
    src.write_text(HEADER + "\n0,0,0,0,0,0,9.81,20,0,-40,\n0.01,0,0,0,0,0,9.81,20,0,-40,,\n")
    assert len(offline.read_log(src)) == 2


@pytest.mark.parametrize("content, message", [
    (b"", "empty file"),
    (b"\xef\xbb\xbf", "empty file"),
    (b"# only a comment\n\n", "empty file"),
    (b"t,gx,gy,gz\x00,ax,ay,az\n0,0,0,0,0,0,9.81\n", ":1: header lacks column(s) gz"),
    (HEADER.encode() + b"\n0,0,0,0,0,0,9.81,20,0,-40\n0,0\x00,0,0,0,0,9.81,20,0,-40\n", ":3: column 'gx' is not a number"),
    (b"t,gx,gy,gz,ax,ay," + b"a" * 200000 + b"\n", ":1: field larger than field limit"),
    (HEADER.encode() + b"\n0,0,0,0,0,0,9.81,20\xff,0,-40\n", ":2: byte 48: not UTF-8"),
    (HEADER.encode() + b"\n0,0,0,0,0,0,9.81,2x0,0,-40\n", "column 'mx' is not a number"),
    (HEADER.encode() + b"\n0,0,0,0,0,0,9.81,20,0,-40\n0.01,0,,0,0,0,9.81,20,0,-40\n", "line"),
])
def test_bad_files_are_one_line_errors(tmp_path, capsys, io_backend, content, message):
    src = tmp_path / "bad.csv"
    src.write_bytes(content)
    err = _one_line_error(capsys, ["fuse", str(src), "-o", str(tmp_path / "o.csv")])
    assert str(src) in err and (message in err or (message == "line" and f"{src}:3: column 'gy' is empty" in err))


def test_progress_is_shown_per_block(tmp_path, capsys, monkeypatch):
    from hmcs_daemon.cli import fuse as fuse_cli
    monkeypatch.setattr(fuse_cli, "_PROGRESS_ROWS", 100)
    monkeypatch.setattr(offline, "BLOCK_ROWS", 256)
    src = tmp_path / "in.csv"
    src.write_text(rough_log(1000))
    assert main(["fuse", str(src), "-o", str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert "256/1000 rows" in err and "1000/1000 rows" in err


# ---- the column codecs against Python itself ------------------------------------------------------

def _hard_floats(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.concatenate([
        rng.normal(size=20000) * 10.0 ** rng.integers(-25, 30, 20000),
        rng.uniform(-180, 180, 20000),
        rng.integers(-10**9, 10**9, 5000) / 1e6,  # many exact ties at 6 decimals and 9 digits
        rng.integers(-10**10, 10**10, 5000) / 2.0,
        np.frombuffer(rng.bytes(8 * 5000), dtype=np.float64),
        [0.0, -0.0, np.nan, -np.nan, np.inf, -np.inf, 5e-324, 1.7976931348623157e308, 123456789.5,
         999999999.5, 9999999995.0, 1e-5, 1e-4, -1e-9, 179.9999995, -0.0000005, 1e16, 0.5, 2.5],
    ])
    return x


@pytest.mark.parametrize("kind, spec", [("g", ".9g"), ("f", ".6f")])
def test_format_table_is_pythons_format(io_backend, kind, spec):
    x = _hard_floats(1)
    got = csv_columns.format_table([x], kind).decode("ascii").split("\n")
    assert got[-1] == "" and got[:-1] == [format(float(v), spec) for v in x]


def test_format_table_kinds_and_rows(io_backend):
    i = np.array([0, -1, 4095, -(2**63), 2**63 - 1])
    b = np.array([True, False, True, False, True])
    v = np.array([np.nan, 1.5, -2.0, 1e-7, np.nan])
    assert csv_columns.format_table([i, b, v], "ibv") == (
        b"0,1,\n-1,0,1.5\n4095,1,-2\n-9223372036854775808,0,1e-07\n9223372036854775807,1,\n")
    with pytest.raises(ValueError, match="kind"):
        csv_columns.format_table([i], "x")


def _python_rows(columns, kinds) -> bytes:
    """The text of a table cell by cell with Python's own formatting (what the output promises)."""
    def cell(x, k):
        if k == "b":
            return "1" if x else "0"
        if k == "i":
            return str(int(x))
        if k == "v" and x != x:
            return ""
        return format(float(x), ".6f" if k == "f" else ".9g")
    return "".join(",".join(cell(x, k) for x, k in zip(row, kinds)) + "\n"
                   for row in zip(*(c.tolist() for c in columns))).encode("ascii")


def test_format_into_reuses_one_buffer_and_is_pythons_text(io_backend):
    """Blocks of a wide table (strided columns, every kind, edge values: NaN, inf, -0.0, 1e-300,
    subnormals, huge values whose '.6f' text is 300 digits long, whole numbers near 1e9) written one
    after the other into one buffer, longer blocks first: each is Python's text, cell for cell."""
    rng = np.random.default_rng(5)
    x = _hard_floats(3)
    edge = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e-300, -1e-300, 5e-324, 1e300, -1.5e308,
                     999999999.0, -999999999.0, 1e9, 4294967296.0, 1.0, -2.0, 123456789.0, 1e-13, 1e30])
    table = np.resize(rng.permutation(np.concatenate([x, np.tile(edge, 200)])), 300_000)
    kinds = "gggggfffggggggggvvvbbbbbbbbbbbbbbvvvggi" + "fgv"
    buf = bytearray()
    at = 0
    for rows in (2500, 61, 700, 1):
        wide = table[at:at + rows * 2 * len(kinds)].reshape(rows, 2 * len(kinds))[:, ::2]  # strided columns
        at += rows * 2 * len(kinds)
        cols = []
        for j, k in enumerate(kinds):
            c = wide[:, j]
            if k == "b":
                c = c > 0
            elif k == "i":
                c = np.nan_to_num(c, posinf=0, neginf=0).clip(-1e18, 1e18).astype(np.int64)
            cols.append(c)
        cols[-3][0] = 1e300  # a row far longer than the writer's room for a row
        n = csv_columns.format_into(buf, cols, kinds)
        want = _python_rows(cols, kinds)
        assert n == len(want) and bytes(buf[:n]) == want
        assert csv_columns.format_table(cols, kinds) == want
    assert len(buf) >= 2500 * len(kinds) * 2  # grown once for the longest block, never shrunk


@pytest.mark.skipif(not csv_columns.compiled(), reason="compiled CSV module not built")
def test_parse_table_is_pythons_float():
    x = _hard_floats(2)
    x = x[np.isfinite(x)]
    cells = [repr(float(v)) for v in x] + [format(float(v), ".9g") for v in x] + [
        "0", "-0", "+1", "1.", " .5 ", "1e5", "1E-5", "-inf", "Infinity", "nan", "-NaN", "0001.2300",
        "1234567890123456789012345", "0.000000000000000000000000001234", "1e400", "-1e-400", "4.9e-324"]
    data = "\n".join(f"{c},x" for c in cells).encode()
    (values,), first_empty, lines = csv_columns.parse_table(data, 2, (0,), 7)
    want = np.array([float(c) for c in cells])
    assert first_empty.tolist() == [-1] and lines[0] == 7 and lines[-1] == 7 + len(cells) - 1
    np.testing.assert_array_equal(values, want)
    np.testing.assert_array_equal(np.signbit(values), np.signbit(want))
    for bad in (b"1_0,2", b"0x1p3,2", b"1e,2", b'"1",2', b"1,2,3", b"abc,2", b"1\r2,3", b"1.2.3,4",
                b"--1,2", b"nanx,1", b"infinit,1", b".,1", b"\xc3\xa91,2"):
        assert csv_columns.parse_table(bad, 2, (0, 1), 1) is None, bad


@pytest.mark.skipif(not csv_columns.compiled(), reason="compiled CSV module not built")
def test_parse_table_skips_blank_and_comment_lines_in_one_pass():
    """Blank lines (also with more commas than fields), comments after spaces, CRLF, spaces around
    numbers: read on the fast path, grouped as asked, with the first empty cell of each field."""
    data = (b"junk header line\n"
            b" 1 , 2 ,x\n"
            b",,,,,,\n"
            b"  # a comment, with, commas\n"
            b"\t\n"
            b"3,,y\r\n"
            b"  ,  ,  \n"
            b"-0.0,inf,\n"
            b"5,6,z")
    got = csv_columns.parse_table(data, 3, (0, 1), 10, start=data.index(b"\n") + 1, widths=[2])
    assert got is not None
    (values,), first_empty, lines = got
    assert values.shape == (4, 2) and values.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(values, [[1.0, 2.0], [3.0, np.nan], [-0.0, np.inf], [5.0, 6.0]])
    assert np.signbit(values[2, 0])
    assert lines.tolist() == [10, 14, 16, 17] and first_empty.tolist() == [-1, 1]
    for bad in (b"1,2\n,,,x\n", b"1,2\n# fine\n#\x00\n", b"1,2\n1,2,3\n"):
        assert csv_columns.parse_table(bad, 2, (0, 1), 1) is None, bad


# ---- the fast reader against the csv module on mutated files ---------------------------------------

_PIECES = [",", "\n", "\r", "\r\n", '"', " ", "\t", "#", "e", "-", "+", ".", "x", "_", "\x00", "nan", "inf",
           "1", "0", "9", "é", ",,", "\n\n", "1e400"]


def _outcome(path, monkeypatch, fast: bool):
    if not fast:
        monkeypatch.setattr(csv_columns, "_csv_accel", None)
    try:
        log = offline.read_log(path)
        return ("ok", None if log.t is None else log.t.tobytes(), log.gyr.tobytes(), log.acc.tobytes(),
                log.mag.tobytes(), log.lines.tolist())
    except offline.FormatError as err:
        return ("error", str(err))
    finally:
        monkeypatch.undo()


@pytest.mark.skipif(not csv_columns.compiled(), reason="compiled CSV module not built")
def test_fast_reader_matches_the_csv_reader_on_mutated_files(tmp_path, monkeypatch):
    """Random edits of a valid file (seeded): the compiled reader gives the same values, or the same
    error message, as the csv module does."""
    rng = np.random.default_rng(11)
    base = (HEADER + ",note\n" + "".join(
        f"{i * 0.01:.2f},0.{i},-0.2,1e-3,0,0.5,9.8{i},{'' if i % 3 == 1 else '20'},{'' if i % 3 == 1 else '1.5'},"
        f"{'' if i % 3 == 1 else '-40'},ok\n" for i in range(8)))
    src = tmp_path / "m.csv"
    differ = []
    for trial in range(400):
        text = base
        for _ in range(int(rng.integers(1, 4))):
            at = int(rng.integers(0, len(text) + 1))
            op = rng.integers(0, 3)
            if op == 0:
                text = text[:at] + _PIECES[int(rng.integers(len(_PIECES)))] + text[at:]
            elif op == 1:
                text = text[:at] + text[at + 1:]
            else:
                text = text[:at] + text[at:at + int(rng.integers(1, 6))] + text[at:]
        src.write_bytes(text.encode("utf-8"))
        fast, slow = _outcome(src, monkeypatch, True), _outcome(src, monkeypatch, False)
        if fast != slow:
            differ.append((trial, text, fast, slow))
    assert not differ, differ[:2]
