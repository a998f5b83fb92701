"""freepath is pure: it imports no I/O or application package and touches no file."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "freepath"
FORBIDDEN_IMPORTS = {"rerun", "typer", "mcap", "mcap_protobuf", "foxglove_schemas_protobuf", "workbench", "rich", "click"}
FORBIDDEN_CALLS = {"open", "imread", "imwrite", "VideoCapture", "VideoWriter", "save", "savez", "load", "loadtxt", "fromfile", "tofile", "FileStorage"}
SOURCES = sorted(PACKAGE.rglob("*.py"))  # the detectors sub-package included


def _imports(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _calls(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            fn = node.func
            names.add(fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", ""))
    return names


def test_the_package_has_sources():
    assert len(SOURCES) >= 8


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_forbidden_import(path):
    found = _imports(ast.parse(path.read_text())) & FORBIDDEN_IMPORTS
    assert not found, f"{path.name} imports {sorted(found)}"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_file_io_call(path):
    found = _calls(ast.parse(path.read_text())) & FORBIDDEN_CALLS
    assert not found, f"{path.name} calls {sorted(found)}"


def test_importing_freepath_loads_no_io_package():
    code = (
        "import sys, freepath, freepath.metrics, freepath.synthetic, freepath.stereo;"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {sorted(FORBIDDEN_IMPORTS)!r});"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
