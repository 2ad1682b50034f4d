"""``requires-python`` is true to the code: nothing needs a newer Python than the oldest one declared."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess

import pytest

from hmcs_daemon.compat import tomllib
from tests.conftest import REPO

SOURCES = sorted(p for d in ("hmcs_daemon", "drivers") for p in (REPO / d).rglob("*.py"))


def oldest_python() -> tuple[int, int]:
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    m = re.fullmatch(r">=\s*3\.(\d+)", meta["project"]["requires-python"])
    assert m, "requires-python is a lower bound such as >=3.10"
    return 3, int(m.group(1))


def test_standard_library_modules_newer_than_the_oldest_python_come_through_compat():
    """``tomllib`` appeared in 3.11: below it the code must take ``tomli`` (a conditional dependency)."""
    major, minor = oldest_python()
    if minor >= 11:
        pytest.skip("requires-python is 3.11 or newer: tomllib is always there")
    deps = " ".join(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"])
    assert re.search(r"tomli\b[^;]*;\s*python_version\s*<\s*['\"]3\.11['\"]", deps), deps
    offenders = []
    for path in SOURCES:
        if path.name == "compat.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if "tomllib" in names:
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, f"import tomllib directly (use hmcs_daemon.compat): {offenders}"


def test_every_module_compiles_on_the_oldest_declared_python():
    from pathlib import Path

    major, minor = oldest_python()
    name = f"python{major}.{minor}"
    found = sorted(Path.home().glob(f".pyenv/versions/{major}.{minor}.*/bin/{name}")) + [shutil.which(name)]
    exe = next((str(p) for p in found if p), None)
    if exe is None:
        pytest.skip(f"no {name} on this machine")
    res = subprocess.run([exe, "-c", "import sys\nfor p in sys.argv[1:]:\n"
                          "    compile(open(p, encoding='utf-8').read(), p, 'exec')",
                          *map(str, SOURCES)], capture_output=True, text=True, timeout=120)
    if res.returncode == 127:
        pytest.skip(f"{exe} is a shim without an interpreter behind it")
    assert res.returncode == 0, res.stderr[-2000:]
