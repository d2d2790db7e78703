"""Imports point one way: orchestrator -> core -> estimators -> agents -> envs."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# What each package must never import (DESIGN.md's table), as top-level module names.
FORBIDDEN = {
    "envs": {"agents", "estimators", "core", "orchestrator", "ray", "torch", "jax", "haiku"},
    "agents": {"estimators", "core", "orchestrator"},
    "estimators": {"core", "orchestrator", "ray"},
    "core": {"orchestrator", "ray"},
}
FORBIDDEN_MODULES = {"agents": ("ray.tune",)}  # agents build on RLlib, never on Tune


def imported_modules(path: Path) -> set[str]:
    """Every module name an `import` or `from ... import` in `path` names (top level or not)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_package_imports_only_the_layers_below_it(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert len(files) >= 3
    for path in files:
        for name in imported_modules(path):
            where = path.relative_to(ROOT)
            assert name.split(".")[0] not in FORBIDDEN[package], f"{where} imports {name}"
            for prefix in FORBIDDEN_MODULES.get(package, ()):
                assert not name.startswith(prefix), f"{where} imports {name}"
