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
    """The internal values of one state vector, built when first read. A filter makes its own kind
    with :meth:`kind` (its per-sample function and the vectorised twin), then one per sample from a
    copy of its state.

    :param state: a copy of the filter's state after the sample, (N_STATE,) float.
    """

    __slots__ = ("state", "_values")

    @staticmethod
    def one(state: np.ndarray) -> dict[str, Any]:
        """State (N_STATE,) -> the internals dict (the filter's per-sample function)."""
        raise NotImplementedError

    @staticmethod
    def many(states: np.ndarray) -> dict[str, np.ndarray]:
        """States (N, N_STATE) -> name -> array with one row per state (the vectorised twin)."""
        raise NotImplementedError

    def __init__(self, state: np.ndarray) -> None:
        self.state = state
        self._values: dict[str, Any] | None = None

    @classmethod
    def kind(cls, name: str, one: Callable[[np.ndarray], dict[str, Any]],
             many: Callable[[np.ndarray], dict[str, np.ndarray]], module: str) -> type["StateInternals"]:
        """A subclass for one filter: ``one`` and ``many`` as described on the class; bind it to the
        name ``name`` in module ``module`` (so that pickle finds it)."""
        return type(name, (cls,), {"__slots__": (), "one": staticmethod(one), "many": staticmethod(many),
                                   "__module__": module, "__qualname__": name})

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
        return f"{type(self).__name__}({self._dict()!r})"


def internals_table(values: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray] | None:
    """The internal values of many samples as one array per name (a row per sample), in one vectorised
    call when every one is a :class:`StateInternals` of the same kind; ``None`` otherwise (the caller
    then reads the mappings one by one)."""
    if not values:
        return None
    cls = type(values[0])
    if not issubclass(cls, StateInternals) or cls is StateInternals:
        return None
    for v in values:
        if type(v) is not cls:
            return None
    # one concatenation and a reshape: the same array as np.stack, in a fraction of its time
    return cls.many(np.concatenate([v.state for v in values]).reshape(len(values), -1))
