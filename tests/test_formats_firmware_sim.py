"""The node sketch (tools/firmware/hmcs_node/hmcs_node.ino) run on the host against register-level
models of the chips (tools/firmware/host/sim): its initialisation writes follow the datasheets and its
frames decode to the chips' data at 100 Hz."""

from __future__ import annotations

import math
import shutil
import subprocess

import numpy as np
import pytest

from drivers.chips import hmc5883l, mpu6050
from drivers.formats.node_frame import (FLAG_MAG_OVERFLOW, FLAG_MAG_QMC, NodeFrameDecoder, pack_fs)
from tests.conftest import REPO

FW = REPO / "tools" / "firmware"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    gcc, gxx = shutil.which("gcc"), shutil.which("g++")
    if gcc is None or gxx is None:
        pytest.skip("gcc/g++ not installed")
    d = tmp_path_factory.mktemp("fwsim")
    obj = d / "hmcs_frame.o"
    subprocess.run([gcc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-c", str(FW / "hmcs_node" / "hmcs_frame.c"),
                    "-o", str(obj)], check=True, capture_output=True)
    chips = d / "hmcs_chips.o"
    subprocess.run([gcc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-c", str(FW / "chips" / "hmcs_chips.c"),
                    "-o", str(chips)], check=True, capture_output=True)
    exe = d / "sim"
    subprocess.run([gxx, "-std=c++11", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{FW / 'host' / 'sim'}",
                    f"-I{FW / 'hmcs_node'}", f"-I{FW / 'chips'}", str(FW / "host" / "sim" / "sim_main.cpp"), str(obj),
                    str(chips), "-o", str(exe)], check=True, capture_output=True)
    return exe


def run(exe, variant: str, frames: int, start_us: int = 0):
    p = subprocess.run([str(exe), variant, str(frames), str(start_us)], check=True, capture_output=True)
    writes = [tuple(int(x, 16) for x in ln.split()[1:]) for ln in p.stderr.decode().splitlines()
              if ln.startswith("W ")]
    dec = NodeFrameDecoder(node_id=1)
    samples = dec.feed(p.stdout, 0.0)
    assert dec.stats.crc_errors == 0 and dec.stats.bytes_discarded == 0 and dec.stats.seq_gaps == 0
    assert len(samples) == frames
    return samples, writes


def test_mpu6050_and_hmc5883l_init_sequence(sim):
    _, writes = run(sim, "hmc", 5)
    mpu = [(r, v) for a, r, v in writes if a == 0x68]
    assert mpu[0] == (0x6B, 0x80)                       # device reset first
    wake = mpu.index((0x6B, 0x01))                      # wake on the gyro PLL
    for reg_val in [(0x1A, 0x03), (0x19, 0x09), (0x1B, 0x18), (0x1C, 0x10), (0x37, 0x02), (0x38, 0x01)]:
        assert mpu.index(reg_val) > wake                 # DLPF 44 Hz, 100 Hz, +-2000 dps, +-8 g, bypass, DATA_RDY
    assert all(not (v & 0x20) for r, v in mpu if r == 0x6A)  # the aux I2C master stays off
    hmc = [(r, v) for a, r, v in writes if a == 0x1E]
    assert hmc == [(0x00, 0x18), (0x01, 0x20), (0x02, 0x00)]  # 75 Hz, 1090 LSB/G, continuous


def test_hmc_frames_at_100_hz_across_the_clock_wrap(sim):
    samples, _ = run(sim, "hmc", 400, start_us=2**32 - 2_000_000)
    assert [s.seq for s in samples] == list(range(400))
    dt = np.diff([s.t_dev for s in samples])
    assert np.all(np.abs(dt - 0.01) < 5e-4)             # through the u32 wrap 2 s in
    fs = pack_fs(2, 3, 1)
    sa, sg = mpu6050.accel_scale(fs & 3), mpu6050.gyro_scale((fs >> 2) & 3)
    ax = np.array([round(s.acc[0] / sa) for s in samples])
    gx = np.array([round(s.gyr[0] / sg) for s in samples])
    assert np.all((ax - 100) == (gx + 50) % 50)          # one consistent burst per sample
    assert np.all(np.diff(ax) % 50 == 1)                 # no sample skipped
    assert all(s.acc[2] == pytest.approx(mpu6050.STANDARD_GRAVITY) for s in samples)
    assert all(round(s.gyr[1] / sg) == 7 and round(s.gyr[2] / sg) == -7 for s in samples)
    fresh = [s for s in samples if s.mag is not None]
    assert 0.70 < len(fresh) / len(samples) < 0.78        # 75 Hz against 100 Hz, one overflow
    scale = hmc5883l.mag_scale(1)
    for s in fresh:
        x, y, z = (round(v / scale) for v in s.mag)
        assert 200 <= x < 220 and y == -100 and z == -400    # X, Z, Y reordered correctly
    assert sum(1 for s in samples if s.flags & FLAG_MAG_OVERFLOW) == 1


def test_qmc5883l_node(sim):
    samples, writes = run(sim, "qmc", 100)
    assert (0x0D, 0x0B, 0x01) in writes and (0x0D, 0x09, 0x19) in writes  # SET/RESET, 8 G 100 Hz continuous
    assert all(s.flags & FLAG_MAG_QMC for s in samples)
    fresh = [s for s in samples if s.mag is not None]
    assert len(fresh) > 90
    for s in fresh:
        x, y, z = (v * 3000 / 100 for v in s.mag)  # 3000 LSB/G at 8 G
        assert 3000 <= round(x) < 3030 and round(y) == -1500 and round(z) == 600


def test_six_axis_node_without_magnetometer(sim):
    samples, writes = run(sim, "none", 50)
    assert all(s.mag is None for s in samples)
    assert not any(a in (0x1E, 0x0D) for a, _, _ in writes)
    assert all(math.isfinite(s.temp) for s in samples)
