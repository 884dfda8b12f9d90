"""The package layout: subpackages by pipeline stage, each importing only the layers below it.

The import graph is read from the source with ``ast`` (every ``import advgym...`` / ``from advgym... import``,
also those inside functions), not from what one import happens to load, so a lazy import that goes
upward, or closes a cycle, is found too. The rule (:data:`LAYERS`): a module imports modules of its own
package and of packages on a lower layer, never of a package on its own layer or above. The checks
are also run on small synthetic graphs, to show that they fail when the rule is broken.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

import advgym

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"advgym": ROOT / "advgym", "advgym.wrappers": ROOT / "wrappers"}
OPTIONAL = {"advgym.engine.ray_backend": "ray"}
"""Modules that need an extra to import (the module and the extra's top-level package)."""

LAYERS: dict[str, int] = {
    "advgym.wrappers": 0,
    "advgym.common": 1,
    "advgym.engine": 2,
    "advgym.data": 3,
    "advgym.avf": 4,
    "advgym.search": 5,
    "advgym.estimation": 5,
    "advgym.hardening": 6,
    "advgym.evaluation": 6,
    "advgym.report": 7,
    "advgym.cli": 8,
}
"""The layer of each unit (a subpackage, or a module at advgym's top); a unit imports only lower layers."""

FACADE = "advgym"
"""``advgym/__init__.py``: any module may ``import advgym`` (it registers the env ids; its names load lazily)."""
FACADE_LAYER = 1
"""The facade itself imports layer 0 only (the wrappers)."""


def module_files() -> dict[str, Path]:
    """Every advgym module, by its import name, and its file."""
    files = {}
    for package, directory in PACKAGES.items():
        for path in sorted(directory.rglob("*.py")):
            relative = path.relative_to(directory)
            if package == "advgym" and relative.parts[0] == "wrappers":
                continue  # a checkout's symlink advgym/wrappers -> ../wrappers: listed under advgym.wrappers
            parts = [package, *relative.with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            files[".".join(parts)] = path
    return files


MODULES = module_files()


def unit(module: str) -> str:
    """The layout unit a module belongs to: ``advgym.engine.rollout`` -> ``advgym.engine``, ``advgym.cli`` itself."""
    parts = module.split(".")
    return ".".join(parts[:2])


@dataclass(frozen=True)
class Edge:
    importer: str
    imported: str
    names: tuple[str, ...]
    """The names taken by ``from ... import``; empty for ``import advgym.x``."""
    line: int

    def __str__(self) -> str:
        path = MODULES[self.importer].relative_to(ROOT) if self.importer in MODULES else self.importer
        return f"{path}:{self.line} {self.importer} -> {self.imported}"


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
            edges += [Edge(module, a.name, (), node.lineno) for a in node.names if a.name.split(".")[0] == "advgym"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # a relative import
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] != "advgym":
                continue
            for alias in node.names:
                edges.append(Edge(module, _target(source, alias.name), (alias.name,), node.lineno))
    return [e for e in edges if e.imported != module]


def graph() -> list[Edge]:
    return [edge for module in MODULES for edge in imports(module)]


def upward(edges: list[Edge], layers: dict[str, int]) -> list[str]:
    """The edges that break the layer rule: into a unit on the importer's layer or above (or into no unit)."""
    wrong = []
    for e in edges:
        source, target = unit(e.importer), unit(e.imported)
        if source == target or e.imported == FACADE:
            continue
        low = layers.get(target)
        high = FACADE_LAYER if e.importer == FACADE else layers.get(source)
        if low is None or high is None or low >= high:
            wrong.append(f"{e} (layer {high} -> layer {low})")
    return wrong


def cycles(edges: list[Edge]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    successors: dict[str, set[str]] = {}
    for e in edges:
        successors.setdefault(e.importer, set()).add(e.imported)
        successors.setdefault(e.imported, set())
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

    for v in sorted(successors):
        if v not in index:
            visit(v)
    return found


def private_crossings(edges: list[Edge]) -> list[str]:
    """The ``from m import _name`` edges between modules (a dunder such as ``__version__`` is public)."""
    return [
        f"{e} ({name})"
        for e in edges
        for name in e.names
        if name.startswith("_") and not (name.startswith("__") and name.endswith("__"))
    ]


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_module_imports(module: str) -> None:
    if module in OPTIONAL:
        pytest.importorskip(OPTIONAL[module])
    importlib.import_module(module)


def test_every_module_is_in_a_layer() -> None:
    loose = sorted(m for m in MODULES if m != FACADE and unit(m) not in LAYERS)
    assert not loose, f"modules outside the layer table (add their package to LAYERS): {loose}"


def test_every_package_docstring_names_what_it_may_import() -> None:
    """Each subpackage's docstring holds a ``May import:`` line naming exactly the public units below it."""
    wrong = []
    for package, layer in LAYERS.items():
        path = MODULES.get(package)
        if path is None or path.stem != "__init__" or package == "advgym.wrappers":
            continue
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
        said = " ".join(doc.partition("May import:")[2].split()).split(". ")[0].rstrip(".")
        below = {u for u, lay in LAYERS.items() if lay < layer and not u.split(".")[1].startswith("_")}
        if {s.strip() for s in said.split(",") if s.strip()} != below:
            wrong.append(f"{path.relative_to(ROOT)}: 'May import: {said}' but the layers below are {sorted(below)}")
    assert not wrong, "\n".join(wrong)


def test_every_import_goes_downward() -> None:
    wrong = upward(graph(), LAYERS)
    assert not wrong, "imports that go up or sideways in the layer table:\n" + "\n".join(wrong)


def test_the_import_graph_has_no_cycle() -> None:
    edges = graph()
    found = cycles(edges)
    lines = []
    for component in found:
        lines.append("cycle: " + ", ".join(component))
        lines += [f"  {e}" for e in edges if e.importer in component and e.imported in component]
    assert not found, "advgym modules import each other:\n" + "\n".join(lines)


def test_no_private_name_is_imported_from_another_module() -> None:
    private = private_crossings(graph())
    assert not private, "private names imported across modules:\n" + "\n".join(private)


def test_the_graph_includes_imports_inside_functions() -> None:
    # advgym.cli imports the report only inside _evaluate
    assert any(unit(e.imported) == "advgym.report" for e in imports("advgym.cli"))


def test_the_checks_fail_on_a_broken_synthetic_graph() -> None:
    down = Edge("advgym.report.writer", "advgym.engine.rollout", ("RolloutEngine",), 1)
    up = Edge("advgym.engine.rollout", "advgym.report.writer", ("write_report",), 2)
    sideways = Edge("advgym.search.adversaries", "advgym.estimation.importance", ("AVFEstimator",), 3)
    inside = Edge("advgym.engine.rollout", "advgym.engine.episode", ("run_episode",), 4)
    facade = Edge("advgym.engine.rollout", "advgym", (), 5)
    unknown = Edge("advgym.engine.rollout", "advgym.nowhere.thing", ("x",), 6)
    assert upward([down, inside, facade], LAYERS) == []
    assert [w.split(" (")[0] for w in upward([down, up, sideways, unknown], LAYERS)] == [
        str(up),
        str(sideways),
        str(unknown),
    ]
    back = Edge("advgym.engine.episode", "advgym.engine.rollout", ("RolloutEngine",), 7)
    assert cycles([down, inside]) == []
    assert cycles([down, inside, back]) == [["advgym.engine.episode", "advgym.engine.rollout"]]
    assert private_crossings([Edge("advgym.cli", "advgym.engine.rollout", ("_pool", "__all__"), 8)]) == [
        "advgym/cli.py:8 advgym.cli -> advgym.engine.rollout (_pool)"
    ]


@pytest.mark.parametrize(
    "old",
    [
        "advgym.estimators",
        "advgym.rollout",
        "advgym.estimation.estimators",
        "advgym.estimation.stopping",
        "advgym.estimation.cross_entropy",
    ],
)
def test_an_old_module_path_is_gone(old: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Before a first release a moved module is deleted, not aliased: its old path does not import."""
    monkeypatch.delitem(sys.modules, old, raising=False)
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(old)


def test_every_public_name_of_advgym_is_its_definition() -> None:
    """``advgym.X`` loads X from the module that defines it (no re-export in between)."""
    for name, module in advgym._EXPORTS.items():
        assert getattr(advgym, name).__module__ == module, name


def borrowed_names(path: Path) -> list[str]:
    """``from advgym.m import X`` in ``path`` where module m only imported X (a package ``__init__`` excepted)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if not isinstance(node, ast.ImportFrom) or node.level or not (node.module or "").startswith("advgym."):
            continue
        if node.module not in MODULES or MODULES[node.module].stem == "__init__" or node.module in OPTIONAL:
            continue
        module = importlib.import_module(node.module)
        for alias in node.names:
            value = getattr(module, alias.name, None)
            home = value.__module__ if inspect.isclass(value) or inspect.isfunction(value) else node.module
            if home != node.module:
                where = f"{path.relative_to(ROOT)}:{node.lineno}"
                found.append(f"{where} {alias.name} from {node.module} (defined in {home})")
    return found


def test_every_public_name_has_one_import_path() -> None:
    """A module lists in ``__all__`` only what it defines, and every import takes a name from its definition."""
    exported = []
    for name in sorted(MODULES):
        if MODULES[name].stem == "__init__" or name in OPTIONAL:
            continue
        module = importlib.import_module(name)
        for attr in getattr(module, "__all__", ()):
            value = getattr(module, attr)
            if (inspect.isclass(value) or inspect.isfunction(value)) and value.__module__ != name:
                exported.append(f"{name}.__all__: {attr} (defined in {value.__module__})")
    files = [*MODULES.values(), *(p for d in ("tests", "benchmarks", "examples") for p in (ROOT / d).rglob("*.py"))]
    borrowed = [line for path in files for line in borrowed_names(path)]
    assert not exported + borrowed, "names with a second import path:\n" + "\n".join(exported + borrowed)


def test_every_estimator_subclasses_the_one_base_and_estimate_is_written_once() -> None:
    import advgym.estimation as estimation

    classes = [getattr(estimation, n) for n in estimation.__all__ if n.endswith("Estimator") and n != "Estimator"]
    assert {c.__name__ for c in classes} == {"VMCEstimator", "AVFEstimator", "AdaptiveAVFEstimator",
                                             "CrossEntropyEstimator", "SplittingEstimator"}  # fmt: skip
    for cls in classes:
        assert issubclass(cls, estimation.Estimator), cls
        assert "estimate" not in vars(cls), f"{cls.__name__} writes its own estimate()"


def test_every_estimation_package_exports_what_its_modules_make_public() -> None:
    """A package ``__init__`` is the public surface: each name in it imports, from the module that defines it."""
    for package in ("advgym.estimation", "advgym.estimation.anytime", "advgym.estimation.peers"):
        module = importlib.import_module(package)
        for name in module.__all__:
            value = getattr(module, name)
            defined = getattr(value, "__module__", package)
            assert defined.startswith("advgym.estimation"), (package, name, defined)


BENCHMARKS = ROOT / "benchmarks"


@pytest.mark.parametrize("script", sorted(p.stem for p in BENCHMARKS.glob("*.py")))
def test_every_benchmark_script_imports(script: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each script's imports resolve in the current layout (a moved module breaks the command its docs give)."""
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    module = importlib.import_module(script)
    assert callable(getattr(module, "main", None)), f"benchmarks/{script}.py has no main()"
