"""Read an ``.rrd`` written by :class:`hmcs_daemon.sinks.rerun.RerunSink` back into numpy arrays.

For tests. Uses ``rerun.chunk.RrdReader`` record batches (needs only pyarrow, which rerun-sdk brings);
the dataframe API would need the ``rerun-sdk[catalog]`` extra.

    from tests.rrd_reader import read_rrd
    rrd = read_rrd(path)
    t, q = rrd.orientations()["forearm"]      # (N,) s device time, (N, 4) [w, x, y, z] float64
    t, roll = rrd.scalars("/nodes/forearm/euler/roll")   # (N,), (N,)
    t, gyr = rrd.scalars("/nodes/forearm/gyr")           # (N,), (N, 3)

Rows come sorted by device time (stable). Quaternions are stored as float32 by Rerun: compare with
``atol=1e-6`` or so.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from hmcs_daemon.fusion.quaternion import xyzw_to_wxyz
from hmcs_daemon.sinks.rerun.layout import TIMELINE
from hmcs_daemon.sinks.rerun.rrd import FOOTER_MAGIC, has_footer

QUATERNION = "Transform3D:quaternion"
SCALARS = "Scalars:scalars"
__all__ = ["FOOTER_MAGIC", "RrdContents", "has_footer", "read_rrd"]


def _flat_rows(col: pa.Array) -> np.ndarray | None:
    """A list column whose rows all hold one instance, or all the same number of fixed-size items, as a
    float array (rows, ...); ``None`` when the rows differ in length."""
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    if len(lengths) == 0 or np.any(lengths != lengths[0]):
        return None
    inner = col.flatten()
    while pa.types.is_list(inner.type) or pa.types.is_fixed_size_list(inner.type):
        inner = inner.flatten()
    return np.asarray(inner.to_numpy(zero_copy_only=False), dtype=float).reshape(len(col), -1)


class RrdContents:
    """Everything in one recording, grouped by entity and component."""

    def __init__(self, path: str | Path) -> None:
        from rerun.chunk import RrdReader

        self.path = Path(path)
        self._temporal: dict[str, dict[str, list[tuple[np.ndarray, pa.Array]]]] = {}
        self._static: dict[str, dict[str, list]] = {}
        with warnings.catch_warnings():
            # files saved without a chunk manifest (the default) are scanned whole: expected here
            warnings.filterwarnings("ignore", message="RRD file has no footer/manifest")
            reader = RrdReader(str(self.path))
        for chunk in reader.stream().to_chunks():
            rb = chunk.to_record_batch()
            entity = str(chunk.entity_path)
            comps = [n for n in rb.schema.names if ":" in n and not n.startswith("rerun.controls")]
            if chunk.is_static:
                store = self._static.setdefault(entity, {})
                for c in comps:
                    values = rb.column(c).to_pylist()
                    store[c] = values[-1] if values else None
                continue
            if TIMELINE not in rb.schema.names:
                continue
            t = rb.column(TIMELINE).cast(pa.int64()).to_numpy(zero_copy_only=False) / 1e9
            store = self._temporal.setdefault(entity, {})
            for c in comps:
                store.setdefault(c, []).append((t, rb.column(c)))

    @property
    def entities(self) -> list[str]:
        """Entity paths with temporal data on the device-time timeline."""
        return sorted(self._temporal)

    def components(self, entity: str) -> list[str]:
        """Temporal components of ``entity`` (``"Archetype:field"``)."""
        return sorted(self._temporal.get(entity, {}))

    def static(self, entity: str) -> dict[str, list]:
        """Static components of ``entity``: component -> its value (a list of instances)."""
        return dict(self._static.get(entity, {}))

    def column(self, entity: str, component: str) -> tuple[np.ndarray, list]:
        """Device times (N,) seconds and the component's per-row values as Python lists, sorted by time."""
        parts = self._parts(entity, component)
        t = np.concatenate([p[0] for p in parts])
        values = [v for p in parts for v in p[1].to_pylist()]
        order = np.argsort(t, kind="stable")
        return t[order], [values[i] for i in order]

    def array(self, entity: str, component: str) -> tuple[np.ndarray, np.ndarray]:
        """Device times (N,) seconds and the component's values as a float array (N, k) (k instances times
        the size of one instance); raises ``ValueError`` when rows of one chunk differ in size. Chunks
        narrower than the widest are padded with NaN on the right."""
        parts = self._parts(entity, component)
        t = np.concatenate([p[0] for p in parts])
        blocks = []
        for _, col in parts:
            flat = _flat_rows(col)
            if flat is None:
                raise ValueError(f"{entity} {component}: rows differ in length; use column()")
            blocks.append(flat)
        width = max(b.shape[1] for b in blocks)
        # a series group that grew (a filter internal met later) has narrower early chunks: NaN-pad them
        blocks = [np.pad(b, ((0, 0), (0, width - b.shape[1])), constant_values=np.nan) for b in blocks]
        values = np.concatenate(blocks)
        order = np.argsort(t, kind="stable")
        return t[order], values[order]

    def scalars(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        """Device times (N,) and scalar values: (N,) for one series, (N, k) for k series on the entity."""
        t, v = self.array(entity, SCALARS)
        return t, (v[:, 0] if v.shape[1] == 1 else v)

    def quaternions(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        """Device times (N,) and the entity's ``Transform3D`` quaternions as ``[w, x, y, z]`` (N, 4)."""
        t, v = self.array(entity, QUATERNION)
        if v.shape[1] != 4:
            raise ValueError(f"{entity}: expected one quaternion per row, got rows of {v.shape[1]} values")
        return t, xyzw_to_wxyz(v)

    def orientations(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every node's orientation: name -> (device times (N,), quaternions ``[w, x, y, z]`` (N, 4))."""
        prefix = "/world/nodes/"
        return {e[len(prefix):]: self.quaternions(e) for e in self.entities
                if e.startswith(prefix) and "/" not in e[len(prefix):] and QUATERNION in self._temporal[e]}

    def _parts(self, entity: str, component: str) -> list[tuple[np.ndarray, pa.Array]]:
        try:
            return self._temporal[entity][component]
        except KeyError:
            raise KeyError(f"{self.path}: no temporal {component} on {entity}; entities: {self.entities}") from None


def read_rrd(path: str | Path) -> RrdContents:
    """Read the whole file (see :class:`RrdContents`)."""
    return RrdContents(path)
