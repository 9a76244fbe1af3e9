"""The import structure of the package: no import cycle anywhere, the layering rule, no private name used
across modules.

Every import statement of every module under ``psirl/``, ``models/`` and ``analysis/`` counts, including the
ones inside functions (a lazy import is still a dependency); imports under ``if TYPE_CHECKING:`` do not.
The layering rule (docs/design.md section 2): the library (``psirl.*``) never imports the model definitions
(``psirl.models``) or the experiments (``psirl.analysis``), except the command line (``psirl.cli``, the top of
the house, which chooses the default models); ``psirl.models`` never imports ``psirl.analysis``; nothing
below the command line imports it. The storage modules (:data:`STORAGE_IMPORTS`) sit below every method.
A name starting with ``_`` (dunder names aside) is private to its module: no other module imports it or reads
it as ``module._name``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Source folder -> the package it installs as (pyproject.toml's package-dir).
FOLDERS = {"psirl": "psirl", "models": "psirl.models", "analysis": "psirl.analysis"}


def _modules() -> dict[str, Path]:
    found = {}
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join([package, *parts])] = path
    return found


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imported_names(tree: ast.AST) -> list[str]:
    """Dotted names imported anywhere in ``tree`` (``from a import b`` gives ``a.b``, which may be a module)."""
    names: list[str] = []

    def visit(node):
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
            names.extend(f"{node.module}.{alias.name}" for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return names


def _internal(name: str) -> str | None:
    """The package module that importing ``name`` loads (its longest known prefix), or None if external."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in MODULES:
            return candidate
    return None


def _graph() -> dict[str, set[str]]:
    graph = {}
    for module, path in MODULES.items():
        targets = {_internal(n) for n in _imported_names(ast.parse(path.read_text(), str(path)))}
        graph[module] = {t for t in targets if t is not None and t != module}
    return graph


GRAPH = _graph()


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def connect(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return out


def test_the_walk_sees_the_package():
    # the walker itself: it finds the modules and the edges it must (a broken walk would pass vacuously)
    assert {"psirl.cli", "psirl.irl.sirl", "psirl.irl.mcem", "psirl.models.birl", "psirl.analysis.methods"} <= set(
        MODULES
    )
    assert "psirl.mdp" in GRAPH["psirl.models.birl"] and GRAPH["psirl.io"] == {"psirl.files", "psirl.mdp"}
    assert "psirl.irl.mcem" in GRAPH["psirl.irl.sirl"] and "psirl.irl.sirl_io" in GRAPH["psirl.irl.sirl"]
    assert "psirl.models.birl" in GRAPH["psirl.cli.methods"]  # a lazy import inside a function counts
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle():
    assert _cycles(GRAPH) == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_layering(module):
    targets = GRAPH[module]
    if module.startswith("psirl.analysis"):
        return
    if module.startswith("psirl.models"):
        assert not {t for t in targets if t.startswith("psirl.analysis")}
        return
    if module in ("psirl.cli", "psirl.__main__") or module.startswith("psirl.cli."):
        assert not {t for t in targets if t.startswith("psirl.analysis")}  # analysis/ adds commands by entry point
        return
    upward = {t for t in targets if t == "psirl.cli" or t.startswith(("psirl.cli.", "psirl.models", "psirl.analysis"))}
    assert not upward, f"library module {module} imports {sorted(upward)}"


#: The storage modules and the only psirl modules each may import, lazily or not: files below everything,
#: worlds and demos (``psirl.io``) and the shared result layout (``psirl.results``) below every method, so
#: that no method is reached from them by an import inside a function (each method's own result builder lives
#: beside it: ``psirl.irl.point_io``, ``psirl.irl.sirl_io``, ``psirl.irl.birl_io``).
STORAGE_IMPORTS = {
    "psirl.files": set(),
    "psirl.io": {"psirl.files", "psirl.mdp"},
    "psirl.results": {"psirl.files", "psirl.likelihood", "psirl.mdp"},
}


@pytest.mark.parametrize("module", sorted(STORAGE_IMPORTS))
def test_storage_modules_import_no_method(module):
    extra = GRAPH[module] - STORAGE_IMPORTS[module]
    assert not extra, f"{module} imports {sorted(extra)}"


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _private_uses(module: str, tree: ast.AST) -> list[str]:
    """``module``'s uses of another package module's private names: ``from psirl.X import _name`` and
    ``X._name`` where ``X`` is bound to a package module (``import psirl.X as X``, ``from psirl import X``)."""
    found = []
    bound: dict[str, str] = {}  # local name -> the dotted name it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                source = _internal(f"{node.module}.{alias.name}")
                if source is None:
                    continue
                bound[alias.asname or alias.name] = f"{node.module}.{alias.name}"
                if _private(alias.name) and _internal(node.module) != module:
                    found.append(f"{module}: from {node.module} import {alias.name}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if _internal(alias.name) is not None:
                    local = alias.asname or alias.name.split(".")[0]
                    bound[local] = alias.name if alias.asname else local
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and _private(node.attr)):
            continue
        parts, base = [], node.value
        while isinstance(base, ast.Attribute):
            parts.append(base.attr)
            base = base.value
        if isinstance(base, ast.Name) and base.id in bound:
            target = ".".join([bound[base.id], *reversed(parts)])
            if target in MODULES and target != module:
                found.append(f"{module}: {target}.{node.attr}")
    return found


def test_the_private_name_walk_finds_both_forms():
    code = (
        "import psirl.io as pio\n"
        "from psirl import files\n"
        "from psirl.results import _hidden, reward_draws\n"
        "def f(world):\n"
        "    return pio._x, files._y, files.__name__, world._replace(), reward_draws._z\n"
    )
    assert _private_uses("psirl.plots", ast.parse(code)) == [
        "psirl.plots: from psirl.results import _hidden",
        "psirl.plots: psirl.io._x",
        "psirl.plots: psirl.files._y",
    ]
    assert _private_uses("psirl.results", ast.parse("from psirl.results import _hidden")) == []


def test_no_private_name_is_used_across_modules():
    """No module imports another's ``_name`` or reads ``module._name`` (models/dsirl.py once imported the first
    stage's private ``_flat_spec``): what another module needs is public, named for what it is."""
    offenders = []
    for module, path in MODULES.items():
        offenders += _private_uses(module, ast.parse(path.read_text(), str(path)))
    assert offenders == []


def test_one_top_level_name_installed():
    """The installed distribution has one top-level package, ``psirl`` (models/ and analysis/ install as
    ``psirl.models`` and ``psirl.analysis``); checked on the install the tests run against."""
    import importlib.metadata
    import tomllib

    import psirl.analysis
    import psirl.models

    top = importlib.metadata.distribution("psirl").read_text("top_level.txt")
    assert top is not None and top.split() == ["psirl"]
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert all(p == "psirl" or p.startswith("psirl.") for p in setuptools["packages"])
    assert Path(psirl.models.__file__).resolve().parent == ROOT / "models"
    assert Path(psirl.analysis.__file__).resolve().parent == ROOT / "analysis"
