"""The module layout: every advgym module imports, the import graph has no cycle, no private name crosses modules.

The graph is read from the source with ``ast`` (every ``import advgym...`` / ``from advgym... import``,
also those inside functions), not from what one import happens to load, so a cycle that only a lazy
import closes is found too.
"""

from __future__ import annotations

import ast
import importlib
from dataclasses import dataclass
from pathlib import Path

import pytest

import advgym

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"advgym": ROOT / "advgym", "advgym.wrappers": ROOT / "wrappers"}
OPTIONAL = {"advgym.ray_backend": "ray"}
"""Modules that need an extra to import (the module and the extra's top-level package)."""


def module_files() -> dict[str, Path]:
    """Every advgym module, by its import name, and its file."""
    files = {}
    for package, directory in PACKAGES.items():
        for path in sorted(directory.glob("*.py")):
            files[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return files


MODULES = module_files()


@dataclass(frozen=True)
class Edge:
    importer: str
    imported: str
    names: tuple[str, ...]
    """The names taken by ``from ... import``; empty for ``import advgym.x``."""
    line: int

    def __str__(self) -> str:
        return f"{MODULES[self.importer].relative_to(ROOT)}:{self.line} {self.importer} -> {self.imported}"


def _target(package: str, name: str) -> str:
    """The module ``from package import name`` depends on: the submodule, or where ``advgym.Name`` lives."""
    if f"{package}.{name}" in MODULES:
        return f"{package}.{name}"
    if package == "advgym" and name in getattr(advgym, "__all__", ()):
        value = getattr(advgym, name)  # the lazily exported public names (advgym.AVFTrainer, ...)
        module = getattr(value, "__module__", None)
        if module in MODULES:
            return module
    return package


def imports(module: str) -> list[Edge]:
    """The advgym imports of ``module``, wherever they appear in it."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    package = module if MODULES[module].stem == "__init__" else module.rsplit(".", 1)[0]
    edges = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            edges += [Edge(module, a.name, (), node.lineno) for a in node.names if a.name in MODULES]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # a relative import
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source not in MODULES:
                continue
            for alias in node.names:
                edges.append(Edge(module, _target(source, alias.name), (alias.name,), node.lineno))
    return [e for e in edges if e.imported != module]


def graph() -> list[Edge]:
    return [edge for module in MODULES for edge in imports(module)]


def cycles(edges: list[Edge]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    successors: dict[str, set[str]] = {m: set() for m in MODULES}
    for e in edges:
        successors[e.importer].add(e.imported)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(successors[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(MODULES):
        if v not in index:
            visit(v)
    return found


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_module_imports(module: str) -> None:
    if module in OPTIONAL:
        pytest.importorskip(OPTIONAL[module])
    importlib.import_module(module)


def test_the_import_graph_has_no_cycle() -> None:
    edges = graph()
    found = cycles(edges)
    lines = []
    for component in found:
        lines.append("cycle: " + ", ".join(component))
        lines += [f"  {e}" for e in edges if e.importer in component and e.imported in component]
    assert not found, "advgym modules import each other:\n" + "\n".join(lines)


def test_no_private_name_is_imported_from_another_module() -> None:
    private = [
        f"{e} ({name})"
        for e in graph()
        for name in e.names
        if name.startswith("_") and not (name.startswith("__") and name.endswith("__"))
    ]
    assert not private, "private names imported across modules:\n" + "\n".join(private)


def test_nothing_below_the_report_imports_it() -> None:
    above = {"advgym.report": {"advgym.cli"}, "advgym.plots": {"advgym.report", "advgym.cli"}}
    wrong = [str(e) for e in graph() if e.imported in above and e.importer not in above[e.imported]]
    assert not wrong, "modules below the report import it:\n" + "\n".join(wrong)


def test_the_graph_includes_imports_inside_functions() -> None:
    assert any(e.imported == "advgym.report" for e in imports("advgym.cli"))  # imported inside _evaluate only
