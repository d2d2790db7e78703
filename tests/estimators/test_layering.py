"""Imports point one way: estimators may import agents and envs, never orchestrator or Ray."""

from __future__ import annotations

import ast
from pathlib import Path

import estimators

FORBIDDEN = ("ray", "orchestrator")


def imported_modules(path: Path) -> set[str]:
    """Every module name an `import` or `from ... import` in `path` names (top level or not)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_estimators_import_neither_ray_nor_the_orchestrator():
    root = Path(estimators.__file__).parent
    files = sorted(root.rglob("*.py"))
    assert len(files) > 5
    for path in files:
        for name in imported_modules(path):
            top = name.split(".")[0]
            assert top not in FORBIDDEN, f"{path.relative_to(root.parent)} imports {name}"
