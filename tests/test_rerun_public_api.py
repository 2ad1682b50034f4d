"""Our code uses Rerun's public SDK only: no import of ``rerun_bindings`` or of a private ``rerun._*``
module anywhere in the project's sources (the SDK itself imports its native layer; we never do)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SOURCES = ["hmcs_daemon", "drivers", "tools", "tests"]


def _private(module: str) -> bool:
    parts = module.split(".")
    return parts[0] == "rerun_bindings" or (parts[0] == "rerun" and any(p.startswith("_") for p in parts[1:]))


def _offences(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [f"{path}:{node.lineno}: import {a.name}" for a in node.names if _private(a.name)]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if _private(node.module):
                found.append(f"{path}:{node.lineno}: from {node.module} import ...")
            elif node.module == "rerun":
                found += [f"{path}:{node.lineno}: from rerun import {a.name}" for a in node.names
                          if a.name.startswith("_") or a.name == "rerun_bindings"]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith("rerun_bindings"):
            found.append(f"{path}:{node.lineno}: {node.value!r} (imported by name?)")
    return found


def test_the_scanner_finds_what_it_looks_for(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import rerun_bindings\nfrom rerun._send_columns import x\nfrom rerun import _baseclasses\n"
                   "import importlib\nimportlib.import_module('rerun_bindings')\nimport rerun.blueprint\n")
    assert len(_offences(bad)) == 4


def test_no_private_rerun_module_is_imported():
    files = [p for d in SOURCES for p in sorted((REPO / d).rglob("*.py"))]
    assert len(files) > 50
    offences = [o for p in files if p.name != Path(__file__).name for o in _offences(p)]
    assert offences == []


@pytest.mark.parametrize("module", ["hmcs_daemon.sinks.rerun.sink", "hmcs_daemon.sinks.rerun.columns"])
def test_the_sink_modules_hold_no_reference_to_the_native_layer(module):
    import importlib

    mod = importlib.import_module(module)
    assert not [name for name, value in vars(mod).items()
                if getattr(value, "__name__", "").startswith("rerun_bindings")]
