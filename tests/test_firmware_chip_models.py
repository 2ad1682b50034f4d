"""The C chip models the firmware runs against (tools/firmware/chips/hmcs_chips.c, used by host/sim and
by the simavr harness) answer as the Python fakes (drivers/fakes) do: one random script of register
reads, writes and waits, run on both, gives the same bytes, byte for byte."""

from __future__ import annotations

import random
import shutil
import subprocess

import pytest

from drivers.fakes.bus import FakeClock, FakeI2CBus
from drivers.fakes.hmc5883l import FakeHMC5883L
from drivers.fakes.mpu6050 import FakeMPU6050
from drivers.fakes.qmc5883l import FakeQMC5883L
from tests.conftest import REPO

CHIPS = REPO / "tools" / "firmware" / "chips"
MPU, HMC, QMC = 0x68, 0x1E, 0x0D


@pytest.fixture(scope="module")
def chips_cli(tmp_path_factory):
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc not installed")
    exe = tmp_path_factory.mktemp("chips") / "chips_cli"
    subprocess.run([gcc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{CHIPS}", str(CHIPS / "chips_cli.c"),
                    str(CHIPS / "hmcs_chips.c"), "-o", str(exe)], check=True, capture_output=True)
    return exe


# the data formulas of chips_cli.c
def _mpu_rows():
    k = 0
    while True:
        v = [(k * 7919 + i * 104729) % 65536 - 32768 for i in range(7)]
        yield (v[0], v[1], v[2]), (v[4], v[5], v[6]), v[3]
        k += 1


def _mag_rows(span: int):
    m = 0
    while True:
        yield tuple((m * 7919 + i * 104729) % span - span // 2 for i in range(3))
        m += 1


def run_python(script: list[str], mag: str, who: int) -> list[str]:
    clock = FakeClock(start=0.0)
    aux = []
    if mag == "hmc":
        aux = [FakeHMC5883L(source=_mag_rows(5000), units="counts", clock=clock)]
    elif mag == "qmc":
        aux = [FakeQMC5883L(source=_mag_rows(80000), units="counts", clock=clock)]
    bus = FakeI2CBus([FakeMPU6050(who_am_i=who, source=_mpu_rows(), units="counts", aux=aux, clock=clock)])
    out = []
    for line in script:
        op, *args = line.split()
        v = [int(a, 0) for a in args]
        try:
            if op == "t":
                clock.now = v[0] / 1e9
                continue
            if op == "w":
                bus.write_i2c_block_data(v[0], v[1], v[2:])
                out.append("ok")
            else:
                out.append(" ".join(f"{b:02x}" for b in bus.read_i2c_block_data(v[0], v[1], v[2])))
        except OSError:
            out.append("nak")
    return out


def make_script(mag: str, seed: int) -> list[str]:
    """A node's life: probe, reset (reads and an ignored write while it lasts), configure, then 2 s of
    reads at random instants, with partial reads, wraps, writes to read-only registers, rate changes,
    an HMC single measurement and a QMC soft reset."""
    r = random.Random(seed)
    t = 0
    s: list[str] = []

    def at(dt_us: float) -> None:
        nonlocal t
        t += int(dt_us * 1000) + r.randint(1, 999)  # never on a sample instant
        s.append(f"t {t}")

    s += [f"r {MPU:#x} 0x75 1", f"r {MPU:#x} 0x6b 1", f"r {HMC:#x} 0x0a 3", f"w {MPU:#x} 0x6b 0x80"]
    for _ in range(4):
        at(6000)
        s += [f"r {MPU:#x} 0x6b 1", f"w {MPU:#x} 0x19 0x05", f"r {MPU:#x} 0x19 1"]
    at(1000)
    s += [f"w {MPU:#x} 0x6b 0x01", f"w {MPU:#x} 0x1a 0x03", f"w {MPU:#x} 0x19 0x09", f"w {MPU:#x} 0x1b 0x18 0x10",
          f"w {MPU:#x} 0x6a 0x00", f"r {HMC:#x} 0x0a 3", f"w {MPU:#x} 0x37 0x02", f"w {MPU:#x} 0x38 0x01",
          f"r {MPU:#x} 0x37 2"]
    if mag == "hmc":
        s += [f"r {HMC:#x} 0x0a 3", f"w {HMC:#x} 0x00 0x18 0x20 0x00", f"r {HMC:#x} 0x00 3"]
        reads = [f"r {HMC:#x} 0x09 1", f"r {HMC:#x} 0x03 6", f"r {HMC:#x} 0x03 2", f"r {HMC:#x} 0x07 4",
                 f"r {HMC:#x} 0x09 1", f"w {HMC:#x} 0x09 0x55", f"r {HMC:#x} 0x0b 3"]
    elif mag == "qmc":
        s += [f"r {QMC:#x} 0x0d 1", f"r {QMC:#x} 0x00 1", f"r {QMC:#x} 0x0c 2", f"w {QMC:#x} 0x0b 0x01",
              f"w {QMC:#x} 0x09 0x19"]
        reads = [f"r {QMC:#x} 0x06 1", f"r {QMC:#x} 0x00 6", f"r {QMC:#x} 0x00 9", f"r {QMC:#x} 0x04 3",
                 f"w {QMC:#x} 0x06 0x00", f"r {QMC:#x} 0x09 2"]
    else:
        s += [f"r {HMC:#x} 0x0a 3", f"r {QMC:#x} 0x00 1"]
        reads = [f"r {QMC:#x} 0x0d 1"]
    mpu_reads = [f"r {MPU:#x} 0x3a 1", f"r {MPU:#x} 0x3b 14", f"r {MPU:#x} 0x3a 15", f"r {MPU:#x} 0x3f 4",
                 f"w {MPU:#x} 0x3b 0x12", f"r {MPU:#x} 0x6a 2", f"r {MPU:#x} 0x75 1"]
    for i in range(400):
        at(r.uniform(300, 9000))  # under one magnetometer period: the fakes call their sources alike
        s += r.sample(mpu_reads, 2) + [r.choice(reads), reads[0]]
        if i == 150:
            s.append(f"w {MPU:#x} 0x19 0x04")       # 200 Hz
        if i == 250:
            s.append(f"w {MPU:#x} 0x19 0x09")
        if i == 200 and mag == "hmc":
            s += [f"w {HMC:#x} 0x02 0x01"]          # single measurement, then idle
        if i == 230 and mag == "hmc":
            s += [f"r {HMC:#x} 0x02 1", f"w {HMC:#x} 0x02 0x00"]
        if i == 300 and mag == "qmc":
            s += [f"w {QMC:#x} 0x0a 0x40", f"r {QMC:#x} 0x05 4", f"w {QMC:#x} 0x0a 0x80", f"r {QMC:#x} 0x09 1",
                  f"w {QMC:#x} 0x09 0x19"]
    return s


@pytest.mark.parametrize("mag,who", [("hmc", 0x68), ("qmc", 0x70), ("none", 0x68)])
def test_c_models_answer_as_the_python_fakes(chips_cli, mag, who):
    script = make_script(mag, seed=who + len(mag))
    p = subprocess.run([str(chips_cli), mag, hex(who)], input="\n".join(script) + "\n", capture_output=True,
                       text=True, check=True)
    c_out = p.stdout.splitlines()
    py_out = run_python(script, mag, who)
    assert len(c_out) == len(py_out) > 1000
    ops = [ln for ln in script if not ln.startswith("t ")]
    for i, (c, py) in enumerate(zip(c_out, py_out)):
        assert c == py, f"{ops[i]!r} (op {i}): C {c!r}, Python {py!r}"
    assert c_out.count("nak") >= 1                        # the magnetometer is invisible before bypass
    data = [ln for op, ln in zip(ops, c_out) if op.startswith(f"r {MPU:#x} 0x3b 14")]
    assert len(set(data)) > 50                            # the samples did move on
