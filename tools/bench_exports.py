"""What the live exports cost per body frame: the OpenSense ``.sto`` row, the BVH frame and one VMC
bundle, for the arm and the full-body templates.

    python3 tools/bench_exports.py [--frames N] [--out DIR]

CPU time (``time.process_time``: user + system of this process) per frame, the mean over ``--frames``
frames written one at a time as ``hmcs run`` writes them, and the share of one core that the body's
rate (100 Hz for the files, 60 Hz for VMC) takes. The load average is printed, the machine may be
shared. The files go to ``--out`` (a temporary folder by default), never into the source tree.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from drivers.errors import HMCSError  # noqa: E402
from hmcs_daemon.body.skeleton import load_body  # noqa: E402
from hmcs_daemon.export.bvh import BvhWriter  # noqa: E402
from hmcs_daemon.export.opensense import StoWriter, imu_columns  # noqa: E402
from hmcs_daemon.fusion import quaternion as Q  # noqa: E402


def per_frame(fn, frames: int) -> float:
    """Mean CPU seconds of ``fn(i)`` over ``frames`` calls."""
    t0 = time.process_time()
    for i in range(frames):
        fn(i)
    return (time.process_time() - t0) / frames


def body_costs(name: str, frames: int, rng: np.random.Generator, out: Path, vmc_mapping) -> tuple:
    """The body template ``name``: its segment count and the CPU seconds per frame of the ``.sto`` row,
    the BVH frame and the VMC bundle (NaN when ``vmc_mapping`` is None), over ``frames`` random frames."""
    sk = load_body(name)
    qs = {s.name: Q.normalize(rng.normal(size=(frames, 4))) for s in sk.segments}
    sto = StoWriter(out / f"{name}.sto", imu_columns(sk, {s.name: s.name for s in sk.segments}), 100.0)
    bvh = BvhWriter(out / f"{name}.bvh", sk, 100.0)
    t = np.arange(frames) / 100.0
    c_sto = per_frame(lambda i: sto.write(t[i:i + 1], {k: v[i:i + 1] for k, v in qs.items()}), frames)
    c_bvh = per_frame(lambda i: bvh.write(t[i:i + 1], {k: v[i:i + 1] for k, v in qs.items()}), frames)
    sto.close()
    bvh.close()
    c_vmc = float("nan")
    if vmc_mapping is not None:
        vm = vmc_mapping(sk)
        c_vmc = per_frame(lambda i: vm.bundle(t[i], {k: v[i] for k, v in qs.items()}), frames)
    return len(sk.segments), c_sto, c_bvh, c_vmc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=2000, help="frames per measurement (default 2000)")
    p.add_argument("--out", help="folder for the files written (default: a temporary folder)")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="hmcs-bench-exports-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; {args.frames} frames each; files in {out}")
    rng = np.random.default_rng(0)
    try:
        from hmcs_daemon.export.vmc import VmcMapping, require_python_osc

        require_python_osc()
    except HMCSError as err:
        VmcMapping = None
        print(f"VMC skipped: {err}")
    print(f"{'body':10s} {'segments':>8s} {'.sto row':>10s} {'BVH frame':>10s} {'VMC bundle':>11s}  share of a core")
    for name in ("arm", "full_body"):
        segments, c_sto, c_bvh, c_vmc = body_costs(name, args.frames, rng, out, VmcMapping)
        share = 100 * (100 * (c_sto + c_bvh) + 60 * (c_vmc if c_vmc == c_vmc else 0.0))
        print(f"{name:10s} {segments:8d} {1e6 * c_sto:8.0f} us {1e6 * c_bvh:8.0f} us {1e6 * c_vmc:9.0f} us  "
              f"{share:.1f} % (files at 100 Hz + VMC at 60 Hz)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
