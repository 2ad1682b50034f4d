"""Decoder throughput: HMCS node frames per second on one core, against 100 nodes x 100 Hz.

    python3 tools/bench_decode.py [--frames 200000] [--repeat 3]

Scenarios: one clean stream fed in large chunks; Bluetooth-like chunking (random 1..200-byte pieces);
a garbage-laden stream (about 30 % junk bytes between frames); bit-flipped frames; and 100 decoders
(one per node) each fed one frame per call, the daemon's worst case. The WitMotion and text decoders
are listed for comparison (their units are samples per second). Each line prints the best of
``--repeat`` runs and its ratio to the 1e4 frames/s target.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from drivers.formats import create_decoder  # noqa: E402
from drivers.formats.node_frame import FLAG_MAG_FRESH, encode_imu_frame, pack_fs  # noqa: E402
from drivers.formats.witmotion import encode_packet  # noqa: E402

TARGET = 1e4  # frames/s: 100 nodes x 100 Hz


def make_frames(n: int, node_id: int = 1, seed: int = 0) -> list[bytes]:
    rng = random.Random(seed)
    fs = pack_fs(2, 3, 1)
    return [encode_imu_frame(node_id, k, 10_000 * k, (rng.randint(-4000, 4000), rng.randint(-4000, 4000), 4096),
                             rng.randint(-500, 500), (rng.randint(-900, 900), 0, 5), (200, 30, -400),
                             FLAG_MAG_FRESH if k % 4 != 3 else 0, fs) for k in range(n)]


def chunked(data: bytes, rng: random.Random, lo: int, hi: int) -> list[bytes]:
    out, pos = [], 0
    while pos < len(data):
        n = rng.randint(lo, hi)
        out.append(data[pos:pos + n])
        pos += n
    return out


def timed(feed_chunks, make_decoder, repeat: int) -> tuple[float, int]:
    """Best wall time over ``repeat`` runs and the number of samples decoded."""
    best, n_out = float("inf"), 0
    for _ in range(repeat):
        dec = make_decoder()
        t0 = time.perf_counter()
        n = 0
        for chunk in feed_chunks:
            n += len(dec.feed(chunk, 0.0))
        best = min(best, time.perf_counter() - t0)
        n_out = n
    return best, n_out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000, help="frames per scenario")
    ap.add_argument("--repeat", type=int, default=3, help="runs per scenario (best is reported)")
    args = ap.parse_args(argv)
    rng = random.Random(1)
    frames = make_frames(args.frames)
    clean = b"".join(frames)

    garbage = bytearray()
    for f in frames:
        if rng.random() < 0.3:
            garbage += rng.randbytes(rng.randint(1, 70))
        garbage += f
    flipped = bytearray(clean)
    for _ in range(args.frames // 20):  # about 5 % of frames hit
        i = rng.randrange(len(flipped))
        flipped[i] ^= 1 << rng.randrange(8)

    scenarios = [
        ("clean, 64 kB chunks", chunked(clean, rng, 65536, 65536)),
        ("clean, 1..200 B chunks (Bluetooth-like)", chunked(clean, rng, 1, 200)),
        ("clean, 1 frame per feed", frames),
        ("~30 % garbage bytes, 1..200 B chunks", chunked(bytes(garbage), rng, 1, 200)),
        ("5 % bit-flipped frames, 4 kB chunks", chunked(bytes(flipped), rng, 4096, 4096)),
    ]
    print(f"HMCS node frame decoder, {args.frames} frames per scenario, target {TARGET:.0f} frames/s")
    print(f"{'scenario':44s} {'frames/s':>12s} {'x target':>9s}")
    worst = float("inf")
    for label, chunks in scenarios:
        dt, n = timed(chunks, lambda: create_decoder("hmcs"), args.repeat)
        rate = n / dt
        worst = min(worst, rate)
        print(f"{label:44s} {rate:12.0f} {rate / TARGET:9.1f}")

    # 100 nodes, each with its own decoder, one frame per feed (the daemon's per-node layout)
    per_node = max(1, args.frames // 100)
    node_frames = [make_frames(per_node, node_id=i, seed=i) for i in range(100)]
    best = float("inf")
    for _ in range(args.repeat):
        decs = [create_decoder("hmcs", node_id=i) for i in range(100)]
        t0 = time.perf_counter()
        n = 0
        for k in range(per_node):
            for i in range(100):
                n += len(decs[i].feed(node_frames[i][k], 0.0))
        best = min(best, time.perf_counter() - t0)
    rate = n / best
    worst = min(worst, rate)
    print(f"{'100 decoders, 1 frame per feed each':44s} {rate:12.0f} {rate / TARGET:9.1f}")

    wit_period = b"".join(encode_packet(t, (100, -200, 2048, 2500)) for t in (0x51, 0x52, 0x53, 0x54, 0x59))
    wit = wit_period * (args.frames // 4)
    dt, n = timed(chunked(wit, rng, 1, 200), lambda: create_decoder("witmotion"), args.repeat)
    print(f"{'witmotion (5 packets/sample), 1..200 B':44s} {n / dt:12.0f} {n / dt / TARGET:9.1f}")
    lines = b"a/g:\t-1234\t567\t16384\t131\t-262\t0\r\n" * (args.frames // 4)
    dt, n = timed(chunked(lines, rng, 1, 200), lambda: create_decoder("i2cdevlib"), args.repeat)
    print(f"{'i2cdevlib text lines, 1..200 B':44s} {n / dt:12.0f} {n / dt / TARGET:9.1f}")
    print(f"slowest node-frame scenario: {worst:.0f} frames/s = {worst / TARGET:.1f} x the 100-node target")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
