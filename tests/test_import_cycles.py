"""No import cycle between sdre_cli's modules, not even one hidden in a function.

The graph is read from the source with :mod:`ast`: every ``import`` and ``from ... import``
anywhere in a module (module level, inside functions and classes, relative ones resolved),
except those under ``if TYPE_CHECKING:`` (never run). Importing ``a.b.c`` also runs the
packages ``a`` and ``a.b``, so those are edges too.
"""

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "sdre_cli"


def _modules() -> dict[str, Path]:
    out = {}
    for path in PKG.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST):
    """Every import node of ``tree``, at any depth, but those under ``if TYPE_CHECKING:``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _targets(module: str, is_package: bool, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The dotted names an import statement may load (a ``from m import x`` may load ``m.x``)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        here = module.split(".") if is_package else module.split(".")[:-1]
        here = here[: len(here) - node.level + 1]
        base = ".".join(here + ([base] if base else []))
    return [base] + [f"{base}.{a.name}" for a in node.names]


def import_graph() -> dict[str, set[str]]:
    """``module -> {sdre_cli modules it imports}``, with the parent packages every import runs."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        for node in _imports(ast.parse(path.read_text(), str(path))):
            for name in _targets(mod, path.name == "__init__.py", node):
                while name and name not in mods:  # `from pkg.mod import func` -> pkg.mod
                    name = name.rpartition(".")[0]
                while name:
                    if name != mod and not mod.startswith(name + "."):  # a package runs before its modules
                        graph[mod].add(name)
                    name = name.rpartition(".")[0]
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    cycles = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        cycles.append(sorted(comp))
    return cycles


def test_no_import_cycle():
    graph = import_graph()
    cycles = find_cycles(graph)
    detail = [{m: sorted(graph[m] & set(c)) for m in c} for c in cycles]
    assert not cycles, detail


def test_the_walk_sees_function_level_and_relative_imports():
    # The detector itself, on a made-up graph and on the real one: a cycle of three is found,
    # and a known function-level import of the package is an edge.
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []
    graph = import_graph()
    assert "sdre_cli.pipeline" in graph["sdre_cli.cli"]  # imported inside the commands' functions
    assert "sdre_cli.core" in graph["sdre_cli.study.config"]  # via sdre_cli.core.inertia: the package runs first
    tree = ast.parse("from . import x\nfrom ..core import y\ndef f():\n    from .z import w\n")
    found = [t for n in _imports(tree) for t in _targets("sdre_cli.study.m", False, n)]
    assert {"sdre_cli.study.x", "sdre_cli.core.y", "sdre_cli.study.z.w"} <= set(found)
    guarded = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from sdre_cli import cli\n")
    assert [n.module for n in _imports(guarded)] == ["typing"]


def test_config_module_imports_no_numba():
    # A fresh interpreter: what `import sdre_cli.study.config` alone pulls in.
    code = "import sys, sdre_cli.study.config\nprint(sorted(m for m in sys.modules if m.split('.')[0] == 'numba'))"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
