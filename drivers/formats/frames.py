"""Decoded frames of one chunk as columns, for a reader that takes a pass's samples at once.

The compiled node-frame decoder's ``feed_rows(data, t_host)`` decodes a chunk as ``feed`` does (the
same counters, the same values to the bit) but gives the frames as columns instead of one
:class:`drivers.sample.Sample` object each; :class:`FrameRows` wraps them. :meth:`FrameRows.samples`
gives the very samples ``feed`` would have given (built when first asked for), so a reader can always
go back to rows.
"""

from __future__ import annotations

from drivers.sample import Sample


class FrameRows:
    """``n`` frames of one chunk, oldest first, all arrived at ``t_host``.

    :param cols: what ``feed_rows`` returned: ``(node, nodes, seq, t_dev, gyr, acc, mag, has_mag, temp,
        flags)``: ``node`` the node id of every frame or -1 when they differ, ``nodes`` bytes (one id
        per frame), ``seq`` and ``flags`` lists of int, ``t_dev`` (s) and ``temp`` (deg C) lists of
        float, ``gyr`` (rad/s), ``acc`` (m/s^2), ``mag`` (uT) (n, 3) float64, ``has_mag`` bytes (1: the
        frame has a magnetometer reading; else its ``mag`` row is not one).
    :param t_host: arrival time of the chunk, seconds.
    """

    __slots__ = ("node", "nodes", "seq", "t_dev", "gyr", "acc", "mag", "has_mag", "temp", "flags", "t_host",
                 "n", "_samples")

    def __init__(self, cols: tuple, t_host: float) -> None:
        (self.node, self.nodes, self.seq, self.t_dev, self.gyr, self.acc, self.mag, self.has_mag, self.temp,
         self.flags) = cols
        self.t_host = t_host
        #: the number of frames (``len()``, as a plain attribute for the read pass)
        self.n = len(self.seq)
        self._samples: list[Sample] | None = None

    def __len__(self) -> int:
        return self.n

    def samples(self) -> list[Sample]:
        """The frames as the :class:`Sample` objects ``feed`` gives (built once, then kept)."""
        out = self._samples
        if out is None:
            nodes, t_host, gyr, acc, mag, has = self.nodes, self.t_host, self.gyr, self.acc, self.mag, self.has_mag
            out = [Sample(nodes[i], seq, t_dev, t_host, gyr[i].copy(), acc[i].copy(),
                          mag[i].copy() if has[i] else None, temp, flags)
                   for i, (seq, t_dev, temp, flags) in enumerate(zip(self.seq, self.t_dev, self.temp, self.flags))]
            self._samples = out
        return out

    def __getitem__(self, i):
        return self.samples()[i]

    def __iter__(self):
        return iter(self.samples())


def as_rows(cols: tuple | None, t_host: float) -> FrameRows | None:
    """``feed_rows``' result as :class:`FrameRows` (``None`` stays ``None``)."""
    return None if cols is None else FrameRows(cols, t_host)

