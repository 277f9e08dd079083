"""Code layout: the library's modules import no cycle and no checkout package, and nothing edits sys.path."""
from __future__ import annotations

import ast
from collections.abc import Container, Iterator
from pathlib import Path

from conftest import REPO

SRC = REPO / "src"
CHECKOUT_PACKAGES = {"pipelines", "stages", "bench", "scripts", "tests"}  # beside src/, not installed with diwa


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted((SRC / "diwa").rglob("*.py"))}


def _imports(tree: ast.AST, package: str, modules: Container[str]) -> Iterator[tuple[str, int]]:
    """(module, line) of every import, in functions too; `from a import b` is a.b if that is a module, else a."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from ((alias.name, node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from . import x, from ..a import b
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                yield (sub if sub in modules else base), node.lineno


def _module_imports(module: str) -> Iterator[tuple[str, int]]:
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    return _imports(ast.parse(path.read_text(), str(path)), package, MODULES)


def _graph() -> dict[str, dict[str, int]]:
    """Module -> {module of diwa it imports: line of the first such import}."""
    graph: dict[str, dict[str, int]] = {}
    for module in MODULES:
        edges = graph.setdefault(module, {})
        for target, line in _module_imports(module):
            if target in MODULES and target != module:
                edges.setdefault(target, line)
    return graph


def _find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One import cycle as [a, b, ..., a], or None (depth-first search for an edge back onto the path)."""
    done: set[str] = set()
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        path.append(node)
        for target in graph[node]:
            if target in path:
                return path[path.index(target):] + [target]
            if target not in done and (cycle := visit(target)):
                return cycle
        done.add(path.pop())
        return None

    for start in graph:
        if start not in done and (cycle := visit(start)):
            return cycle
    return None


def test_imports_are_read_inside_functions_and_relative_ones_resolved() -> None:
    tree = ast.parse("import a.b\ndef f():\n    from . import m, name\n    from ..q import r\n")
    assert list(_imports(tree, "p.s", {"p.s.m"})) == [("a.b", 1), ("p.s.m", 3), ("p.s", 3), ("p.q", 4)]


def test_the_cycle_search_finds_a_cycle_and_only_a_cycle() -> None:
    assert _find_cycle({"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b": 1, "c": 1}, "b": {"c": 2}, "c": {}}) is None


def test_src_diwa_has_no_import_cycle() -> None:
    graph = _graph()
    cycle = _find_cycle(graph)
    assert cycle is None, "import cycle: " + "; ".join(
        f"{a} imports {b} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:]))


def test_src_diwa_imports_no_package_of_the_checkout() -> None:
    found = [f"{MODULES[m].relative_to(REPO)}:{line} imports {target}" for m in MODULES
             for target, line in _module_imports(m) if target.split(".")[0] in CHECKOUT_PACKAGES]
    assert not found, "the installed library cannot import the checkout's packages:\n" + "\n".join(found)


def _sys_path_uses(path: Path) -> Iterator[int]:
    """Lines of `path` that touch sys.path (sys.path..., from sys import path) or call site.addsitedir."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and \
                (node.value.id, node.attr) in (("sys", "path"), ("site", "addsitedir")):
            yield node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module in ("sys", "site") and \
                any(alias.name in ("path", "addsitedir") for alias in node.names):
            yield node.lineno


def test_src_and_bench_do_not_edit_sys_path() -> None:
    found = [f"{path.relative_to(REPO)}:{line}" for folder in ("src", "bench")
             for path in sorted((REPO / folder).rglob("*.py")) for line in _sys_path_uses(path)]
    assert not found, "run from the repository root (python -m ...) instead of editing sys.path:\n" + "\n".join(found)
