"""Signed axis permutations: line a chip's axes up with the board's (or the board's with the body's).

A remap is written as three signed axis names, one per *output* axis: ``"x,-y,z"`` or ``"-z,x,y"``.
The i-th entry names the input axis (with its sign) that becomes output axis i, so ``"-z,x,y"`` means
``out_x = -in_z``, ``out_y = in_x``, ``out_z = in_y``. Each of x, y, z must appear exactly once, so a
remap is always a proper or improper rotation (det +1 or -1) and never loses an axis.
"""

from __future__ import annotations

import re

import numpy as np

_TOKEN = re.compile(r"^\s*([+-]?)\s*([xyzXYZ])\s*$")
_AXES = "xyz"


class AxisRemap:
    """A signed permutation of three axes, parsed from a string such as ``"x,-y,z"``.

    :param spec: three comma-separated signed axis names; ``None`` or ``""`` is the identity.
    :raises ValueError: naming the bad string when it is not a signed permutation of x, y, z.
    """

    __slots__ = ("perm", "signs", "spec", "_signs_arr", "_perm_list")

    def __init__(self, spec: str | None = None) -> None:
        if spec is None or str(spec).strip() == "":
            spec = "x,y,z"
        if not isinstance(spec, str):
            raise ValueError(f"axis remap must be a string like 'x,-y,z', got {spec!r}")
        parts = spec.split(",")
        if len(parts) != 3:
            raise ValueError(f"axis remap {spec!r}: expected three comma-separated axes like 'x,-y,z'")
        perm: list[int] = []
        signs: list[float] = []
        for part in parts:
            m = _TOKEN.match(part)
            if not m:
                raise ValueError(f"axis remap {spec!r}: {part.strip()!r} is not one of x, y, z with an optional sign")
            signs.append(-1.0 if m.group(1) == "-" else 1.0)
            perm.append(_AXES.index(m.group(2).lower()))
        if sorted(perm) != [0, 1, 2]:
            raise ValueError(f"axis remap {spec!r}: each of x, y, z must appear exactly once")
        self.perm: tuple[int, int, int] = tuple(perm)  # type: ignore[assignment]
        self.signs: tuple[float, float, float] = tuple(signs)  # type: ignore[assignment]
        self.spec = ",".join(("-" if s < 0 else "") + _AXES[p] for p, s in zip(perm, signs))
        self._signs_arr = np.array(signs)
        self._perm_list = list(perm)

    @property
    def is_identity(self) -> bool:
        return self.perm == (0, 1, 2) and self.signs == (1.0, 1.0, 1.0)

    @property
    def matrix(self) -> np.ndarray:
        """The (3, 3) matrix ``M`` with ``out = M @ in``."""
        m = np.zeros((3, 3))
        for i, (p, s) in enumerate(zip(self.perm, self.signs)):
            m[i, p] = s
        return m

    def apply(self, v) -> np.ndarray:
        """Remap a (3,) vector or an (N, 3) array of vectors (a new float array)."""
        a = np.asarray(v, dtype=float)
        if a.ndim == 0 or a.shape[-1] != 3:
            raise ValueError(f"axis remap needs shape (3,) or (N, 3), got {a.shape}")
        return a[..., self._perm_list] * self._signs_arr

    def apply_tuple(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """Remap three scalars (for per-sample code paths that avoid numpy)."""
        v = (x, y, z)
        p, s = self.perm, self.signs
        return v[p[0]] * s[0], v[p[1]] * s[1], v[p[2]] * s[2]

    def then(self, other: "AxisRemap") -> "AxisRemap":
        """The remap that applies ``self`` first, then ``other``."""
        m = other.matrix @ self.matrix
        parts = []
        for row in m:
            j = int(np.flatnonzero(row)[0])
            parts.append(("-" if row[j] < 0 else "") + _AXES[j])
        return AxisRemap(",".join(parts))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, AxisRemap) and self.perm == other.perm and self.signs == other.signs

    def __hash__(self) -> int:
        return hash((self.perm, self.signs))

    def __repr__(self) -> str:
        return f"AxisRemap({self.spec!r})"


IDENTITY = AxisRemap()


def as_remap(spec: "AxisRemap | str | None") -> AxisRemap:
    """An :class:`AxisRemap` from a remap, a string, or ``None`` (identity)."""
    if isinstance(spec, AxisRemap):
        return spec
    return AxisRemap(spec)
