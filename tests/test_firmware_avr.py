"""The node firmware built by the real Arduino AVR core and run cycle-accurately on simavr
(tools/firmware/build.sh, tools/firmware/avr_sim): an ATmega2560 at 16 MHz with the chip models on its
TWI bus, its link UART read through the serial transport (a pseudo-terminal) and the frame decoder.

Skipped, with the reason, where gcc-avr / avr-libc / arduino-core-avr or simavr / libsimavr-dev is
missing (.ci/run installs them). Builds are cached in tools/firmware/build; about 20 s of CPU."""

from __future__ import annotations

import importlib.util
import random
import re
import sys

import numpy as np
import pytest

from drivers.chips import mpu6050
from drivers.formats.node_frame import (FLAG_FIFO_OVERFLOW, FLAG_MAG_FRESH, FLAG_MAG_OVERFLOW, FLAG_MAG_QMC,
                                        IMU_FRAME_SIZE, frame_scales, pack_fs)
from tests.conftest import REPO

pytestmark = pytest.mark.slow

FW = REPO / "tools" / "firmware"
_spec = importlib.util.spec_from_file_location("hmcs_avr_run", FW / "avr_sim" / "avr_run.py")
avr_run = sys.modules.setdefault("hmcs_avr_run", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(avr_run)

SECONDS = 10.0
FS = pack_fs(2, 3, 1)        # the sketch's ranges: +-8 g, +-2000 dps, HMC5883L GN 1 / QMC5883L 8 G
OVERFLOW_AT = 300            # the magnetometer measurement that is out of range
D2_MEGA, D13_MEGA = avr_run.BOARDS["mega"]["d2"], avr_run.BOARDS["mega"]["d13"]


def _build(board: str, *defines: str):
    try:
        return avr_run.build_firmware(board, defines)
    except avr_run.ToolMissing as err:
        pytest.skip(f"AVR toolchain or Arduino AVR core missing: {err}")


@pytest.fixture(scope="module")
def harness():
    try:
        return avr_run.build_harness()
    except avr_run.ToolMissing as err:
        pytest.skip(f"simavr missing: {err}")


@pytest.fixture(scope="module")
def counts(tmp_path_factory):
    """Random raw counts for every register the sketch reads, one magnetometer reading out of range."""
    r = random.Random(14)
    mpu = [tuple(r.randint(-32768, 32767) for _ in range(7)) for _ in range(1500)]
    mag = [tuple(r.randint(-2048, 2047) for _ in range(3)) for _ in range(1500)]
    mag[OVERFLOW_AT] = (mag[OVERFLOW_AT][0], -5000, mag[OVERFLOW_AT][2])
    path = avr_run.write_counts(tmp_path_factory.mktemp("avr") / "counts.txt", mpu, mag)
    return path, mpu, mag


@pytest.fixture(scope="module")
def polling_elf():
    return _build("mega")[0]


@pytest.fixture(scope="module")
def int_pin_elf():
    return _build("mega", "HMCS_INT_PIN=2", "HMCS_BUSY_PIN=13")[0]


def _raw_counts(s, qmc: bool):
    sa, sg, sm = frame_scales(FS, qmc)
    temp = round((s.temp - mpu6050.TEMP_OFFSET_C) * mpu6050.TEMP_LSB_PER_C)
    mpu = tuple(round(v / sa) for v in s.acc) + (temp,) + tuple(round(v / sg) for v in s.gyr)
    mag = None if s.mag is None else tuple(round(v / sm) for v in s.mag)
    return mpu, mag


def check_stream(run, counts, *, jitter_s: float, mag: str, mag_hz: float | None) -> None:
    """What every 10 s run must show: >= 950 frames at 100 Hz, no sequence gap, every byte in a frame
    with a valid CRC, the fed counts verbatim, the magnetometer fresh at its rate."""
    _, mpu_rows, mag_rows = counts
    s, st = run.samples, run.decoder.stats
    assert st.crc_errors == 0 and st.bytes_discarded == 0 and st.resyncs == 0 and st.bad_frames == 0
    assert len(run.raw) == IMU_FRAME_SIZE * len(s)                 # nothing but valid frames on the link
    assert len(s) >= 950
    assert [x.seq for x in s] == list(range(len(s)))               # from 0, without gaps
    dt = np.diff([x.t_dev for x in s])
    assert np.max(np.abs(dt - 0.01)) <= jitter_s
    assert not any(x.flags & FLAG_FIFO_OVERFLOW for x in s)
    qmc = mag == "qmc"
    assert all(bool(x.flags & FLAG_MAG_QMC) == qmc for x in s)
    got = [_raw_counts(x, qmc) for x in s]
    k0 = mpu_rows.index(got[0][0])                                 # the first sample after set-up
    assert [g[0] for g in got] == [mpu_rows[(k0 + i) % len(mpu_rows)] for i in range(len(s))]
    fresh = [i for i, x in enumerate(s) if x.flags & FLAG_MAG_FRESH]
    if mag_hz is None:
        assert not fresh and all(x.mag is None for x in s)
        return
    span = s[-1].t_dev - s[0].t_dev
    assert abs(len(fresh) - mag_hz * span) <= 2                    # the configured rate, none lost
    m0 = mag_rows.index(got[fresh[0]][1]) if got[fresh[0]][1] else OVERFLOW_AT
    expected = [mag_rows[(m0 + j) % len(mag_rows)] for j in range(len(fresh))]
    for j, i in enumerate(fresh):
        if expected[j][1] == -5000 and not qmc:                    # out of range: -4096, flagged
            assert s[i].flags & FLAG_MAG_OVERFLOW and s[i].mag is None
        else:
            assert got[i][1] == expected[j]
    assert all(s[i].mag is None for i in range(len(s)) if i not in set(fresh))


def test_builds_fit_mega_and_328p():
    for board, flash_max, ram_max in (("mega", 253952, 8192), ("uno", 32256, 2048)):
        elf, report = _build(board)
        flash = int(re.search(r"flash: (\d+) of (\d+)", report).group(1))
        ram = int(re.search(r"ram: (\d+) of (\d+)", report).group(1))
        assert f"of {flash_max} bytes" in report and f"of {ram_max} bytes" in report
        assert 2000 < flash < flash_max and 100 < ram < ram_max / 2
        # the 328P shares its one UART with the frames: its messages are compiled out
        assert (b"retrying" in elf.read_bytes()) == (board == "mega")


def test_polling_build_10_s(harness, polling_elf, counts):
    run = avr_run.run(harness, polling_elf, seconds=SECONDS, data=counts[0])
    check_stream(run, counts, jitter_s=0.2e-3, mag="hmc", mag_hz=75.0)
    assert run.console == []                                       # genuine chips: nothing to say
    assert run.summary["twi_naks"] == 0                            # every chip answered
    assert run.summary["twi_stray"] == 0


def test_int_pin_build_10_s(harness, int_pin_elf, counts):
    run = avr_run.run(harness, int_pin_elf, seconds=SECONDS, data=counts[0], int_pin=D2_MEGA, busy_pin=D13_MEGA)
    check_stream(run, counts, jitter_s=20e-6, mag="hmc", mag_hz=75.0)
    assert run.summary["int_pulses"] >= len(run.samples)
    assert run.summary["busy_count"] == len(run.samples)           # one read-and-send window per frame
    assert 0 < run.summary["busy_max"] < 0.5 * 160000              # well inside a 10 ms period
    # 8N1 at the 117647 baud UBRR gives for 115200: 10 bits a byte (simavr alone would count 11)
    assert run.summary["link_cycles_per_byte"] == 1360


def test_magnetometer_missing_sends_6_axis_frames(harness, polling_elf, counts):
    run = avr_run.run(harness, polling_elf, seconds=SECONDS, data=counts[0], mag="none")
    check_stream(run, counts, jitter_s=0.2e-3, mag="none", mag_hz=None)
    assert run.console == ["no HMC5883L or QMC5883L found: sending 6-axis frames"]


def test_clone_who_am_i_carries_on_with_a_qmc5883l(harness, polling_elf, counts):
    # An MPU-6500 answers 0x70: the sketch says so and goes on, the registers it uses being the same.
    run = avr_run.run(harness, polling_elf, seconds=SECONDS, data=counts[0], mag="qmc", who_am_i=0x70)
    assert run.console == ["MPU6050 WHO_AM_I is 0x70, not 0x68: carrying on (a compatible clone?)"]
    check_stream(run, counts, jitter_s=0.2e-3, mag="qmc", mag_hz=100.0)


def test_no_mpu6050_retries_and_sends_nothing(harness, polling_elf):
    run = avr_run.run(harness, polling_elf, seconds=2.5, mpu_present=False)
    assert run.raw == b""
    assert run.console == ["MPU6050 not answering at 0x68; retrying"] * 2   # once a second


def test_328p_frames_share_serial_without_messages(harness, counts):
    elf, _ = _build("uno")
    # no magnetometer: the message the Mega would print must not reach the frame stream
    run = avr_run.run(harness, elf, board="uno", seconds=2.0, data=counts[0], mag="none")
    s = run.samples
    assert len(s) >= 150 and len(run.raw) == IMU_FRAME_SIZE * len(s)
    assert run.decoder.stats.crc_errors == 0 and run.decoder.stats.bytes_discarded == 0
    assert [x.seq for x in s] == list(range(len(s)))
    # and with the INT pin on the Uno's D2 (INT0): samples stamped 10 ms apart
    elf, _ = _build("uno", "HMCS_INT_PIN=2")
    run = avr_run.run(harness, elf, board="uno", seconds=2.0, data=counts[0], int_pin=avr_run.BOARDS["uno"]["d2"])
    assert len(run.samples) >= 150 and run.decoder.stats.seq_gaps == 0 and run.decoder.stats.crc_errors == 0
    assert np.max(np.abs(np.diff([x.t_dev for x in run.samples]) - 0.01)) <= 20e-6


def test_twi_repeated_start_and_byte_timing(harness, polling_elf):
    """Wire's read_regs is START SLA+W, register, repeated START SLA+R, reads, STOP: simavr sends no
    STOP before the repeated START, so the register pointer must carry over; the harness must see
    every message as its own and time each byte at 9 SCL periods (400 kHz: 360 cycles)."""
    run = avr_run.run(harness, polling_elf, seconds=0.45, trace_twi=True)
    assert run.summary["twi_repeated_starts"] > 100 and run.summary["twi_stray"] == 0
    msgs = [(int(ln.split()[1]), " ".join(ln.split()[2:-4]), int(ln.split()[-3], 16), int(ln.split()[-1], 16))
            for ln in run.trace]
    bursts = [i for i, m in enumerate(msgs) if m[1] == "WRITE" and m[2] == 0xD0 and m[3] == 0x3B]
    assert bursts, "no 14-byte burst from ACCEL_XOUT_H traced"
    i = bursts[-1]
    kinds = [m[1] for m in msgs[i - 1:i + 17]]
    assert kinds == ["START", "WRITE", "START"] + ["READ"] * 14 + ["STOP"]
    assert msgs[i + 1][2] == 0xD1                                  # the repeated START reads 0x68
    cycles = np.diff([m[0] for m in msgs[i - 1:i + 17]])
    assert np.all(cycles >= 360)                                   # every byte 9 SCL periods at least
    assert run.summary["scl_hz"] == 400000
