"""Filter speed: the paper's Table 2 for our code, and the AHF against imufusion and VQF.

    python3 tools/bench_speed.py [--quick] [--samples N] [--batch N] [--repeat R] [--fuse-rows N] [--json PATH]

(a) Per-sample cost of HF, EKF, GDA and AHF, each called from Python as the daemon calls it:
    ``f.update(gyr, acc, mag, dt)`` with (3,) ndarray rows, rad/s, m/s^2, microtesla. All four on the
    plain-Python backend (like with like), plus the AHF's compiled backend when it is built. The
    AHF/EKF ratio is printed against the paper's 4.7 / 6.3 = 0.75 (Table 2: its filter about 25 %
    cheaper than its EKF), for the paper's filter (every extension off, ``PAPER_PARAMETERS``: what
    the claim is about) and for the defaults (the extensions on, held to the same bound).
(b) Peers measured in the same run when installed: ``imufusion.Ahrs.update`` per sample (rows given
    in its units, deg/s and g, converted beforehand; ENU convention set on the settings object after
    construction), against the AHF's per-sample update; and ``vqf.offlineVQF`` on the batch against
    the AHF's ``update_batch`` (targets: AHF per sample <= imufusion; AHF batch >= 2x VQF throughput).

(c) ``hmcs fuse`` of a ``--fuse-rows`` CSV (default 10^6 rows, written beforehand like the simulator's
    fuse CSVs: 9 significant digits, the magnetometer empty on one row in four), the command itself
    run in a subprocess, CSV reading and writing included; target under 5 s of CPU time. Beside it the
    per-sample reference path (``offline.fuse`` with the csv module) on the first 20000 rows.

Every figure is CPU time (user + system: ``time.process_time`` in this process, ``RUSAGE_CHILDREN``
for the subprocess), the median of ``--repeat`` runs for (a) and (b); in (a) and imufusion's row the
cases run slice by slice in turn (1000 samples each), so a change of load falls on all of them alike;
the load average is printed, since the machine may be shared. Rows whose package is missing are left out. The motion is synthetic
(smooth rotation about all axes, noisy sensors).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from hmcs_daemon.fusion import quaternion as quat  # noqa: E402
from hmcs_daemon.fusion.base import create  # noqa: E402

RATE = 100.0
DT = 1.0 / RATE
G = 9.80665
FIELD = np.array([0.0, 24.0, -41.0])  # ENU, microtesla
#: the paper's Table 2, ms per iteration
PAPER_MS = {"hf": 3.2, "ekf": 6.3, "gda": 10.4, "ahf": 4.7}


def motion(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gyroscope (rad/s), accelerometer (m/s^2), magnetometer (uT), each (n, 3), of a smooth motion."""
    rng = np.random.default_rng(seed)
    t = np.arange(n + 1) * DT
    q = quat.from_euler(0.6 * np.sin(0.9 * t), 0.4 * np.sin(0.7 * t + 1.0), 1.5 * np.sin(0.3 * t))
    rel = quat.multiply(quat.conjugate(q[:-1]), q[1:])
    gyr = quat.to_rotation_vector(rel) / DT
    q = q[1:]
    acc = quat.rotate_inverse(q, [0.0, 0.0, G]) + rng.normal(0.0, 0.05, (n, 3))
    mag = quat.rotate_inverse(q, FIELD) + rng.normal(0.0, 0.3, (n, 3))
    gyr = gyr + np.radians([0.5, -0.3, 0.2]) + rng.normal(0.0, 0.002, (n, 3))
    return np.ascontiguousarray(gyr), np.ascontiguousarray(acc), np.ascontiguousarray(mag)


#: samples per slice of the interleaved per-sample timing (about 1 to 100 ms a case)
SLICE = 1000


def _warm(make, rows, with_dt: bool):
    """A fresh filter's ``update`` after 50 warm-up samples.

    ``with_dt`` False calls ``update(g, a, m)`` (imufusion takes its period from its settings).
    """
    gyr, acc, mag = rows
    upd = make().update
    for i in range(min(50, len(gyr))):
        if with_dt:
            upd(gyr[i], acc[i], mag[i], DT)
        else:
            upd(gyr[i], acc[i], mag[i])
    return upd


def _time_slice(upd, rows, a: int, b: int, with_dt: bool) -> float:
    """CPU seconds of ``upd`` over rows ``a:b``."""
    gyr, acc, mag = rows[0][a:b], rows[1][a:b], rows[2][a:b]
    if with_dt:
        t0 = time.process_time()
        for g, a_, m in zip(gyr, acc, mag):
            upd(g, a_, m, DT)
    else:
        t0 = time.process_time()
        for g, a_, m in zip(gyr, acc, mag):
            upd(g, a_, m)
    return time.process_time() - t0


def write_fuse_input(path: Path, rows: int, seed: int = 2) -> None:
    """An ``hmcs fuse`` input CSV of ``rows`` rows of :func:`motion` (magnetometer empty every 4th row)."""
    from hmcs_daemon import csv_columns

    gyr, acc, mag = motion(rows, seed)
    mag[1::4] = np.nan
    cols = [np.arange(rows) * DT] + [a[:, i] for a in (gyr, acc) for i in range(3)] + [mag[:, i] for i in range(3)]
    with path.open("wb") as fh:
        fh.write(b"t,gx,gy,gz,ax,ay,az,mx,my,mz\n")
        block = 100_000
        for a in range(0, rows, block):
            fh.write(csv_columns.format_table([c[a:a + block] for c in cols], "g" * 7 + "v" * 3))


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def fuse_cpu(rows: int, folder: Path, reference_rows: int = 20000) -> dict:
    """CPU seconds of the ``hmcs fuse`` command on a ``rows``-row CSV, and of the per-sample path on
    the first ``reference_rows`` rows (in this process)."""
    from hmcs_daemon import csv_columns, offline

    src, dst = folder / "fuse_in.csv", folder / "fuse_out.csv"
    write_fuse_input(src, rows)
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo))
    before, t0 = _children_cpu(), time.perf_counter()
    # run from the checkout: ``python -m`` puts the working directory first on sys.path, so another
    # checkout there would be the one measured
    proc = subprocess.run([sys.executable, "-m", "hmcs_daemon.cli.main", "fuse", str(src.resolve()), "-o",
                           str(dst.resolve()), "-q"], env=env, capture_output=True, text=True, cwd=repo)
    cpu, wall = _children_cpu() - before, time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"hmcs fuse failed ({proc.returncode}): {proc.stderr.strip()}")
    out = {"rows": rows, "cpu_s": cpu, "wall_s": wall, "mb_in": src.stat().st_size / 1e6,
           "mb_out": dst.stat().st_size / 1e6, "compiled_io": csv_columns.compiled()}
    ref_rows = min(rows, reference_rows)
    log = offline.read_log(src)
    part = offline.Log(t=log.t[:ref_rows], gyr=log.gyr[:ref_rows], acc=log.acc[:ref_rows],
                       mag=log.mag[:ref_rows], lines=log.lines[:ref_rows])
    t0 = time.process_time()
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(offline.fuse(part, "ahf", rate=RATE))
    out["reference_us_per_row"] = (time.process_time() - t0) / ref_rows * 1e6
    out["reference_rows"] = ref_rows
    return out


def per_sample_us(cases: dict, repeat: int) -> dict[str, float]:
    """Median microseconds per ``update`` call of each case ``name: (make, rows, with_dt)``.

    Each repeat runs every case's fresh filter over the samples slice by slice (:data:`SLICE`
    samples), the cases in turn within each slice, and adds up each case's slices: a change of
    machine load falls on every case alike, within about a tenth of a second, not on whichever
    case was running when it came.
    """
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeat):
        upds = {name: _warm(make, rows, with_dt) for name, (make, rows, with_dt) in cases.items()}
        total = dict.fromkeys(cases, 0.0)
        n = min(len(rows[0]) for _, rows, _ in cases.values())
        for a in range(0, n, SLICE):
            b = min(n, a + SLICE)
            for name, (_, rows, with_dt) in cases.items():
                total[name] += _time_slice(upds[name], rows, a, b, with_dt)
        for name in cases:
            times[name].append(total[name] / n * 1e6)
    return {name: statistics.median(v) for name, v in times.items()}


def imufusion_maker():
    """A factory of ``imufusion.Ahrs`` set up like x-io's examples, or ``None`` if not installed."""
    try:
        import imufusion
    except ImportError:
        return None

    def make():
        settings = imufusion.AhrsSettings()
        # the constructor's convention argument is ignored in 1.3.x: set the property afterwards
        settings.convention = imufusion.CONVENTION_ENU
        settings.gain = 0.5
        settings.gyroscope_range = 2000.0
        settings.acceleration_rejection = 10.0
        settings.magnetic_rejection = 10.0
        settings.rejection_timeout = int(5 * RATE)
        settings.sample_rate = int(RATE)
        ahrs = imufusion.Ahrs()
        ahrs.set_settings(settings)
        return ahrs

    return make


def ahf_backends() -> list[str]:
    """AHF backends to time: python always (if the module exists), compiled when built."""
    try:
        from hmcs_daemon.fusion import accel
        from hmcs_daemon.fusion.ahf import AdaptiveHybridFilter  # noqa: F401
    except ImportError:
        return []
    return ["python", "c"] if accel.available() else ["python"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run (2000 samples per call, 1e5 batch, 3 repeats)")
    ap.add_argument("--samples", type=int, default=None, help="samples per per-sample timing (default 10000)")
    ap.add_argument("--batch", type=int, default=None, help="samples of the batch comparison (default 1e6)")
    ap.add_argument("--repeat", type=int, default=None, help="timed repeats; the median is reported (default 5)")
    ap.add_argument("--fuse-rows", type=int, default=None,
                    help="rows of the hmcs fuse case (default 1e6, 1e5 with --quick; 0 skips it)")
    ap.add_argument("--out", type=Path, default=None, help="folder for the fuse case's CSVs (default: a temporary one)")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    args = ap.parse_args(argv)
    n_ps = args.samples or (2000 if args.quick else 10000)
    n_batch = args.batch or (100_000 if args.quick else 1_000_000)
    repeat = args.repeat or (3 if args.quick else 5)
    n_fuse = args.fuse_rows if args.fuse_rows is not None else (100_000 if args.quick else 1_000_000)
    if n_ps < 100 or n_batch < 100 or repeat < 1 or n_fuse < 0:
        ap.error("--samples and --batch must be at least 100, --repeat at least 1, --fuse-rows at least 0")

    backends = ahf_backends()
    gyr, acc, mag = motion(n_ps)
    rows = (list(gyr), list(acc), list(mag))
    results: dict[str, dict] = {"per_sample_us": {}, "batch": {}, "config": {
        "samples": n_ps, "batch": n_batch, "repeat": repeat, "python": sys.version.split()[0],
        "numpy": np.__version__, "ahf_compiled": "c" in backends}}
    ps = results["per_sample_us"]

    # (a) Table 2: every filter on the plain-Python path (+ the compiled AHF), (b) imufusion per sample
    cases: dict = {}
    for name in ("hf", "ekf", "gda"):
        cases[name] = (lambda name=name: create(name, sample_rate=RATE), rows, True)
    for backend in backends:
        key = "ahf" if backend == "python" else "ahf_c"
        cases[key] = (lambda backend=backend: create("ahf", sample_rate=RATE, backend=backend), rows, True)
    if "python" in backends:
        # the filter Table 2 times: the paper's, every extension off
        from hmcs_daemon.fusion.ahf import PAPER_PARAMETERS

        cases["ahf_paper"] = (lambda: create("ahf", sample_rate=RATE, backend="python", **PAPER_PARAMETERS),
                              rows, True)
    make_fusion = imufusion_maker()
    if make_fusion is not None:
        # rows in imufusion's units, converted beforehand (the conversion is not charged to it)
        cases["imufusion"] = (make_fusion, (list(np.degrees(gyr)), list(acc / G), list(mag)), False)
    # a case whose filter cannot be built (e.g. a stale compiled module) is reported, not timed
    for name in list(cases):
        try:
            cases[name][0]()
        except Exception as err:  # noqa: BLE001 - any failure leaves the row out, with the reason
            results.setdefault("skipped", {})[name] = f"{type(err).__name__}: {err}"
            del cases[name]
    ps.update(per_sample_us(cases, repeat))

    # (b) batch: AHF update_batch vs vqf.offlineVQF on the same samples, round-robin
    bg, ba, bm = motion(n_batch, seed=1)
    batch_cases = {}
    if "ahf_c" not in ps and "c" in backends:
        backends.remove("c")
    if "ahf" not in ps and "python" in backends:
        backends.remove("python")
    if backends:
        backend = backends[-1]
        batch_cases["ahf"] = lambda: create("ahf", sample_rate=RATE, backend=backend).update_batch(bg, ba, bm, DT)
    try:
        import vqf
    except ImportError:
        vqf = None
    if vqf is not None:
        batch_cases["vqf_offline"] = lambda: vqf.offlineVQF(bg, ba, bm, DT)
    btimes: dict[str, list[float]] = {k: [] for k in batch_cases}
    for _ in range(repeat):
        for k, fn in batch_cases.items():
            t0 = time.process_time()
            fn()
            btimes[k].append(time.process_time() - t0)
    for k, v in btimes.items():
        t = statistics.median(v)
        results["batch"][k] = {"seconds": t, "samples_per_s": n_batch / t}
    if "ahf" in results["batch"]:
        results["batch"]["ahf"]["backend"] = backends[-1]

    # (c) hmcs fuse, the whole command
    if n_fuse:
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            results["fuse"] = fuse_cpu(n_fuse, args.out)
        else:
            with tempfile.TemporaryDirectory(prefix="hmcs-bench-") as tmp:
                results["fuse"] = fuse_cpu(n_fuse, Path(tmp))
    results["config"]["loadavg"] = list(os.getloadavg())

    report(results)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


def report(results: dict) -> None:
    ps, ba, cfg = results["per_sample_us"], results["batch"], results["config"]
    ekf = ps["ekf"]
    print(f"## Table 2 for our code (per-sample `update`, plain Python, median of {cfg['repeat']}, "
          f"{cfg['samples']} samples)\n")
    print("| filter | backend | us / sample | ratio to EKF | paper ms | paper ratio to EKF |")
    print("|---|---|---:|---:|---:|---:|")
    for name in (k for k in ("hf", "ekf", "gda", "ahf") if k in ps):
        print(f"| {name.upper()} | python | {ps[name]:.2f} | {ps[name] / ekf:.2f} | {PAPER_MS[name]} | "
              f"{PAPER_MS[name] / PAPER_MS['ekf']:.2f} |")
    if "ahf_paper" in ps:
        print(f"| AHF, paper's filter (extensions off) | python | {ps['ahf_paper']:.2f} | {ps['ahf_paper'] / ekf:.2f} "
              f"| {PAPER_MS['ahf']} | {PAPER_MS['ahf'] / PAPER_MS['ekf']:.2f} |")
    if "ahf_c" in ps:
        print(f"| AHF | compiled | {ps['ahf_c']:.2f} | {ps['ahf_c'] / ekf:.2f} | | |")
    if "ahf" not in ps:
        print("\nAHF not available (hmcs_daemon.fusion.ahf does not import): no AHF rows")
        return
    # the paper's claim (Table 2, 4.7 ms against 6.3: "25 %" less than the EKF) is about its own
    # filter; the default filter adds the extensions of docs/ahf.md and is held to the same bound
    bound = PAPER_MS["ahf"] / PAPER_MS["ekf"]
    print()
    if "ahf_paper" in ps:
        r = ps["ahf_paper"] / ekf
        print(f"AHF (paper's filter) / EKF (python) = {r:.2f}: {'meets' if r <= 0.75 else 'MISSES'} the paper's "
              f"claim <= 0.75 (4.7 / 6.3 = {bound:.3f})")
    ratio = ps["ahf"] / ekf
    verdict = "meets" if ratio <= 0.75 else "MISSES"
    print(f"AHF (defaults, extensions on) / EKF (python) = {ratio:.2f}: {verdict} the target <= 0.75")

    print("\n## Against peers, measured in this run\n")
    print("| comparison | ours | peer | ratio ours/peer | target |")
    print("|---|---:|---:|---:|---|")
    if "imufusion" in ps and ("ahf" in ps or "ahf_c" in ps):
        best = "ahf_c" if "ahf_c" in ps else "ahf"
        r = ps[best] / ps["imufusion"]
        print(f"| per sample: AHF ({'compiled' if best == 'ahf_c' else 'python'}) vs imufusion.Ahrs.update | "
              f"{ps[best]:.2f} us | {ps['imufusion']:.2f} us | {r:.2f} | <= 1 ({'met' if r <= 1 else 'missed'}) |")
        if best == "ahf_c" and "ahf" in ps:
            r = ps["ahf"] / ps["imufusion"]
            print(f"| per sample: AHF (python) vs imufusion.Ahrs.update | {ps['ahf']:.2f} us | "
                  f"{ps['imufusion']:.2f} us | {r:.2f} | |")
    else:
        print("| per sample vs imufusion | | not installed | | |")
    n = cfg["batch"]
    if "ahf" not in ba:
        pass
    elif "vqf_offline" in ba:
        ours, peer = ba["ahf"]["samples_per_s"], ba["vqf_offline"]["samples_per_s"]
        r = ours / peer
        print(f"| batch of {n:.0e}: AHF update_batch ({ba['ahf']['backend']}) vs vqf.offlineVQF, samples/s | "
              f"{ours:.3g} | {peer:.3g} | {r:.2f} | >= 2 ({'met' if r >= 2 else 'missed'}) |")
    else:
        print(f"| batch of {n:.0e}: AHF update_batch ({ba['ahf']['backend']}) | {ba['ahf']['samples_per_s']:.3g} /s | "
              "vqf not installed | | |")
    fz = results.get("fuse")
    if fz:
        per_row = fz["cpu_s"] / fz["rows"] * 1e6
        target = fz["cpu_s"] * 1e6 / fz["rows"] <= 5.0  # 5 s per 10^6 rows
        print(f"| hmcs fuse, {fz['rows']:.0e} rows ({fz['mb_in']:.0f} MB in, {fz['mb_out']:.0f} MB out), CPU s "
              f"(user+sys, whole command) | {fz['cpu_s']:.2f} s ({per_row:.2f} us/row; wall {fz['wall_s']:.2f} s) | "
              f"per-sample path {fz['reference_us_per_row']:.1f} us/row ({fz['reference_rows']} rows) | "
              f"{per_row / fz['reference_us_per_row']:.3f} | < 5 s per 1e6 rows "
              f"({'met' if target else 'missed'}) |")
        if not fz["compiled_io"]:
            print("\n(hmcs fuse ran without the compiled CSV module: pure-Python I/O)")
    for name, why in results.get("skipped", {}).items():
        print(f"\nskipped {name}: {why}")
    print(f"\n(python {cfg['python']}, numpy {cfg['numpy']}, AHF compiled backend "
          f"{'available' if cfg['ahf_compiled'] else 'not built'}; CPU times; load average "
          f"{' '.join(f'{x:.2f}' for x in cfg.get('loadavg', []))})")


if __name__ == "__main__":
    raise SystemExit(main())
