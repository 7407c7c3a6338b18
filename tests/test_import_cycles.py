"""No import cycles inside ``progvalve/`` or ``server/``.

Every ``import`` and ``from ... import`` of every module is read with :mod:`ast`, at any
depth (module level, inside functions, under ``if TYPE_CHECKING:``), so a cycle hidden in a
function-level import counts as well. ``from pkg import name`` is an edge to ``pkg.name`` when
that is a module, else to ``pkg`` itself (its ``__init__``).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"progvalve": "progvalve", "progvalve_server": "server"}
"""Package name → its directory in the repository (the service ships as ``progvalve_server``)."""


def module_files() -> dict[str, Path]:
    """Dotted module name → file, for every module of the packages."""
    out: dict[str, Path] = {}
    for pkg, folder in PACKAGES.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            parts = [pkg, *path.relative_to(REPO / folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _targets(node: ast.AST, module: str, is_pkg: bool, known: set[str]) -> Iterator[str]:
    if isinstance(node, ast.Import):
        for alias in node.names:
            if alias.name in known:
                yield alias.name
    elif isinstance(node, ast.ImportFrom):
        if node.level:
            base = module.split(".") if is_pkg else module.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            pkg = ".".join([*base, *([node.module] if node.module else [])])
        else:
            pkg = node.module or ""
        for alias in node.names:
            sub = f"{pkg}.{alias.name}"
            if sub in known:
                yield sub
            elif pkg in known:
                yield pkg


def import_graph() -> dict[str, set[str]]:
    files = module_files()
    known = set(files)
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        is_pkg = path.name == "__init__.py"
        edges = {
            t
            for node in ast.walk(tree)
            for t in _targets(node, module, is_pkg, known)
            if t != module
        }
        graph[module] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle_through_a_function_level_import() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    tree = ast.parse("def f():\n    from progvalve_server import services\n")
    known = {"progvalve_server.services"}
    found = {t for n in ast.walk(tree) for t in _targets(n, "progvalve_server.x", False, known)}
    assert found == {"progvalve_server.services"}
    rel = ast.parse("from .engine import simulate_fast\nfrom . import pack\n")
    known = {"progvalve.fast.engine", "progvalve.fast.pack", "progvalve.fast"}
    found = {t for n in ast.walk(rel) for t in _targets(n, "progvalve.fast", True, known)}
    assert found == {"progvalve.fast.engine", "progvalve.fast.pack"}


def test_the_graph_covers_both_packages() -> None:
    graph = import_graph()
    assert "progvalve_server.jobs" in graph
    assert "progvalve.batch" in graph["progvalve_server.jobs"]
    assert "progvalve.sim" in graph["progvalve.batch"]


def test_no_import_cycles_in_progvalve_or_server() -> None:
    found = cycles(import_graph())
    assert found == [], "import cycles: " + "; ".join(" <-> ".join(c) for c in found)
