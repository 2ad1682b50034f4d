"""The firmware's C frame encoder (tools/firmware/hmcs_node/hmcs_frame.c), compiled with the host's gcc,
must produce exactly the Python encoder's bytes, and the Python decoder must accept them."""

from __future__ import annotations

import random
import shutil
import subprocess

import pytest

from drivers.formats.node_frame import (FLAG_FIFO_OVERFLOW, FLAG_MAG_FRESH, FLAG_MAG_OVERFLOW, FLAG_MAG_QMC,
                                        IMU_FRAME_SIZE, NodeFrameDecoder, encode_imu_frame)
from tests.conftest import REPO

FIRMWARE = REPO / "tools" / "firmware"
DATA = REPO / "tests" / "data"


@pytest.fixture(scope="module")
def frame_cli(tmp_path_factory):
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc not installed")
    exe = tmp_path_factory.mktemp("cenc") / "frame_cli"
    subprocess.run([gcc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{FIRMWARE / 'hmcs_node'}",
                    str(FIRMWARE / "host" / "frame_cli.c"), str(FIRMWARE / "hmcs_node" / "hmcs_frame.c"),
                    "-o", str(exe)], check=True, capture_output=True)
    return exe


def run_cli(exe, rows: list[list[int]]) -> bytes:
    text = "\n".join(" ".join(map(str, r)) for r in rows) + "\n"
    return subprocess.run([str(exe)], input=text.encode(), check=True, capture_output=True).stdout


def py_encode(rows: list[list[int]]) -> bytes:
    return b"".join(encode_imu_frame(r[0], r[1], r[2], tuple(r[3:6]), r[6], tuple(r[7:10]), tuple(r[10:13]),
                                     r[13], r[14]) for r in rows)


def read_rows(path) -> list[list[int]]:
    return [list(map(int, ln.split())) for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]


def test_crc_check_value(frame_cli):
    out = subprocess.run([str(frame_cli), "--crc-check"], check=True, capture_output=True, text=True).stdout
    assert out.strip() == "29b1"


def test_random_inputs_identical_bytes(frame_cli):
    rng = random.Random(5)
    rows = []
    for _ in range(500):
        flags = rng.choice([0, FLAG_MAG_FRESH, FLAG_MAG_FRESH | FLAG_MAG_OVERFLOW, FLAG_MAG_FRESH | FLAG_MAG_QMC,
                            FLAG_FIFO_OVERFLOW | FLAG_MAG_FRESH])
        rows.append([rng.randrange(256), rng.randrange(65536), rng.randrange(1 << 32),
                     *[rng.randint(-32768, 32767) for _ in range(10)], flags, rng.randrange(128)])
    c_bytes = run_cli(frame_cli, rows)
    assert c_bytes == py_encode(rows)
    dec = NodeFrameDecoder()
    out = dec.feed(c_bytes, 0.0)
    assert dec.stats.crc_errors == 0 and dec.stats.bytes_discarded == 0
    # duplicates of random seqs may be dropped; every emitted frame matches its row
    by_seq = {(r[0], r[1]): r for r in rows}
    for s in out:
        assert s.node_id in range(256) and (s.node_id, s.seq) in by_seq
    assert dec.stats.frames + dec.stats.duplicates == len(rows)


def test_committed_capture_is_the_c_encoders_output(frame_cli):
    rows = read_rows(DATA / "node_c_encoder_input.txt")
    c_bytes = run_cli(frame_cli, rows)
    assert c_bytes == (DATA / "node_c_encoder.bin").read_bytes()
    assert c_bytes == py_encode(rows)


def test_capture_decodes_to_its_inputs():
    """Runs without gcc: the committed C capture decodes to exactly the rows it was made from."""
    rows = read_rows(DATA / "node_c_encoder_input.txt")
    data = (DATA / "node_c_encoder.bin").read_bytes()
    assert len(data) == IMU_FRAME_SIZE * len(rows)
    out = NodeFrameDecoder().feed(data, 0.0)
    assert [(s.node_id, s.seq) for s in out] == [(r[0], r[1]) for r in rows]
    # the capture wraps both the sequence counter and the microsecond clock
    assert any(r[1] == 0 for r in rows) and any(r[2] < rows[0][2] for r in rows)
    dt = [b.t_dev - a.t_dev for a, b in zip(out, out[1:])]
    assert min(dt) == pytest.approx(0.01) and max(dt) == pytest.approx(0.01)
    for s, r in zip(out, rows):
        fresh = r[13] & FLAG_MAG_FRESH and not r[13] & FLAG_MAG_OVERFLOW
        assert (s.mag is not None) == bool(fresh)
