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
# A method's fit asks for its data through `estimators.fit_data`: neither a built-in method nor
# a plugin imports core (or the orchestrator), not even inside a function.
FIT_OWNERS = ("estimators", "examples")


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


def module_name(path: Path) -> str:
    """`orchestrator/console/session.py` -> `orchestrator.console.session`."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def internal_imports(package: str) -> dict[str, set[str]]:
    """Module -> the modules of the same package it imports (top level or inside a function;
    `from orchestrator import report` names the module `orchestrator.report`)."""
    files = {module_name(p): p for p in (ROOT / package).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                edges.update(a.name for a in node.names if a.name in files)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                edges.update(m for a in node.names if (m := f"{node.module}.{a.name}") in files)
                named = [f"{node.module}.{a.name}" for a in node.names]
                if node.module in files and not any(m in files for m in named):
                    edges.add(node.module)
        graph[name] = edges - {name, package}  # the package's own __init__ holds nothing
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of `graph` (a list of modules, first == last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


@pytest.mark.parametrize("package", ["orchestrator", "core", "estimators", "agents", "envs"])
def test_no_module_imports_itself_through_others(package):
    graph = internal_imports(package)
    assert len(graph) >= 3
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


@pytest.mark.parametrize("package", FIT_OWNERS)
def test_no_method_imports_core_or_the_orchestrator(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert len(files) >= 2
    for path in files:
        roots = {name.split(".")[0] for name in imported_modules(path)}
        assert not roots & {"core", "orchestrator"}, f"{path.relative_to(ROOT)} imports {roots}"


def test_the_example_plugins_are_covered():
    plugins = {p.parent.parent.name for p in (ROOT / "examples").glob("*/*/__init__.py")}
    assert {"knn_novelty", "tiny_grid"} <= plugins
