#!/usr/bin/env python3
"""Measure the node firmware on the simulated AVR (simavr, 16 MHz ATmega2560 / ATmega328P).

    python3 tools/firmware/avr_sim/measure.py [--out out/firmware_avr] [--seconds 5]

Prints, and writes to ``OUT/firmware_avr.json``:
- flash and RAM use of each build against the chip's limits (build.sh's report);
- CPU cycles per 10 ms period spent reading the sensors and queueing a frame: the time the
  ``HMCS_BUSY_PIN`` is high, from the data-ready interrupt (or the poll that saw DATA_RDY) to the
  frame handed to the UART driver; the UART's own interrupts (one per byte) come on top and are
  covered by the rate sweep;
- UART bytes per second on the link against the HC-05 link at 115200 baud (11 520 bytes/s, 8N1);
- the highest MPU6050 sample rate whose every sample reaches the link (no sequence gap, no sample
  overwritten before it was read), swept with the harness's ``--mpu-rate-hz``: once with the link at
  115200 baud (the HC-05) and once at 1 Mbaud, where only the CPU and the I2C bus limit it.
All numbers are simulated cycles and bytes, so they do not depend on the machine's load; the
harness's own CPU time and the load average are printed for the record. Never rewrites tracked files.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(HERE))

import avr_run  # noqa: E402

F_CPU = 16_000_000
LINK_BYTES_PER_S = 115200 / 10  # 8N1: 10 bits per byte


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _keeps(run, rate_hz: float) -> tuple[bool, float]:
    """Whether every sample of the run reached the link; returns (kept, frames per second)."""
    s = run.samples
    if len(s) < 10:
        return False, 0.0
    span = s[-1].t_dev - s[0].t_dev
    fps = (len(s) - 1) / span
    gaps = run.decoder.stats.seq_gaps
    return gaps == 0 and abs((len(s) - 1) - rate_hz * span) <= 2, fps


def sweep(harness, elf, rates, seconds: float, board: str) -> list[dict]:
    rows = []
    for rate in rates:
        d2 = avr_run.BOARDS[board]["d2"]
        run = avr_run.run(harness, elf, board=board, seconds=seconds, int_pin=d2, rate_hz=rate, via="file")
        kept, fps = _keeps(run, rate)
        rows.append({"rate_hz": rate, "frames_per_s": round(fps, 1), "kept": kept,
                     "seq_gaps": run.decoder.stats.seq_gaps})
        print(f"  {rate:7.1f} Hz: {fps:7.1f} frames/s, {'kept' if kept else 'NOT kept'} "
              f"(sequence gaps {run.decoder.stats.seq_gaps})")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--out", type=Path, default=REPO / "out" / "firmware_avr", help="output folder")
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run (default 5)")
    args = ap.parse_args(argv)
    try:
        harness = avr_run.build_harness()
        builds = {}
        for name, board, defines in (
                ("mega, polling", "mega", ()),
                ("mega, HMCS_INT_PIN", "mega", ("HMCS_INT_PIN=2",)),
                ("328p, polling", "uno", ()),
                ("328p, HMCS_INT_PIN", "uno", ("HMCS_INT_PIN=2",))):
            elf, report = avr_run.build_firmware(board, defines)
            flash = re.search(r"flash: (\d+) of (\d+)", report)
            ram = re.search(r"ram: (\d+) of (\d+)", report)
            builds[name] = {"flash": int(flash.group(1)), "flash_max": int(flash.group(2)),
                            "ram": int(ram.group(1)), "ram_max": int(ram.group(2))}
        busy_int, _ = avr_run.build_firmware("mega", ("HMCS_INT_PIN=2", "HMCS_BUSY_PIN=13"))
        busy_poll, _ = avr_run.build_firmware("mega", ("HMCS_BUSY_PIN=13",))
        busy_uno, _ = avr_run.build_firmware("uno", ("HMCS_INT_PIN=2", "HMCS_BUSY_PIN=13"))
        fast_int, _ = avr_run.build_firmware("mega", ("HMCS_INT_PIN=2", "HMCS_LINK_BAUD=1000000"))
        link_int, _ = avr_run.build_firmware("mega", ("HMCS_INT_PIN=2",))
    except avr_run.ToolMissing as err:
        print(f"measure.py: {err}", file=sys.stderr)
        return 3
    cpu0 = _cpu_children()
    print("flash and RAM (static; the stack comes on top):")
    for name, b in builds.items():
        print(f"  {name:20s} flash {b['flash']:6d} / {b['flash_max']} B ({100 * b['flash'] / b['flash_max']:.1f} %), "
              f"RAM {b['ram']:5d} / {b['ram_max']} B ({100 * b['ram'] / b['ram_max']:.1f} %)")

    print(f"cycles per 10 ms period ({F_CPU // 100} available) reading the sensors and queueing the frame:")
    busy = {}
    for name, elf, board, mag, int_pin in (
            ("mega INT, HMC5883L", busy_int, "mega", "hmc", True),
            ("mega INT, QMC5883L", busy_int, "mega", "qmc", True),
            ("mega INT, no magnetometer", busy_int, "mega", "none", True),
            ("mega polling, HMC5883L", busy_poll, "mega", "hmc", False),
            ("328p INT, HMC5883L", busy_uno, "uno", "hmc", True)):
        b = avr_run.BOARDS[board]
        run = avr_run.run(harness, elf, board=board, seconds=args.seconds, mag=mag,
                          int_pin=b["d2"] if int_pin else None, busy_pin=b["d13"], via="file")
        sm = run.summary
        mean, peak = sm["busy_mean"], sm["busy_max"]
        busy[name] = {"mean_cycles": mean, "max_cycles": peak, "frames": len(run.samples),
                      "mean_us": mean / F_CPU * 1e6, "max_share_of_period": peak / (F_CPU / 100)}
        print(f"  {name:28s} mean {mean:8.0f} cycles ({mean / F_CPU * 1e6:6.0f} us), max {peak:6.0f} "
              f"({100 * peak / (F_CPU / 100):4.1f} % of the period)")

    print("link bytes per second (HC-05 at 115200 baud carries 11520 B/s):")
    run = avr_run.run(harness, link_int, seconds=args.seconds, int_pin="E4", via="file")
    s = run.samples
    span = s[-1].t_dev - s[0].t_dev
    bps = (len(s) - 1) * 35 / span
    link = {"bytes_per_s": bps, "share_of_link": bps / LINK_BYTES_PER_S, "frames": len(s)}
    print(f"  {bps:.0f} B/s at 100 Hz = {100 * bps / LINK_BYTES_PER_S:.1f} % of the link")

    rates = [100, 200, 250, 300, 320, 333.3, 350, 400, 500, 600, 700, 800, 1000]
    print("highest sample rate kept, link at 115200 baud (HMC5883L, INT pin):")
    at_link = sweep(harness, link_int, rates, min(args.seconds, 2.0), "mega")
    print("highest sample rate kept, link at 1 Mbaud (CPU and I2C bound):")
    at_fast = sweep(harness, fast_int, rates, min(args.seconds, 2.0), "mega")
    best = {"115200": max((r["rate_hz"] for r in at_link if r["kept"]), default=None),
            "1000000": max((r["rate_hz"] for r in at_fast if r["kept"]), default=None)}
    print(f"  highest kept: {best['115200']} Hz at 115200 baud, {best['1000000']} Hz at 1 Mbaud")

    cpu = _cpu_children() - cpu0
    load = os.getloadavg()
    print(f"harness CPU time {cpu:.1f} s (user+system); load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    result = {"builds": builds, "busy": busy, "link": link, "sweep_115200": at_link, "sweep_1000000": at_fast,
              "highest_kept_hz": best, "simulated_seconds": args.seconds, "harness_cpu_s": cpu,
              "loadavg": load}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "firmware_avr.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out / 'firmware_avr.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
