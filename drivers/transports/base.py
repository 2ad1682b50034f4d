"""The small interface every transport implements.

A transport delivers bytes with their arrival time. Live transports stamp chunks with
``time.monotonic()``; the replay transport returns the recorded arrival times, so a replayed run
sees exactly what the live run saw. The I2C transport reads chip registers and emits them as HMCS
node frames (``drivers.formats.node_frame``), so every transport feeds the same decoders.
"""

from __future__ import annotations

import abc


class Transport(abc.ABC):
    """A byte source opened from a URL-like string."""

    #: the URL it was opened from, for messages and status lines
    url: str = ""

    @abc.abstractmethod
    def open(self) -> None:
        """Open the link; raises :class:`drivers.errors.TransportError` (or a subclass) with a clear reason."""

    @abc.abstractmethod
    def read(self, timeout: float = 0.1) -> tuple[bytes, float]:
        """Wait up to ``timeout`` seconds for data.

        :returns: ``(data, t_host)``: the bytes (``b""`` on timeout) and their arrival time in seconds.
        :raises drivers.errors.EndOfData: a finite source has nothing more (the only end-of-data signal:
            an empty read is a timeout, never the end).
        :raises drivers.errors.LinkLostError: when the link went away; :meth:`open` may be called again.
        """

    def counters(self) -> dict[str, int]:
        """What the transport found damaged in its source and skipped (a recording's corrupt records:
        ``corrupt_records``, ``bytes_skipped``); ``{}`` (the default) for sources that cannot tell."""
        return {}

    def fileno(self) -> int | None:
        """The open link's file descriptor, when the caller may wait for data on it with ``select``
        (then :meth:`read` with ``timeout=0`` returns what is there without blocking); ``None`` (the
        default) when it has none and must be read by a thread of its own."""
        return None

    @abc.abstractmethod
    def close(self) -> None:
        """Close the link. Idempotent."""

    @property
    def is_open(self) -> bool:
        return False

    def write(self, data: bytes) -> None:
        """Send bytes to the node (commands); transports that cannot send raise ``NotImplementedError``."""
        raise NotImplementedError(f"{type(self).__name__} cannot send data")

    def __enter__(self) -> "Transport":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["Transport"]
