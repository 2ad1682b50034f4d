"""Node sources that deliver samples, not bytes (another program already decoded them).

A :class:`SampleSource` is opened, reconnected and watched by the supervisor like any transport, but
its samples skip the frame decoder: the supervisor calls :meth:`SampleSource.read_samples` and routes
what it returns to the node's queue, so the node's pipeline (clock mapping, sequence gaps, stale
samples, filter) and the link's counters (connects, reconnects, link losses, watchdog trips) are the
same as for a byte transport. There are no raw bytes, so ``--record`` has nothing to record for it.
"""

from __future__ import annotations

import abc

from drivers.sample import Sample
from drivers.transports.base import Transport


class SampleSource(Transport):
    """A transport whose reads are :class:`~drivers.sample.Sample` lists."""

    @abc.abstractmethod
    def read_samples(self, timeout: float = 0.1) -> list[Sample]:
        """Wait up to ``timeout`` seconds for samples (``[]`` on timeout). Each sample's ``t_host`` is on
        the host's ``time.monotonic()`` clock.

        :raises drivers.errors.LinkLostError: when the source went away; :meth:`open` may be called again.
        """

    def read(self, timeout: float = 0.1) -> tuple[bytes, float]:
        raise NotImplementedError(f"{type(self).__name__} delivers samples: call read_samples()")

    def fileno(self) -> int | None:
        """No descriptor: the link's own thread reads it."""
        return None
