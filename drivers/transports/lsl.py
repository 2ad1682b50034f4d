"""``lsl://<source_id or name>``: a node read from another host's LSL samples stream.

The stream is one that ``hmcs run --lsl --lsl-samples`` publishes (type ``IMU``, the channels of
:data:`drivers.lsl.SAMPLE_CHANNELS`): calibrated SI samples with their device time and sequence
counter. :meth:`LslSource.open` resolves it by ``source_id`` first (``hmcs:<host>:<subject>:<node>:samples``,
stable across restarts), then by name (``<host>/<node>/samples``), and refuses a stream with other
channels. Each sample's LSL timestamp (the publisher's measurement time on its own ``local_clock``)
is corrected to this machine's LSL clock with the inlet's ``time_correction()`` and then expressed on
``time.monotonic()``, so the node's clock mapping sees the measurement time as its arrival time.

Losing the stream (the publisher stopped, or its host went away) raises ``LinkLostError`` from
:meth:`read_samples`; the supervisor counts it and reopens the link, which resolves the stream again.
The query ``?resolve_s=2`` sets how long :meth:`open` looks for the stream.
"""

from __future__ import annotations

import math
import time
from urllib.parse import parse_qsl, unquote

import numpy as np

from drivers.errors import LinkLostError, TransportError
from drivers.lsl import SAMPLE_CHANNELS, LslClock, import_pylsl
from drivers.sample import Sample
from drivers.transports.samples import SampleSource

#: how often the clock offset to the publisher is asked again (liblsl measures it in the background)
CORRECTION_PERIOD_S = 5.0


def parse_url(url: str) -> tuple[str, float]:
    """``(source_id or name, resolve_s)`` from an ``lsl://`` URL; ``ValueError`` saying what it should be."""
    if not url.startswith("lsl://"):
        raise ValueError(f"not an LSL URL: {url!r}")
    target, _, query = url[len("lsl://"):].partition("?")
    target = unquote(target)
    if not target:
        raise ValueError(f"{url!r}: no stream named (lsl://SOURCE_ID_OR_NAME, e.g. lsl://hmcs:pi1::forearm:samples)")
    resolve_s = 2.0
    for key, value in parse_qsl(query, keep_blank_values=True):
        if key != "resolve_s":
            raise ValueError(f"{url!r}: unknown option {key!r} (known: resolve_s)")
        try:
            resolve_s = float(value)
        except ValueError:
            raise ValueError(f"{url!r}: resolve_s={value!r} is not a number of seconds") from None
        if not (math.isfinite(resolve_s) and resolve_s > 0):
            raise ValueError(f"{url!r}: resolve_s must be > 0 seconds, got {value!r}")
    return target, resolve_s


class LslSource(SampleSource):
    """One node's samples from an LSL stream (see the module docstring).

    :param url: ``lsl://<source_id or name>[?resolve_s=SECONDS]``.
    :param node_id: the node id given to the samples (the link routes them to its one node).
    """

    def __init__(self, url: str, node_id: int = 0, pylsl=None) -> None:
        self.url = url
        self.target, self.resolve_s = parse_url(url)
        self.node_id = int(node_id)
        self._pylsl = pylsl
        self._inlet = None
        self._clock: LslClock | None = None
        self._correction = 0.0
        self._next_correction = 0.0
        self.stream_source_id = ""
        self.stream_name = ""

    @property
    def is_open(self) -> bool:
        return self._inlet is not None

    @property
    def correction(self) -> float:
        """The last clock correction, seconds to add to the publisher's timestamps."""
        return self._correction

    def open(self) -> None:
        lsl = self._pylsl or import_pylsl()
        self._pylsl = lsl
        if self._clock is None:
            self._clock = LslClock(lsl.local_clock)
        found = lsl.resolve_byprop("source_id", self.target, minimum=1, timeout=self.resolve_s)
        if not found:
            found = lsl.resolve_byprop("name", self.target, minimum=1, timeout=self.resolve_s)
        if not found:
            raise TransportError(f"{self.url}: no LSL stream with source_id or name {self.target!r} "
                                 f"(looked for {self.resolve_s:g} s)")
        info = found[0]
        inlet = lsl.StreamInlet(info, max_buflen=30, recover=False)
        try:
            full = inlet.info(timeout=max(2.0, self.resolve_s))
            labels = _channel_labels(full)
            want = [c for c, _ in SAMPLE_CHANNELS]
            if labels != want:
                raise TransportError(f"{self.url}: stream {info.name()!r} is not an HMCS samples stream "
                                     f"(channels {', '.join(labels) or 'unnamed'}; expected {', '.join(want)})")
            inlet.open_stream(timeout=max(2.0, self.resolve_s))
            self._correction = inlet.time_correction(timeout=max(2.0, self.resolve_s))
        except TransportError:
            inlet.close_stream()
            raise
        except Exception as err:  # liblsl's TimeoutError / LostError while setting up
            inlet.close_stream()
            raise TransportError(f"{self.url}: cannot subscribe to {info.name()!r}: {err}") from err
        self._next_correction = time.monotonic() + CORRECTION_PERIOD_S
        self.stream_source_id, self.stream_name = info.source_id(), info.name()
        self._inlet = inlet

    def read_samples(self, timeout: float = 0.1) -> list[Sample]:
        inlet = self._inlet
        if inlet is None:
            raise LinkLostError(f"{self.url}: not open")
        try:
            rows, stamps = inlet.pull_chunk(timeout=timeout, max_samples=1024)
            now = time.monotonic()
            if now >= self._next_correction:
                self._next_correction = now + CORRECTION_PERIOD_S
                self._correction = inlet.time_correction(timeout=0.5)
        except Exception as err:
            if type(err).__name__ in ("LostError", "TimeoutError"):
                raise LinkLostError(f"{self.url}: the LSL stream {self.stream_name!r} was lost") from err
            raise
        if not rows:
            return []
        to_host, corr, node_id = self._clock.to_host, self._correction, self.node_id
        out = []
        for r, ts in zip(rows, stamps):
            fresh = r[9] >= 0.5
            out.append(Sample(node_id, int(r[11]) & 0xFFFF, float(r[10]), to_host(ts + corr),
                              np.array(r[0:3], dtype=float), np.array(r[3:6], dtype=float),
                              np.array(r[6:9], dtype=float) if fresh and math.isfinite(r[6]) else None))
        return out

    def close(self) -> None:
        inlet, self._inlet = self._inlet, None
        if inlet is not None:
            try:
                inlet.close_stream()
            except Exception:
                pass


def _channel_labels(info) -> list[str]:
    ch = info.desc().child("channels").child("channel")
    labels = []
    while not ch.empty():
        labels.append(ch.child_value("label"))
        ch = ch.next_sibling()
    return labels
