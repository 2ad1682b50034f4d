"""Whole arrays to Rerun in one call each, through the public ``send_columns``.

Every ``send_columns`` call becomes one chunk, and a chunk costs about the same (about 0.3 ms of CPU on
the measured 2-core machine, most of it in Rerun's encoder and file or network threads) whether it holds
1 row or 500: the caller decides how many rows go in one call. The arrays are built once per call with
pyarrow, in the types the SDK's own archetypes declare (read from them at start), and handed over as
``rr.ComponentColumn`` objects; the per-row Python conversion of ``Transform3D.columns`` is skipped.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pyarrow as pa

from hmcs_daemon.fusion.quaternion import wxyz_to_xyzw
from hmcs_daemon.sinks.rerun.layout import TIMELINE

_F32 = pa.float32()
_F64 = pa.float64()
_DURATION = pa.duration("ns")


class _Batch:
    """A ready pyarrow array behind the SDK's ``ComponentBatchLike`` interface."""

    __slots__ = ("_array",)

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


class DeviceTime:
    """The ``device_time`` column of a chunk (the SDK's ``TimeColumnLike`` interface), from int64 ns;
    made once and given to every entity that shares the rows."""

    __slots__ = ("_array", "n")

    def __init__(self, t_ns: np.ndarray) -> None:
        t = np.ascontiguousarray(t_ns, dtype=np.int64).reshape(-1)
        # the int64 buffer as a duration array as it is (no conversion per element); it keeps `t` alive
        self._array = pa.Array.from_buffers(_DURATION, len(t), [None, pa.py_buffer(t)])
        self.n = len(t)

    def timeline_name(self) -> str:
        return TIMELINE

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _times(t: np.ndarray | DeviceTime) -> DeviceTime:
    return t if isinstance(t, DeviceTime) else DeviceTime(t)


class ColumnWriter:
    """Sends transforms and scalar series of many rows per call to one recording stream.

    :param rec: a ``rerun.RecordingStream`` (or any object with its ``send_columns``).
    :param pause: called after every chunk sent, and by the entity writer after packing rows (the
        output's thread gives the other threads their turn there, see
        :mod:`hmcs_daemon.sinks.rerun.output`); ``None``: nothing.
    """

    def __init__(self, rec: Any, pause: Callable[[], Any] | None = None) -> None:
        import rerun as rr

        self.rec = rec
        self._rr = rr
        cols = rr.Transform3D.columns(quaternion=np.zeros((1, 4), np.float32), translation=np.zeros((1, 3), np.float32))
        by_name = {str(c.component_descriptor()): c for c in cols}
        q, t = by_name["Transform3D:quaternion"], by_name["Transform3D:translation"]
        self._q_desc, self._q_type = q.component_descriptor(), q.as_arrow_array().type.value_type
        self._t_desc, self._t_type = t.component_descriptor(), t.as_arrow_array().type.value_type
        s = list(rr.Scalars.columns(scalars=np.zeros(1)))[0]
        self._s_desc = s.component_descriptor()
        b = list(rr.Boxes3D.columns(quaternions=np.zeros((1, 4), np.float32)))[0]
        self._b_desc, self._b_type = b.component_descriptor(), b.as_arrow_array().type.value_type
        self.chunks = 0  # send_columns calls made
        self.pause = pause

    def transforms(self, path: str, t_ns: np.ndarray | DeviceTime, q_wxyz: np.ndarray, translation: np.ndarray) -> None:
        """One chunk of ``Transform3D`` rows: device times (N,) int64 ns, quaternions (N, 4) ``[w, x, y, z]``
        (sent as Rerun's ``xyzw``, float32) and the same translation (3,) metres on every row (the 0.41
        viewer places a row only with a translation of its own; in one chunk it compresses to little)."""
        times = _times(t_ns)
        n = times.n
        q = np.ascontiguousarray(wxyz_to_xyzw(np.asarray(q_wxyz, dtype=np.float32).reshape(n, 4)))
        tr = np.broadcast_to(np.asarray(translation, dtype=np.float32).reshape(1, 3), (n, 3)).reshape(-1)
        qa = pa.FixedSizeListArray.from_arrays(pa.array(q.reshape(-1), _F32), type=self._q_type)
        ta = pa.FixedSizeListArray.from_arrays(pa.array(tr, _F32), type=self._t_type)
        offsets = np.arange(n + 1, dtype=np.int32)
        ComponentColumn = self._rr.ComponentColumn
        self.rec.send_columns(path, indexes=[times],
                              columns=[ComponentColumn(self._q_desc, _Batch(qa), offsets=offsets),
                                       ComponentColumn(self._t_desc, _Batch(ta), offsets=offsets)])
        self._sent()

    def box_rotations(self, path: str, t_ns: np.ndarray | DeviceTime, q_xyzw: np.ndarray) -> None:
        """One chunk of ``Boxes3D`` rotations: device times (R,) int64 ns and every box's quaternion at
        each, (R, N, 4) in Rerun's ``xyzw`` (float32); the boxes' other parts are logged static."""
        times = _times(t_ns)
        r = times.n
        q = np.ascontiguousarray(q_xyzw, dtype=np.float32).reshape(r, -1, 4)
        k = q.shape[1]
        qa = pa.FixedSizeListArray.from_arrays(pa.array(q.reshape(-1), _F32), type=self._b_type)
        col = self._rr.ComponentColumn(self._b_desc, _Batch(qa), offsets=np.arange(0, r * k + 1, k, dtype=np.int32))
        self.rec.send_columns(path, indexes=[times], columns=[col])
        self._sent()

    def scalars(self, path: str, t_ns: np.ndarray | DeviceTime, values: np.ndarray) -> None:
        """One chunk of ``Scalars``: device times (N,) int64 ns, values (N,) or (N, k) (k series).

        Rerun stores scalars as float64 only; the values are rounded to float32 first (7 significant
        digits, finer than any of the sensors' 16-bit readings), which leaves the low half of every
        float64 zero, and the file's compression makes that half almost free (a third less file).
        """
        v = np.asarray(values, dtype=np.float32).astype(np.float64)
        times = _times(t_ns)
        n = times.n
        k = 1 if v.ndim == 1 else v.shape[1]
        offsets = np.arange(0, n * k + 1, k, dtype=np.int32)
        col = self._rr.ComponentColumn(self._s_desc, _Batch(pa.array(v.reshape(-1), _F64)), offsets=offsets)
        self.rec.send_columns(path, indexes=[times], columns=[col])
        self._sent()

    def columns(self, path: str, t_ns: np.ndarray | DeviceTime, columns: Any) -> None:
        """Any archetype's columns (``rr.X.columns(...)``) for device times (N,) int64 ns."""
        self.rec.send_columns(path, indexes=[_times(t_ns)], columns=columns)
        self._sent()

    def _sent(self) -> None:
        self.chunks += 1
        if self.pause is not None:
            self.pause()
