"""A filter's internal values after one sample, kept cheaply and built only when read.

The daemon hands every fused sample to its outputs with the filter's internal values (``lambda``, the
errors, the rejection flags, the bias ...). Building that dictionary costs more than the compiled
filter step itself, and most outputs never read it; the Rerun output reads a whole chunk of rows at
once. So a filter whose per-sample state is one array (the AHF) hands on a copy of that array
(:class:`StateInternals`, a read-only mapping that builds the values on first access), and
:func:`internals_table` turns many of them into one array per name in one vectorised call, with the
same values as reading each mapping (the filter's ``internals_of`` and its per-sample twin are tested
equal bit for bit).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable, Iterator, Sequence

import numpy as np


class StateInternals(Mapping):
    """The internal values of one state vector, built when first read.

    :param state: a copy of the filter's state after the sample, (N_STATE,) float.
    :param one: state (N_STATE,) -> the internals dict (the filter's per-sample function).
    :param many: states (N, N_STATE) -> name -> array with one row per state (its vectorised twin).
    """

    __slots__ = ("state", "one", "many", "_values")

    def __init__(self, state: np.ndarray, one: Callable[[np.ndarray], dict[str, Any]],
                 many: Callable[[np.ndarray], dict[str, np.ndarray]]) -> None:
        self.state = state
        self.one = one
        self.many = many
        self._values: dict[str, Any] | None = None

    def _dict(self) -> dict[str, Any]:
        d = self._values
        if d is None:
            d = self._values = self.one(self.state)
        return d

    def __getitem__(self, key: str) -> Any:
        return self._dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._dict())

    def __len__(self) -> int:
        return len(self._dict())

    def __contains__(self, key: object) -> bool:
        return key in self._dict()

    def __repr__(self) -> str:
        return f"StateInternals({self._dict()!r})"


def internals_table(values: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray] | None:
    """The internal values of many samples as one array per name (a row per sample), in one vectorised
    call when every one is a :class:`StateInternals` of the same filter kind; ``None`` otherwise (the
    caller reads the mappings one by one)."""
    if not values:
        return None
    first = values[0]
    if type(first) is not StateInternals:
        return None
    many = first.many
    for v in values:
        if type(v) is not StateInternals or v.many is not many:
            return None
    return many(np.stack([v.state for v in values]))
