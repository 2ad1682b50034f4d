"""``hmcs calibrate gyro|accel|mag|npose``: fit a node's sensor calibration or a session's alignment.

Each sensor step reads recordings (the ``hmcs fuse`` CSV ``t,gx,gy,gz,ax,ay,az,mx,my,mz``, or dump /
raw byte files), prints a quality report and writes (or updates) the node's calibration file. A
refusal (data that cannot support a fit) prints the reason and exits with status 1.
See docs/calibration.md.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

HELP = "calibrate a node's sensors (gyro, accel, mag) or the sensor-to-segment alignment (npose)"


def _pair(text: str) -> tuple[str, str]:
    k, sep, v = text.partition("=")
    if not sep or not k or not v:
        raise argparse.ArgumentTypeError(f"expected NODE=VALUE, got {text!r}")
    return k, v


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--node", required=True, help="the node's name (as in the config); written into the file")
    p.add_argument("--out", type=Path, help="calibration file to write or update (default: the one the --config "
                                            "names for the node, else calibration/NODE.toml)")
    p.add_argument("--replace", action="store_true",
                   help="overwrite an existing file instead of updating its other sections")
    p.add_argument("--config", type=Path, help="take the node's full-scale settings from this config file")
    p.add_argument("--gyro-dps", type=int, help="gyro full scale the recording was made with, deg/s")
    p.add_argument("--accel-g", type=int, help="accel full scale, g")
    p.add_argument("--mag-gain", type=int, help="HMC5883L gain code GN 0..7")
    p.add_argument("--format", dest="wire_format", help="wire format of dump files (default from the dump, else hmcs)")
    p.add_argument("--node-id", type=int, help="node id to pick from a dump of a link carrying several")
    p.add_argument("--start", type=float, help="use samples from this many seconds into the recording")
    p.add_argument("--end", type=float, help="use samples up to this many seconds into the recording")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="step", metavar="STEP", required=True)
    p = sub.add_parser("gyro", help="gyroscope bias from a recording of the node lying still (5-10 s)")
    p.add_argument("recording", type=Path, help="dump (.dump/.bin) or fuse-format CSV of the node lying still")
    _add_common(p)
    p = sub.add_parser("accel", help="accelerometer offset and scale from six still poses (each axis up and down)")
    p.add_argument("recording", type=Path, nargs="+", help="one recording with all poses, or one per pose")
    p.add_argument("--misalignment", action="store_true", help="also fit cross-axis misalignment (9+ poses)")
    p.add_argument("--gravity", type=float, default=9.80665, help="local gravity, m/s^2")
    _add_common(p)
    p = sub.add_parser("mag", help="magnetometer hard/soft iron from a recording turned through all orientations")
    p.add_argument("recording", type=Path,
                   help="dump (.dump/.bin) or fuse-format CSV of the node turned through many orientations")
    p.add_argument("--field-norm", type=float, help="local field magnitude, uT (default: the sensor's own mean)")
    p.add_argument("--min-coverage", type=float, default=0.4, help="fewest fraction of the sphere covered (0..1)")
    _add_common(p)
    p = sub.add_parser("npose", help="sensor-to-segment alignment from a held N-pose or T-pose")
    p.add_argument("--node", dest="nodes", nargs=3, action="append", required=True,
                   metavar=("NAME", "SEGMENT", "RECORDING"), help="a node, its segment and its recording (repeat)")
    p.add_argument("--body", default="arm", help="body template name or body TOML file (default arm)")
    p.add_argument("--pose", choices=("npose", "tpose"), default="npose")
    p.add_argument("--forward", default="+x", help="world axis the subject faces after the reset: +x -x +y -y, or yaw deg")
    p.add_argument("--heading", choices=("shared", "per_node"), default="shared",
                   help="shared: 9-axis, one heading from --reference; per_node: 6-axis, each node's own")
    p.add_argument("--reference", help="node whose forward axis gives the shared heading (default the first)")
    p.add_argument("--forward-axis", action="append", default=[], metavar="NODE=AXIS", type=_pair,
                   help="sensor axis (+x..-z) pointing forward in the pose (default +x)")
    p.add_argument("--subject-yaw", type=float, help="the subject's facing direction, deg from East (skips the axis)")
    p.add_argument("--filter", default="ahf", help="orientation filter used to get the sensor orientations")
    p.add_argument("--calibration", action="append", default=[], metavar="NODE=FILE", type=_pair,
                   help="apply this sensor calibration file to the node's recording first")
    p.add_argument("--window", type=float, default=2.0, help="seconds of the held pose to average (default 2)")
    p.add_argument("--end", type=float, help="the pose ends this many seconds into the recordings (default: the end)")
    p.add_argument("--out", type=Path, default=Path("alignment.toml"), help="alignment file to write")
    p.add_argument("--format", dest="wire_format", help="wire format of dump files")


def _full_scale(args):
    from hmcs_daemon.calibration.files import FullScale
    from hmcs_daemon.config import Ranges

    r = Ranges()
    gyro, accel, mag = r.gyro_dps, r.accel_g, r.mag_gain
    if args.config is not None:
        from hmcs_daemon.config import load

        cfg = load(args.config)
        try:
            rn = cfg.node(args.node).ranges
        except KeyError:
            from hmcs_daemon.errors import ConfigError

            raise ConfigError(f"{args.config}: no node named {args.node!r}") from None
        gyro, accel, mag = rn.gyro_dps, rn.accel_g, rn.mag_gain
        if args.out is None and cfg.node(args.node).calibration is not None:
            args.out = cfg.node(args.node).calibration  # the file the config names for this node
    gyro = args.gyro_dps if args.gyro_dps is not None else gyro
    accel = args.accel_g if args.accel_g is not None else accel
    mag = args.mag_gain if args.mag_gain is not None else mag
    try:
        return FullScale(gyro, accel, mag)
    except ValueError as err:
        from hmcs_daemon.errors import ConfigError

        raise ConfigError(f"full-scale settings: {err}") from None


def _read(args, path: Path, fs=None):
    from hmcs_daemon.calibration.recording import read_recording

    rec = read_recording(path, args.wire_format, getattr(args, "node_id", None), fs)
    if getattr(args, "start", None) is not None or getattr(args, "end", None) is not None:
        rec = rec.window(args.start, args.end)
    return rec


def _write(args, fs, **sections) -> Path:
    from hmcs_daemon.calibration.files import CalibrationFile, load_calibration, now_iso, save_calibration

    out = args.out if args.out is not None else Path("calibration") / f"{args.node}.toml"
    new = CalibrationFile(node=args.node, full_scale=fs, date=now_iso(), **sections)
    if out.exists() and not args.replace:
        # keep the other sections; refuses (naming both settings) when the file is for other ranges
        new = load_calibration(out, full_scale=fs, node=args.node).merged(new)
    save_calibration(new, out)
    return out


def _gyro(args) -> int:
    import numpy as np

    from hmcs_daemon.calibration.files import GyroCal
    from hmcs_daemon.calibration.gyro_bias import bias_at_rest

    fs = _full_scale(args)
    rec = _read(args, args.recording, fs)
    est = bias_at_rest(rec.gyr, rec.acc, rec.rate, mag=rec.mag, temp=rec.temp)
    print(f"gyro bias    {np.array2string(np.degrees(est.bias), precision=4)} deg/s "
          f"({np.array2string(est.bias, precision=6)} rad/s)")
    print(f"noise        {np.array2string(np.degrees(est.std), precision=4)} deg/s RMS")
    print(f"samples      {est.n_samples} still of {len(rec.t)} ({est.n_samples / rec.rate:.1f} s)")
    if math.isfinite(est.temperature_c):
        print(f"temperature  {est.temperature_c:.1f} C")
    out = _write(args, fs, gyro=GyroCal(est.bias, est.temperature_c, est.n_samples))
    print(f"wrote {out}")
    return 0


def _accel(args) -> int:
    import numpy as np

    from hmcs_daemon.calibration.accel import classify_pose, fit_six_position, still_segments
    from hmcs_daemon.calibration.files import AccelCal

    fs = _full_scale(args)
    windows = []
    for path in args.recording:
        rec = _read(args, path, fs)
        segs = still_segments(rec.acc, rec.gyr, rec.rate)
        if len(args.recording) > 1 and segs:
            segs = [max(segs, key=len)]  # one recording per pose: its longest still part
        windows.extend(segs)
    print("still poses  " + ", ".join(f"{classify_pose(w.mean(axis=0))} ({len(w)})" for w in windows))
    fit = fit_six_position(windows, gravity=args.gravity, fit_misalignment=args.misalignment)
    print(f"model        {fit.model}")
    print(f"offset       {np.array2string(fit.offset, precision=4)} m/s^2")
    print(f"matrix       {np.array2string(fit.matrix, precision=5).replace(chr(10), chr(10) + ' ' * 13)}")
    print(f"residual     {fit.rms_residual:.4f} m/s^2 RMS of |a| - g over {len(windows)} poses")
    out = _write(args, fs, accel=AccelCal(fit.offset, fit.matrix, fit.model, fit.rms_residual))
    print(f"wrote {out}")
    return 0


def _mag(args) -> int:
    from hmcs_daemon.calibration.files import MagCal
    from hmcs_daemon.calibration.magnetometer import fit_magnetometer

    fs = _full_scale(args)
    if fs.mag_gain is None:
        from hmcs_daemon.errors import CalibrationError

        raise CalibrationError("the node has no magnetometer gain setting (a 6-axis node cannot be mag-calibrated)")
    rec = _read(args, args.recording, fs)
    fit = fit_magnetometer(rec.mag, field_norm=args.field_norm, min_coverage=args.min_coverage)
    print(fit.report())
    out = _write(args, fs, mag=MagCal(fit.hard_iron, fit.soft_iron, fit.field_norm, fit.rms_residual, fit.coverage,
                                      fit.n_samples))
    print(f"wrote {out}")
    return 0


def _npose(args) -> int:
    import numpy as np

    from hmcs_daemon.body.alignment import calibrate_pose, save_alignment
    from hmcs_daemon.body.skeleton import load_body
    from hmcs_daemon.calibration.apply import SensorCalibration
    from hmcs_daemon.calibration.files import load_calibration
    from hmcs_daemon.calibration.recording import read_recording
    from hmcs_daemon.fusion import create
    from hmcs_daemon.fusion import quaternion as Q

    body = load_body(args.body)
    cals = dict(args.calibration)
    axes = dict(args.forward_axis)
    forward = args.forward
    try:
        forward = float(forward)
    except ValueError:
        pass
    windows, segments = {}, {}
    for name, segment, path in args.nodes:
        rec = read_recording(Path(path), args.wire_format)
        gyr, acc, mag = rec.gyr, rec.acc, rec.mag
        if name in cals:
            g2, a2, m2 = SensorCalibration.from_file(load_calibration(cals[name], node=name)).apply(gyr, acc, mag)
            gyr, acc, mag = g2, a2, m2
        q = create(args.filter, sample_rate=rec.rate).update_batch(gyr, acc, mag, dt=np.diff(rec.t, prepend=rec.t[0] - 1 / rec.rate))
        rel = rec.t - rec.t[0]
        end = rel[-1] + 1e-9 if args.end is None else args.end
        keep = (rel >= end - args.window) & (rel < end)
        if keep.sum() < 10:
            from hmcs_daemon.errors import CalibrationError

            raise CalibrationError(f"{path}: fewer than 10 samples in the pose window ending at {end:.1f} s")
        windows[name] = q[keep]
        segments[name] = segment
    try:
        al = calibrate_pose(windows, segments, body, pose=args.pose, forward=forward, heading=args.heading,
                            reference=args.reference, forward_axes=axes, subject_yaw_deg=args.subject_yaw)
    except ValueError as err:  # a bad --forward or --forward-axis value
        from hmcs_daemon.errors import CalibrationError

        raise CalibrationError(f"npose: {err}") from None
    for name, a in al.nodes.items():
        rv = np.degrees(Q.to_rotation_vector(a.q_sb))
        print(f"{name:>12} -> {a.segment:<14} mounting {np.linalg.norm(rv):6.1f} deg about "
              f"{np.array2string(rv / max(np.linalg.norm(rv), 1e-12), precision=3)}, "
              f"held within {a.spread_deg:.2f} deg")
    out = save_alignment(al, args.out)
    print(f"wrote {out}")
    return 0


def _check_inputs(args) -> None:
    """Every recording named must exist before anything is computed (a missing one is bad usage, exit 2)."""
    from hmcs_daemon.errors import UsageError

    if args.step == "npose":
        paths = [Path(p) for _, _, p in args.nodes]
    else:
        paths = args.recording if isinstance(args.recording, list) else [args.recording]
    for p in paths:
        if not p.is_file():
            raise UsageError(f"{p}: no such recording" + (" (a folder: name the .dump file in it)" if p.is_dir() else ""))


def run(args) -> int:
    _check_inputs(args)
    return {"gyro": _gyro, "accel": _accel, "mag": _mag, "npose": _npose}[args.step](args)
