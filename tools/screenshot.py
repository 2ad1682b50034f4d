#!/usr/bin/env python3
"""Make the README picture: the demo in the real Rerun viewer, rendered on a machine without a display.

Usage (from the repository root)::

    python3 tools/screenshot.py                        # record the demo, render docs/images/demo.png
    python3 tools/screenshot.py --duration 30          # a longer recording (more history in the plots)
    python3 tools/screenshot.py --rrd some.rrd         # render an existing recording instead
    python3 tools/screenshot.py --source synthetic     # do not run the daemon (see below)
    python3 tools/screenshot.py --out /tmp/x.png --window-size 1920x1080 --keep-rrd /tmp/demo.rrd

Steps:

1. Record: ``--source daemon`` runs ``hmcs run --save PATH --duration S`` (the built-in demo: two
   simulated arm nodes behind pseudo-terminals, the real serial transport and decoder, the AHF, the
   Rerun sink). ``--source synthetic`` skips the transports: the simulator's ``arm_swing`` traces go
   through the AHF and :class:`RerunSink` in this process, with the arm skeleton of the body model.
   ``auto`` (the default) tries the daemon and falls back to synthetic.
2. Render: ``rerun rrd optimize`` (fewer, larger chunks load before the viewer takes its picture), then
   ``rerun PATH --screenshot-to OUT --window-size WxH`` under Xvfb (``xvfb-run``), with
   software Vulkan (Mesa's lavapipe; the viewer's OpenGL path does not work on llvmpipe). The viewer
   gets a private HOME and XDG folders in a temporary directory, so nothing is written to the user's
   home (settings, analytics id, caches).

Needs the Debian/Ubuntu packages ``xvfb xauth mesa-vulkan-drivers libvulkan1``; the script checks for
them and prints the ``apt-get`` line when one is missing. With Pillow installed (a bench extra) the PNG is
reduced to 256 colours (about 250 kB instead of 1 MB; ``--full-colour`` keeps it as rendered). Rendering takes about 15 s on 2 cores.
Exit status 0 when the picture was written, 2 when something it needs is missing, 1 on failure.
"""

from __future__ import annotations

import argparse
import glob
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = "xvfb xauth mesa-vulkan-drivers libvulkan1"


def missing_requirements() -> list[str]:
    """Human-readable list of what rendering needs and is not installed."""
    missing = []
    if shutil.which("xvfb-run") is None or shutil.which("Xvfb") is None:
        missing.append("xvfb (xvfb-run, Xvfb)")
    if shutil.which("xauth") is None:
        missing.append("xauth")
    icds = glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json") + glob.glob("/etc/vulkan/icd.d/lvp_icd*.json")
    if not icds:
        missing.append("mesa-vulkan-drivers (lavapipe software Vulkan)")
    libs = glob.glob("/usr/lib/*/libvulkan.so.1") + glob.glob("/lib/*/libvulkan.so.1") + glob.glob("/usr/lib/libvulkan.so.1")
    if not libs:
        missing.append("libvulkan1 (the Vulkan loader)")
    return missing


def record_daemon(rrd: Path, duration: float) -> bool:
    """Run the built-in demo through the daemon for ``duration`` seconds, saving to ``rrd``."""
    cmd = [sys.executable, "-m", "hmcs_daemon.cli.main", "run", "--save", str(rrd), "--duration", str(duration),
           "--no-status"]
    print("recording:", " ".join(cmd[1:]))
    try:
        res = subprocess.run(cmd, cwd=REPO, timeout=duration + 60, capture_output=True, text=True)
    except (OSError, subprocess.TimeoutExpired) as err:
        print(f"the daemon did not run: {err}")
        return False
    if res.returncode != 0 or not rrd.is_file():
        print(f"the daemon failed (exit {res.returncode}):\n{res.stderr[-2000:]}")
        return False
    return True


def record_synthetic(rrd: Path, duration: float) -> None:
    """The simulator's two-node arm, fused by the AHF, with the arm skeleton, saved through RerunSink."""
    sys.path.insert(0, str(REPO))
    import numpy as np

    from drivers.sample import Sample
    from hmcs_daemon.body.joints import body_angles
    from hmcs_daemon.body.skeleton import load_body
    from hmcs_daemon.fusion import base
    from hmcs_daemon.fusion import quaternion as Q
    from hmcs_daemon.simulator.scenarios import simulate
    from hmcs_daemon.sinks.base import NodeOutput
    from hmcs_daemon.sinks.rerun import RerunSink

    sim = simulate("arm_swing", duration=max(15.0, duration))
    body = load_body("arm")
    # the simulator's segment frame (x right, y forward, z up the limb) to the body model's
    # (X forward, Y up the limb, Z right): columns are the body model's axes in simulator coordinates
    q_sim_body = Q.from_matrix(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    names = list(sim.nodes)
    sink = RerunSink(save=rrd, nodes=names)
    filters = {n: base.create("ahf", sample_rate=sim.rate) for n in names}
    n_samples = len(sim.t)
    for i in range(n_samples):
        t = float(sim.t[i])
        q_segments = {}
        for name in names:
            tr = sim.nodes[name]
            mag = None if np.any(np.isnan(tr.mag[i])) else tr.mag[i]
            f = filters[name]
            q = f.update(tr.gyr[i], tr.acc[i], mag, 1.0 / sim.rate)
            s = Sample(node_id=tr.node_id, seq=i, t_dev=t, t_host=float("nan"), gyr=tr.gyr[i], acc=tr.acc[i],
                       mag=mag, temp=float(tr.temp[i]))
            sink.handle(NodeOutput(node=name, segment=name, sample=s, q_sensor=q, q_segment=q,
                                   euler_deg=Q.to_euler_deg(q), internals=f.internals,
                                   counters={"samples": i + 1}))
            if tr.segment_q is not None and name in body.names:
                q_segments[name] = Q.multiply(tr.segment_q[i], q_sim_body)
        if q_segments:
            sink.handle_skeleton(t, body.joint_positions(q_segments, forward="+y"),
                                 body_angles(body, q_segments, forward="+y"))
    sink.close(timeout=30)


def _rerun() -> list[str]:
    rerun = shutil.which("rerun")
    return [rerun] if rerun else [sys.executable, "-m", "rerun"]


def optimize(rrd: Path, out: Path) -> Path:
    """Compact the recording's chunks (``rerun rrd optimize``): the viewer takes its screenshot after a
    fixed number of frames, and a file of many small chunks is not fully loaded by then."""
    res = subprocess.run([*_rerun(), "rrd", "optimize", str(rrd), "-o", str(out)], capture_output=True, text=True,
                         timeout=300)
    if res.returncode != 0 or not out.is_file():
        print(f"rerun rrd optimize failed (exit {res.returncode}); rendering the recording as it is")
        return rrd
    return out


def render(rrd: Path, out: Path, window_size: str) -> bool:
    """Render ``rrd`` in the viewer under Xvfb and write the PNG ``out``."""
    width, height = (int(v) for v in window_size.split("x"))
    out.parent.mkdir(parents=True, exist_ok=True)
    viewer = _rerun()
    with tempfile.TemporaryDirectory(prefix="hmcs-shot-") as home:
        rrd = optimize(rrd, Path(home) / "optimized.rrd")
        env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
        env.update(HOME=home, XDG_CONFIG_HOME=f"{home}/config", XDG_CACHE_HOME=f"{home}/cache",
                   XDG_DATA_HOME=f"{home}/data", XDG_STATE_HOME=f"{home}/state", XDG_RUNTIME_DIR=home)
        env.setdefault("WGPU_BACKEND", "vulkan")
        # the X pointer starts at the middle of the screen; the viewer draws at twice the window size on
        # Xvfb: a screen five times the window keeps the pointer off it (else a hover shows in the picture)
        cmd = ["xvfb-run", "-a", "-s", f"-screen 0 {5 * width}x{5 * height}x24", *viewer, str(rrd),
               "--screenshot-to", str(out), "--window-size", window_size]
        print("rendering:", " ".join(cmd))
        try:
            res = subprocess.run(cmd, env=env, timeout=300, capture_output=True, text=True)
        except subprocess.TimeoutExpired:
            print("the viewer did not finish within 300 s")
            return False
    if res.returncode != 0 or not out.is_file():
        print(f"the viewer failed (exit {res.returncode}):\n{res.stderr[-3000:]}")
        return False
    return True


def shrink(png: Path) -> None:
    """Re-save the picture with a 256-colour palette (about a quarter of the size, no visible change for
    the viewer's flat colours) when Pillow is installed; leave it as it is otherwise."""
    try:
        from PIL import Image
    except ImportError:
        print("Pillow not installed: the picture is left at full colour depth")
        return
    with Image.open(png) as im:
        small = im.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT)
    small.save(png, optimize=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(REPO / "docs" / "images" / "demo.png"), help="PNG to write")
    p.add_argument("--rrd", help="render this recording instead of making one")
    p.add_argument("--source", choices=("auto", "daemon", "synthetic"), default="auto")
    p.add_argument("--duration", type=float, default=20.0, help="seconds to record (default 20)")
    p.add_argument("--window-size", default="1400x800", help="viewer size in points, WxH (default 1400x800)")
    p.add_argument("--keep-rrd", metavar="PATH", help="keep the recording at PATH")
    p.add_argument("--full-colour", action="store_true", help="do not reduce the PNG to 256 colours")
    args = p.parse_args(argv)
    if "x" not in args.window_size or not all(v.isdigit() for v in args.window_size.split("x")):
        p.error(f"--window-size must look like 1400x800, got {args.window_size!r}")

    missing = missing_requirements()
    if missing:
        print("missing: " + ", ".join(missing))
        print(f"install with: sudo apt-get update && sudo apt-get install -y {PACKAGES}")
        return 2

    with tempfile.TemporaryDirectory(prefix="hmcs-rrd-") as tmp:
        if args.rrd:
            rrd = Path(args.rrd)
            if not rrd.is_file():
                print(f"no such recording: {rrd}")
                return 2
        else:
            rrd = Path(args.keep_rrd) if args.keep_rrd else Path(tmp) / "demo.rrd"
            rrd.parent.mkdir(parents=True, exist_ok=True)
            ok = args.source != "synthetic" and record_daemon(rrd, args.duration)
            if not ok:
                if args.source == "daemon":
                    return 1
                print("recording the synthetic arm instead")
                record_synthetic(rrd, args.duration)
        out = Path(args.out)
        if not render(rrd, out, args.window_size):
            return 1
    if not args.full_colour:
        shrink(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
