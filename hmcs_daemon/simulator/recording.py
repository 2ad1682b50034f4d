"""Writing a simulated run to files: wire-format frames, ground truth, and ``hmcs fuse`` input.

Per node of a run, in ``out_dir`` (``PREFIX`` defaults to the scenario name):

- ``PREFIX_NODE.bin``: the byte stream the node would send, HMCS node frames v1
  (:func:`drivers.formats.node_frame.encode_imu_frame`: raw chip registers verbatim, ``seq``, ``t_dev_us``);
- ``PREFIX_NODE.dump``: the same frames as a recording file (:mod:`drivers.dump`), one frame per
  record arriving at its sample time, for ``hmcs replay``;
- ``PREFIX_NODE_truth.csv``: ``t,qw,qx,qy,qz`` (sensor to ENU), plus ``seg_qw..seg_qz`` (the body
  segment's frame) and ``elbow_deg`` when the scenario has them;
- ``PREFIX_NODE.csv``: the ``hmcs fuse`` input, ``t,gx,gy,gz,ax,ay,az,mx,my,mz`` in s, rad/s, m/s^2 and
  uT, with the magnetometer fields empty where no fresh valid reading arrived.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterator

import numpy as np

from drivers.formats.node_frame import encode_imu_frame
from hmcs_daemon.simulator.scenarios import SimResult
from hmcs_daemon.simulator.sensors import NodeTrace

log = logging.getLogger(__name__)

FUSE_HEADER = "t,gx,gy,gz,ax,ay,az,mx,my,mz"


def encode_frame(trace: NodeTrace, i: int, seq: int | None = None, t_dev_us: int | None = None,
                 node_id: int | None = None) -> bytes:
    """The wire frame of sample ``i``; ``seq``, ``t_dev_us`` and ``node_id`` override the recorded ones
    (a looping server, a node served under another id)."""
    a = trace.acc_counts[i]
    g = trace.gyr_counts[i]
    m = trace.mag_counts[i]
    return encode_imu_frame(
        trace.node_id if node_id is None else node_id,
        int(trace.seq[i] if seq is None else seq),
        int(trace.t_dev_us[i] if t_dev_us is None else t_dev_us),
        (int(a[0]), int(a[1]), int(a[2])),
        int(trace.temp_counts[i]),
        (int(g[0]), int(g[1]), int(g[2])),
        (int(m[0]), int(m[1]), int(m[2])),
        int(trace.flags[i]),
        trace.fs,
    )


def iter_frames(trace: NodeTrace) -> Iterator[bytes]:
    """Every frame of ``trace`` in order."""
    for i in range(len(trace)):
        yield encode_frame(trace, i)


def stream_bytes(trace: NodeTrace) -> bytes:
    """The whole byte stream of ``trace``."""
    return b"".join(iter_frames(trace))


def _fmt(x: float) -> str:
    return "" if not np.isfinite(x) else f"{x:.9g}"


def write_fuse_csv(trace: NodeTrace, path: str | Path) -> Path:
    """The ``hmcs fuse`` input CSV of ``trace`` (see the module docstring)."""
    path = Path(path)
    with path.open("w", encoding="ascii") as f:
        f.write(FUSE_HEADER + "\n")
        for i in range(len(trace)):
            row = [trace.t[i], *trace.gyr[i], *trace.acc[i], *trace.mag[i]]
            f.write(",".join(_fmt(float(v)) for v in row) + "\n")
    return path


def write_truth_csv(result: SimResult, node: str, path: str | Path) -> Path:
    """The ground-truth CSV of one node of ``result``."""
    tr = result.nodes[node]
    cols = ["t", "qw", "qx", "qy", "qz"]
    data = [tr.t[:, None], tr.q]
    if tr.segment_q is not None:
        cols += ["seg_qw", "seg_qx", "seg_qy", "seg_qz"]
        data.append(tr.segment_q)
    if "elbow_angle" in result.extra:
        cols.append("elbow_deg")
        data.append(np.degrees(result.extra["elbow_angle"])[:, None])
    arr = np.hstack(data)
    path = Path(path)
    np.savetxt(path, arr, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")
    return path


def write_recording(result: SimResult, out_dir: str | Path, prefix: str | None = None) -> dict[str, dict[str, Path]]:
    """Write every node of ``result`` into ``out_dir`` (created if missing).

    :returns: ``{node: {"bin": path, "dump": path, "truth": path, "csv": path}}``.
    """
    from drivers.dump import DumpWriter

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prefix = result.scenario if prefix is None else prefix
    paths: dict[str, dict[str, Path]] = {}
    for name, tr in result.nodes.items():
        stem = f"{prefix}_{name}"
        b = out / f"{stem}.bin"
        b.write_bytes(stream_bytes(tr))
        d = out / f"{stem}.dump"
        meta = {"simulated_scenario": result.scenario, "seed": result.seed, "node_id": tr.node_id}
        with DumpWriter(d, node=name, url=f"sim://{name}?scenario={result.scenario}", wire_format="hmcs",
                        metadata=meta) as w:
            for i, frame in enumerate(iter_frames(tr)):
                w.write(frame, float(tr.t[i]))
        paths[name] = {
            "bin": b,
            "dump": d,
            "truth": write_truth_csv(result, name, out / f"{stem}_truth.csv"),
            "csv": write_fuse_csv(tr, out / f"{stem}.csv"),
        }
        log.info("wrote %s (%d frames)", b, len(tr))
    return paths
