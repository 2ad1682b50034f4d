"""What differs between the Python versions the project supports (``requires-python`` in pyproject.toml).

- ``tomllib`` is in the standard library from Python 3.11; on 3.10 the same parser is the ``tomli``
  package (a dependency there only).
"""

from __future__ import annotations

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = ["tomllib"]
