"""The import graph of a package, read from its source with :mod:`ast` (nothing is
imported or executed).

Two users: the architecture test (no cycles, no ``_private`` name imported from another
module, no import against the layer order of ``docs/architecture.md``), and the study
pipeline, whose stage keys hash the source of every module a stage's code can reach.
Function-level imports count like top-level ones: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Import", "closure", "cycles", "import_graph", "module_files", "parse_imports"]


@dataclass(frozen=True)
class Import:
    """One import statement's effect: ``importer`` needs ``target`` (a module of the
    package); ``name`` is the name taken from it (``None`` for ``import target``)."""

    importer: str
    target: str
    name: str | None
    line: int


def module_files(root: str | Path, package: str = "pendulab") -> dict[str, Path]:
    """Every module of ``package`` whose folder is ``root``: dotted name -> source file."""
    root = Path(root)
    out: dict[str, Path] = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).with_suffix("")
        parts = [package, *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(base: str, module: str | None, level: int, is_package: bool) -> str | None:
    if level == 0:
        return module
    parts = base.split(".")
    if not is_package:
        parts = parts[:-1]
    if level > 1:
        parts = parts[: len(parts) - (level - 1)]
    return ".".join([*parts, module] if module else parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _walk_runtime(tree: ast.AST) -> Iterable[ast.AST]:
    """Every node of ``tree`` except the bodies of ``if TYPE_CHECKING:`` (never run)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            todo.extend(node.orelse)
            continue
        todo.extend(ast.iter_child_nodes(node))


def parse_imports(name: str, path: Path, modules: Mapping[str, Path],
                  package: str = "pendulab") -> list[Import]:
    """The imports of module ``name`` (source ``path``) that land in ``package``.

    ``from a import b`` is an import of module ``a.b`` when that is a module, else of
    ``a`` (taking the name ``b``). Imports under ``if TYPE_CHECKING:`` do not count:
    they never run.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    found: list[Import] = []
    for node in _walk_runtime(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == package or alias.name.startswith(package + "."):
                    found.append(Import(name, alias.name, None, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(name, node.module, node.level, is_package)
            if base is None or not (base == package or base.startswith(package + ".")):
                continue
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in modules:
                    found.append(Import(name, sub, None, node.lineno))
                else:
                    found.append(Import(name, base, alias.name, node.lineno))
    return found


def import_graph(root: str | Path, package: str = "pendulab") -> dict[str, list[Import]]:
    """Module -> the package imports it makes, for every module under ``root``."""
    modules = module_files(root, package)
    return {m: parse_imports(m, p, modules, package) for m, p in modules.items()}


def _parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def closure(graph: Mapping[str, Iterable[Import]], start: Iterable[str]) -> set[str]:
    """Every module that importing ``start`` runs: their imports, transitively, and the
    ``__init__`` of every package on the way (importing ``a.b`` runs ``a`` first)."""
    seen: set[str] = set()
    todo = list(start)
    while todo:
        m = todo.pop()
        if m in seen or m not in graph:
            continue
        seen.add(m)
        todo.extend(_parents(m))
        todo.extend(imp.target for imp in graph[m])
    return seen


def cycles(graph: Mapping[str, Iterable[Import]]) -> list[list[str]]:
    """The import cycles (strongly connected components of more than one module, or a
    module importing itself), each sorted, by Tarjan's algorithm.

    A submodule importing its own package's ``__init__`` names (``from pendulab import
    x``) is an edge like any other; the implicit "package first" order is not.
    """
    edges = {m: sorted({i.target for i in imps if i.target in graph})
             for m, imps in graph.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:  # recursion depth is bounded by the module count
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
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
            if len(comp) > 1 or v in edges[v]:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out
