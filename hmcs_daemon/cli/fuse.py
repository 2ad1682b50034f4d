"""``hmcs fuse IN.csv -o OUT.csv --filter ahf [--rate HZ]``: offline fusion of a CSV log."""

from __future__ import annotations

import argparse
import sys

HELP = "fuse a CSV log (t,gx,gy,gz,ax,ay,az,mx,my,mz) offline and write orientation + filter internals"

#: show a progress bar from this many rows on
_PROGRESS_ROWS = 20000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="IN.csv", help="input log: s, rad/s, m/s^2, uT (mx,my,mz may be empty)")
    parser.add_argument("-o", "--output", required=True, metavar="OUT.csv", help="output CSV")
    parser.add_argument("--filter", default="ahf", metavar="NAME",
                        help="filter from the registry: ahf (default), gda, hf, ekf")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="nominal sample rate (default: from the t column; required without it)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="filter parameter, repeatable (e.g. --param gain=0.05)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def _value(text: str):
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low == "none":
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _params(items: list[str]) -> dict:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--param expects NAME=VALUE, got {item!r}")
        out[name.strip()] = _value(value)
    return out


def _bar(done: int, total: int) -> None:
    if total < _PROGRESS_ROWS:
        return
    width = 40
    filled = width * done // max(total, 1)
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} rows")
    if done >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    """Malformed input raises FormatError (file and line named), reported by ``hmcs`` itself."""
    from hmcs_daemon import offline
    from hmcs_daemon.fusion import available

    if args.filter not in available():
        print(f"hmcs fuse: error: unknown filter {args.filter!r}; choose one of {', '.join(available())}",
              file=sys.stderr)
        return 2
    try:
        n = offline.fuse_file(args.input, args.output, args.filter, args.rate, _params(args.param),
                              progress=None if args.quiet else _bar)
    except ValueError as err:
        print(f"hmcs fuse: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"hmcs fuse: error: {err}", file=sys.stderr)
        return 1
    print(f"{args.input}: {n} rows fused with {args.filter} -> {args.output}")
    return 0
