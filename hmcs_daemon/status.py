"""The one-line-per-node status the CLI shows while running (rate, errors, latency)."""

from __future__ import annotations

import math
from typing import Sequence, TextIO

from hmcs_daemon.sinks.base import OutputStatus
from hmcs_daemon.supervisor import NodeStatus


def format_line(s: NodeStatus, name_width: int = 10) -> str:
    """One node's status, for example
    ``upper_arm  up    100.0 Hz  out 1234  drop 0  lost 0  stale 0  crc 0  resync 0  reconn 0  err 0  lat 0.8/2.1 ms``
    (``lost``: sent by the node, never arrived; ``stale``: arrived with a device time that did not advance;
    ``err``: pipeline errors, frames of unknown node ids and units the decoder rejected)."""
    if math.isnan(s.latency_ms_median):
        lat = "lat -"
    else:
        lat = f"lat {s.latency_ms_median:.1f}/{s.latency_ms_p99:.1f} ms"
    line = (f"{s.name:<{name_width}} {s.state:<10} {s.rate_hz:6.1f} Hz  out {s.outputs}  drop {s.drops}  "
            f"lost {s.lost}  stale {s.stale}  crc {s.crc_errors}  resync {s.resyncs}  reconn {s.reconnects}  err {s.errors}  {lat}")
    if s.last_error:
        line += f"  ({s.last_error})"
    return line


def format_outputs(outputs: Sequence[OutputStatus]) -> str | None:
    """One line for the outputs that failed or shed rows, for example
    ``outputs: recorder FAILED (/x/a.dump: No space left on device (errno 28))  RerunSink shed 12``;
    ``None`` while every output keeps up."""
    parts = []
    for o in outputs:
        if o.failure is not None:
            parts.append(f"{o.name} FAILED ({o.failure})")
        elif o.shed:
            parts.append(f"{o.name} shed {o.shed}")
    return "outputs: " + "  ".join(parts) if parts else None


def format_block(statuses: Sequence[NodeStatus], outputs: Sequence[OutputStatus] = ()) -> list[str]:
    """Every node's line, names aligned, then the outputs line when an output failed or shed rows."""
    width = max((len(s.name) for s in statuses), default=4)
    lines = [format_line(s, width) for s in statuses]
    extra = format_outputs(outputs)
    if extra is not None:
        lines.append(extra)
    return lines


class StatusPrinter:
    """Writes the status block to a terminal, redrawing it in place (ANSI cursor movement); on a
    stream that is not a terminal it writes a new block each time it is called.

    :param stream: where to write (``sys.stderr`` in the CLI).
    :param width: longest line written; longer lines are cut so a redraw never wraps.
    :param plain_every: on a stream that is not a terminal (a log file, journald), write only every
        ``plain_every``-th block, so logs stay readable.
    """

    def __init__(self, stream: TextIO, width: int = 160, plain_every: int = 10) -> None:
        if plain_every < 1:
            raise ValueError(f"plain_every must be >= 1, got {plain_every!r}")
        self.stream = stream
        self.width = width
        self.plain_every = plain_every
        self._tty = bool(getattr(stream, "isatty", lambda: False)())
        self._drawn = 0
        self._calls = 0

    def show(self, statuses: Sequence[NodeStatus], force: bool = False,
             outputs: Sequence[OutputStatus] = ()) -> None:
        """Draw the block (``force``: also on a plain stream between its ``plain_every`` blocks)."""
        self._calls += 1
        if not self._tty and not force and (self._calls - 1) % self.plain_every:
            return
        lines = [ln[: self.width] for ln in format_block(statuses, outputs)]
        if self._tty:
            if self._drawn:
                self.stream.write(f"\x1b[{self._drawn}F")  # up to the first line of the last block
            lines += [""] * (self._drawn - len(lines))  # clear lines a shorter block leaves
            self.stream.write("".join(f"\x1b[2K{ln}\n" for ln in lines))
            self._drawn = len(lines)
        else:
            self.stream.write("".join(f"{ln}\n" for ln in lines))
        self.stream.flush()

    def done(self) -> None:
        """Leave the last block on screen."""
        self._drawn = 0
