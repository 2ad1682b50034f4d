"""Build the node firmware for an AVR, run it on simavr (hmcs_avr_sim) and read what it sends the way
the daemon does: through the serial transport (a pseudo-terminal) and the node frame decoder.

Used by ``tests/test_firmware_avr.py`` and ``tools/firmware/avr_sim/measure.py``. Needs the AVR
toolchain and core (``gcc-avr``, ``avr-libc``, ``arduino-core-avr``) and simavr (``simavr``,
``libsimavr-dev``, ``libelf-dev``); :class:`ToolMissing` says which is absent.
"""

from __future__ import annotations

import select
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from drivers.formats.node_frame import NodeFrameDecoder
from drivers.sample import Sample
from drivers.transports.serial_port import SerialTransport

FIRMWARE = Path(__file__).resolve().parents[1]

#: simavr MCU name, link UART and INT pin (port letter, bit) of each board build.sh knows; D2 is
#: INT4 (PE4) on a Mega and INT0 (PD2) on an Uno, D13 (the LED) PB7 and PB5
BOARDS = {
    "mega": {"mcu": "atmega2560", "link_uart": 1, "console_uart": 0, "d2": "E4", "d13": "B7"},
    "uno": {"mcu": "atmega328p", "link_uart": 0, "console_uart": -1, "d2": "D2", "d13": "B5"},
}


class ToolMissing(RuntimeError):
    """The AVR toolchain, the Arduino AVR core or simavr is not installed (the message says which)."""


def _run_build(cmd: list[str], what: str) -> tuple[Path, str]:
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode == 3:
        raise ToolMissing(p.stderr.strip())
    if p.returncode != 0:
        raise RuntimeError(f"{what} failed (exit {p.returncode}):\n{p.stdout}\n{p.stderr}")
    last = p.stdout.strip().splitlines()[-1]
    return Path(last.split(": ", 1)[1]), p.stdout


def build_firmware(board: str = "mega", defines: tuple[str, ...] = (), out: Path | None = None) -> tuple[Path, str]:
    """Build ``hmcs_node.ino`` for ``board`` with ``-D`` ``defines`` (cached); returns the ELF and the
    size report that ``build.sh`` printed."""
    cmd = ["bash", str(FIRMWARE / "build.sh"), "--board", board, *(f"-D{d}" for d in defines)]
    if out is not None:
        cmd += ["--out", str(out)]
    return _run_build(cmd, f"firmware build for {board} {' '.join(defines)}")


def build_harness(out: Path | None = None) -> Path:
    """Build the simavr harness (cached); returns its path."""
    cmd = ["bash", str(FIRMWARE / "avr_sim" / "build.sh")]
    if out is not None:
        cmd += ["--out", str(out)]
    return _run_build(cmd, "harness build")[0]


def write_counts(path: Path, mpu: list[tuple[int, ...]], mag: list[tuple[int, int, int]]) -> Path:
    """The harness's data file: MPU6050 rows (ax ay az temp gx gy gz) and magnetometer rows (x y z)."""
    lines = [f"mpu {' '.join(str(int(v)) for v in row)}" for row in mpu]
    lines += [f"mag {' '.join(str(int(v)) for v in row)}" for row in mag]
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class AvrRun:
    """What one simulated run produced."""

    raw: bytes                      #: every byte the sketch sent on the link UART
    samples: list[Sample]           #: the decoded frames
    decoder: NodeFrameDecoder       #: with its stats (CRC errors, gaps, discarded bytes)
    console: list[str]              #: lines the sketch printed on its console UART
    summary: dict[str, float]       #: the harness's summary line (cycles, link bytes, busy cycles...)
    stderr: str = ""
    trace: list[str] = field(default_factory=list)  #: TWI messages, with trace_twi


def _summary(stderr: str) -> dict[str, float]:
    for line in stderr.splitlines():
        if line.startswith("summary: "):
            return {k: float(v) for k, v in (kv.split("=", 1) for kv in line[len("summary: "):].split())}
    raise RuntimeError(f"hmcs_avr_sim ended without a summary:\n{stderr[-2000:]}")


def run(harness: Path, elf: Path, *, board: str = "mega", seconds: float = 10.0, mag: str = "hmc",
        who_am_i: int | None = None, mpu_present: bool = True, data: Path | None = None,
        int_pin: str | None = None, busy_pin: str | None = None, rate_hz: float | None = None,
        via: str = "pty", baudrate: int = 115200, trace_twi: bool = False, node_id: int = 1,
        hang_guard_s: float = 300.0) -> AvrRun:
    """Run ``elf`` for ``seconds`` of simulated time and decode its link.

    :param via: ``"pty"``: the harness offers a pseudo-terminal and the bytes come through
        :class:`SerialTransport`, as from a real port; ``"file"``: they go to a file (for sweeps).
    :param int_pin: the pin the MPU6050 INT output drives, port letter and bit (``BOARDS[..]["d2"]``).
    :param hang_guard_s: wall-clock bound on the whole run (a stuck simulation fails, not hangs).
    """
    b = BOARDS[board]
    cmd = [str(harness), "--elf", str(elf), "--mcu", b["mcu"], "--seconds", str(seconds), "--mag", mag,
           "--link-uart", str(b["link_uart"]), "--console-uart", str(b["console_uart"])]
    if who_am_i is not None:
        cmd += ["--who-am-i", hex(who_am_i)]
    if not mpu_present:
        cmd += ["--no-mpu"]
    if data is not None:
        cmd += ["--data", str(data)]
    if int_pin:
        cmd += ["--int-pin", int_pin]
    if busy_pin:
        cmd += ["--busy-pin", busy_pin]
    if rate_hz:
        cmd += ["--mpu-rate-hz", str(rate_hz)]
    if trace_twi:
        cmd += ["--trace-twi"]
    with tempfile.TemporaryDirectory(prefix="hmcs_avr_") as tmp:
        err_path = Path(tmp) / "stderr.txt"
        if via == "file":
            link = Path(tmp) / "link.bin"
            with open(err_path, "w") as err:
                rc = subprocess.run(cmd + ["--link", str(link)], stderr=err, check=False,
                                    timeout=hang_guard_s).returncode
            raw = link.read_bytes() if link.exists() else b""
        elif via == "pty":
            raw, rc = _run_pty(cmd, err_path, baudrate, hang_guard_s)
        else:
            raise ValueError(f"via must be 'pty' or 'file', got {via!r}")
        stderr = err_path.read_text(errors="replace")
    if rc != 0:  # bad options (2) or a crashed firmware (1)
        raise RuntimeError(f"hmcs_avr_sim exited with {rc}:\n{stderr[-2000:]}")
    dec = NodeFrameDecoder(node_id=node_id)
    samples = dec.feed(raw, 0.0)
    console = [ln[len("console: "):] for ln in stderr.splitlines() if ln.startswith("console: ")]
    trace = [ln for ln in stderr.splitlines() if ln.startswith("twi ")]
    return AvrRun(raw, samples, dec, console, _summary(stderr), stderr, trace)


def _run_pty(cmd: list[str], err_path: Path, baudrate: int, hang_guard_s: float) -> tuple[bytes, int]:
    end = time.monotonic() + hang_guard_s
    with open(err_path, "w") as err:
        proc = subprocess.Popen(cmd + ["--link", "pty"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err)
    transport = None
    try:
        first = _line(proc, end)
        if not first.startswith("link: "):
            raise RuntimeError(f"hmcs_avr_sim did not offer a link ({first!r}): {err_path.read_text()[-2000:]}")
        transport = SerialTransport(first[len("link: "):], baudrate=baudrate)
        transport.open()
        _send(proc, b"go\n")  # the port is open: start the simulation
        raw = bytearray()
        total = None
        while total is None or len(raw) < total:
            data, _ = transport.read(0.2)
            raw += data
            if total is None and select.select([proc.stdout], [], [], 0)[0]:
                line = _line(proc, end)
                if not line.startswith("end: "):
                    raise RuntimeError(f"hmcs_avr_sim: unexpected {line!r}")
                total = int(line.split()[1])
            if time.monotonic() > end:
                raise RuntimeError(f"hmcs_avr_sim: no end after {hang_guard_s} s ({len(raw)} bytes read)")
        _send(proc, b"done\n")  # everything read: the harness may close the pty
        return bytes(raw), proc.wait(timeout=max(1.0, end - time.monotonic()))
    finally:
        if transport is not None:
            transport.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for f in (proc.stdin, proc.stdout):
            if f:
                f.close()


def _line(proc: subprocess.Popen, end: float) -> str:
    while not select.select([proc.stdout], [], [], 0.2)[0]:
        if proc.poll() is not None or time.monotonic() > end:
            return ""
    return proc.stdout.readline().decode(errors="replace").strip()


def _send(proc: subprocess.Popen, data: bytes) -> None:
    try:
        proc.stdin.write(data)
        proc.stdin.flush()
    except BrokenPipeError:
        pass
