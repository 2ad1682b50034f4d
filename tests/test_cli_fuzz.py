"""A seeded fuzz run over the command line's inputs: configs (``hmcs run``), dumps and raw text logs
(``hmcs replay``) and CSVs (``hmcs fuse``), each mutated at random (bit flips, cut and repeated
stretches, extreme numbers, control characters, huge values). Whatever the input, the command ends
with exit 0, or exit 1 or 2 with one error line and no traceback. Bounded in time (about 25 s of
cases; the seed and every failing input are printed)."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import random
import time
from pathlib import Path

import pytest

from hmcs_daemon.cli.main import main
from tests.conftest import REPO

BUDGET_S = float(os.environ.get("HMCS_FUZZ_SECONDS", "25"))
SEED = int(os.environ.get("HMCS_FUZZ_SEED", "20261217"))

CONFIG = """title = "fuzz"
[filter]
name = "ahf"
sample_rate = 100.0
[[nodes]]
name = "a"
transport = "/dev/ttyHMCS_fuzz"
format = "hmcs"
node_id = 1
axis_remap = "x,-y,-z"
[nodes.ranges]
gyro_dps = 2000
accel_g = 4
mag_gain = 1
[outputs.rerun]
mode = "off"
[outputs.csv]
dir = "csv"
[daemon]
watchdog_s = 1.0
queue_size = 64
backoff_initial_s = 0.1
backoff_max_s = 0.2
gap_reset_s = 1.0
status_period_s = 0.1
"""

EXTREMES = ["1e308", "-1e308", "nan", "inf", "0", "-1", "99999999999999999999999", "1e-300", '""', '"\\u0000"',
            "[]", "{}", "true", '"x"', "[[1]]", '"' + "z" * 5000 + '"']


def mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 6)):
        kind = rng.randrange(6)
        if not b:
            b += bytes([rng.randrange(256)])
            continue
        i = rng.randrange(len(b))
        if kind == 0:  # bit flip
            b[i] ^= 1 << rng.randrange(8)
        elif kind == 1:  # cut here
            del b[i:]
        elif kind == 2:  # delete a stretch
            del b[i:i + rng.randint(1, 64)]
        elif kind == 3:  # repeat a stretch
            j = min(len(b), i + rng.randint(1, 200))
            b[i:i] = b[i:j] * rng.randint(1, 3)
        elif kind == 4:  # random bytes
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        else:  # a 4-byte field set to an extreme
            b[i:i + 4] = rng.choice([b"\xff\xff\xff\xff", b"\x00\x00\x00\x00", b"\x7f\xff\xff\xff"])
    return bytes(b)


def mutate_config(rng: random.Random) -> str:
    lines = CONFIG.splitlines()
    for _ in range(rng.randint(1, 3)):
        i = rng.randrange(len(lines))
        kind = rng.randrange(5)
        if kind == 0 and "=" in lines[i]:
            key = lines[i].partition("=")[0]
            lines[i] = f"{key}= {rng.choice(EXTREMES)}"
        elif kind == 1:
            del lines[i]
        elif kind == 2:
            lines.insert(i, rng.choice(["[nodes]", "[[nodes]]", "x = 1", "[daemon]", "fusion_threads = 3",
                                        "shared_io = false", "[outputs.recorder]", 'transport = "sim://a"']))
        else:
            return mutate_bytes(rng, "\n".join(lines).encode()).decode("utf-8", "replace")
    return "\n".join(lines) + "\n"


#: command-line values: extremes, and ordinary ones that keep every run short
ARG_VALUES = ["-1", "0", "nan", "inf", "-inf", "1e308", "1e-300", "", "\x01", "x" * 3000, "15", "100", "2",
              "rerun+http://127.0.0.1:0/proxy", "rerun+http://[::1/", "/proc/x.rrd", "out.rrd", "/dev/full", "a=b",
              "upper_arm=+q", "--", "-v"]


def fuzz_argv(rng: random.Random) -> list[str]:
    """A command line with random option values; every run it can start is bounded (``--duration``)."""
    v = lambda: rng.choice(ARG_VALUES)  # noqa: E731
    kind = rng.randrange(4)
    if kind == 0:
        return ["simulate", rng.choice(["static", "six_pose", "tumble", "nope"]), "-o", "sim",
                rng.choice(["--duration", "--rate", "--seed"]), v()]
    if kind == 1:
        return ["run", "--no-rerun" if rng.random() < 0.5 else "--save", *([] if rng.random() < 0.5 else [v()]),
                "--no-status", "--duration", "0.3", rng.choice(["--csv", "--record", "--connect"]), v()]
    if kind == 2:
        return ["replay", v(), "--no-rerun", "--no-status", "--duration", "1", rng.choice(["--speed", "--format"]),
                v()]
    return ["calibrate", rng.choice(["gyro", "accel", "mag"]), v(), "--node", v(),
            rng.choice(["--start", "--end", "--gyro-dps", "--accel-g", "--mag-gain", "--node-id"]), v()]


def run_cli(argv: list[str], cwd: Path) -> tuple[int, str]:
    """``main(argv)`` in ``cwd`` with stderr captured; an exception escaping it is a failure (argparse's
    own rejection, SystemExit 2 with its usage line, is an exit code like any other)."""
    err = io.StringIO()
    old = os.getcwd()
    os.chdir(cwd)
    root = logging.getLogger()
    handlers = root.handlers[:]
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
    finally:
        os.chdir(old)
        root.handlers[:] = handlers
    return code, err.getvalue()


def check(code: int, err: str, what: str) -> None:
    assert "Traceback" not in err, f"{what}: traceback\n{err[-3000:]}"
    assert code in (0, 1, 2), f"{what}: exit {code}\n{err[-2000:]}"
    if code:
        errors = [ln for ln in err.splitlines() if ln.startswith("hmcs") and "error:" in ln]
        assert len(errors) == 1, f"{what}: exit {code} with {len(errors)} error lines\n{err[-2000:]}"


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """Valid inputs to mutate: a simulated dump, an i2cdevlib log, a fuse CSV."""
    from hmcs_daemon.simulator import simulate
    from hmcs_daemon.simulator.recording import write_recording

    d = tmp_path_factory.mktemp("corpus")
    paths = write_recording(simulate("static", duration=15.0, seed=5), d)
    node = next(iter(paths))
    dump = Path(paths[node]["dump"]).read_bytes()[:30_000]
    csv = b"\n".join(Path(paths[node]["csv"]).read_bytes().splitlines()[:400]) + b"\n"
    log = (REPO / "tests" / "data" / "i2cdevlib_raw.bin").read_bytes()
    return {"dump": dump, "csv": csv, "log": log}


@pytest.mark.slow
def test_fuzzed_inputs_never_end_in_a_traceback(tmp_path, corpus):
    rng = random.Random(SEED)
    deadline = time.monotonic() + BUDGET_S  # bounds the run's length; nothing is asserted about time
    counts = {"config": 0, "dump": 0, "log": 0, "csv": 0, "args": 0}
    codes: dict[int, int] = {}
    case = 0
    while time.monotonic() < deadline:
        case += 1
        work = tmp_path / f"case{case}"
        work.mkdir()
        kind = ("config", "dump", "log", "csv", "args")[case % 5]
        if kind == "args":
            argv = fuzz_argv(rng)
        elif kind == "config":
            (work / "c.toml").write_text(mutate_config(rng), encoding="utf-8", errors="replace")
            argv = ["run", "c.toml", "--no-rerun", "--no-status", "--duration", "0.3"]
        elif kind == "dump":
            (work / "n.dump").write_bytes(mutate_bytes(rng, corpus["dump"]))
            argv = ["replay", "n.dump", "--no-rerun", "--no-status", "--csv", "out"]
        elif kind == "log":
            (work / "n.txt").write_bytes(mutate_bytes(rng, corpus["log"]))
            argv = ["replay", "n.txt", "--format", rng.choice(["i2cdevlib", "csv", "witmotion"]), "--no-rerun",
                    "--no-status"]
        else:
            (work / "in.csv").write_bytes(mutate_bytes(rng, corpus["csv"]))
            argv = ["fuse", "in.csv", "-o", "out.csv", "-q"]
        code, err = run_cli(argv, work)
        check(code, err, f"seed {SEED} case {case} ({kind}: {work})")
        counts[kind] += 1
        codes[code] = codes.get(code, 0) + 1
    print(f"fuzz seed {SEED}: {case} cases {counts}, exit codes {codes}")
    assert min(counts.values()) >= 1  # every kind of input was tried
