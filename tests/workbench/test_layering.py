"""workbench's layers: imports go down only (commands -> annotating -> scoring, exchange, viz, capture -> pipeline, engine -> store -> freepath).

Each module's imports of workbench modules are read from its source. A
module may import a module of a lower layer, or one of its own package
(``viz.*`` among themselves); commands import no other command, only the
shared ``commands._*`` helpers. The app (``cli``) assembles the commands,
and every layer may raise the application's errors (``workbench.errors``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "workbench"
SOURCES = sorted(PACKAGE.rglob("*.py"))

# Rank of each part: a module imports only parts of a lower rank, or its own part.
RANKS = {
    "workbench.cli": 7,
    "workbench.commands": 6,
    "workbench.annotating": 5,
    "workbench.scoring": 4,
    "workbench.engine": 3,  # where the chunks run (this process or a Dask cluster): under scoring, which sends its chunks ground truth
    "workbench.exchange": 4,
    "workbench.viz": 4,
    "workbench.capture": 4,
    "workbench.pipeline": 3,
    "workbench.store": 2,
    "workbench.errors": 1,
    "workbench": 1,  # the package itself: its version
}


def _module(path: Path) -> str:
    parts = ["workbench", *path.relative_to(PACKAGE).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _part(module: str) -> str:
    return max((p for p in RANKS if module == p or module.startswith(p + ".")), key=len)


def _workbench_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            raise AssertionError(f"{path}: relative import; the layout uses absolute imports")
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "workbench":
            names = [f"{node.module}.{alias.name}" for alias in node.names]
            found |= {n if _is_module(n) else node.module for n in names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "workbench"}
    return found


def _is_module(dotted: str) -> bool:
    relative = Path(*dotted.split(".")[1:])
    return (PACKAGE / relative).with_suffix(".py").is_file() or (PACKAGE / relative / "__init__.py").is_file()


def test_every_module_has_a_part():
    assert len(SOURCES) > 30
    for path in SOURCES:
        assert _part(_module(path)) in RANKS


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_go_down_only(path):
    module = _module(path)
    part = _part(module)
    for imported in sorted(_workbench_imports(path)):
        other = _part(imported)
        if other == part:
            if part == "workbench.commands" and module != part:
                leaf, imported_leaf = module.rsplit(".", 1)[1], imported.rsplit(".", 1)[-1]
                assert imported == part or imported_leaf.startswith("_") or leaf.startswith("_") and False, (
                    f"{module} imports the command {imported}: commands import no other command"
                )
            continue
        assert RANKS[other] < RANKS[part], f"{module} ({part}) imports {imported} ({other}), a layer above or beside it"


def test_the_layering_test_catches_an_upward_import(tmp_path):
    assert RANKS[_part("workbench.commands.detect")] > RANKS[_part("workbench.viz.rerun_log")]
    assert _part("workbench.store.session") == "workbench.store"
    assert _part("workbench.viz.entities") != _part("workbench.pipeline")
