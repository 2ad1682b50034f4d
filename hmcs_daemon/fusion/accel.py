"""The optional compiled accelerator of the AHF (``_ahf_accel``, built from ``_ahf_accel.c``).

``pip install`` builds it when a C compiler is present (``setup.py`` marks it optional); without it
the pure-Python reference in :mod:`hmcs_daemon.fusion.ahf` runs instead and gives the same results.
"""

from __future__ import annotations

import warnings
from types import ModuleType

from hmcs_daemon.fusion.common import one_of

#: layout version the compiled module must report (bumped with any change of the state layout)
LAYOUT_VERSION = 45

_BACKENDS = ("auto", "c", "python")
_stale_warned = False


def module() -> ModuleType | None:
    """The compiled module, or ``None`` if it is not built (or built for another layout).

    A module built for another layout (the sources changed since the build) is not used, and one
    ``RuntimeWarning`` says so: the Python reference gives the same results, only much slower."""
    global _stale_warned
    try:
        from hmcs_daemon.fusion import _ahf_accel  # type: ignore[attr-defined]
    except ImportError:
        return None
    built = getattr(_ahf_accel, "LAYOUT_VERSION", None)
    if built != LAYOUT_VERSION:
        if not _stale_warned:
            _stale_warned = True
            warnings.warn(f"{_ahf_accel.__file__} was built for state layout {built}, this code needs "
                          f"{LAYOUT_VERSION}: running the Python backend (same results, slower); rebuild "
                          "with `pip install -e .` or `python3 setup.py build_ext --inplace`",
                          RuntimeWarning, stacklevel=2)
        return None
    return _ahf_accel


def available() -> bool:
    """Whether the compiled backend can be used."""
    return module() is not None


def resolve_backend(backend: str) -> str:
    """``"c"`` or ``"python"`` for a requested backend ``"auto"``, ``"c"`` or ``"python"``.

    :raises ValueError: unknown name, or ``"c"`` requested but the module is not built.
    """
    if one_of("backend", backend, _BACKENDS) == "python":
        return "python"
    if module() is not None:
        return "c"
    if backend == "c":
        raise ValueError("backend 'c' requested but hmcs_daemon.fusion._ahf_accel is not built for this code "
                         "(install with a C compiler: pip install -e .)")
    return "python"
