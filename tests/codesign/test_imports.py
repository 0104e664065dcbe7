"""The import graph of the project's own modules (dcmg_model, codesign, services): acyclic and
layered (dcmg_model <- codesign <- services).

Built from the source with ast, without importing anything: every ``import`` and ``from ...
import`` statement counts, at module level or inside a function, class or ``if``/``try``
block, relative imports resolved against the importing module's package.  ``from a.b import c``
is an edge to the module ``a.b.c`` when that is a module of the project, else to ``a.b``.  An
import names the module it loads; the packages around it (``a/__init__.py`` for ``a.b``) are
not counted as edges (what they import is counted in their own node).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("dcmg_model", "codesign", "services")
LAYER = {"dcmg_model": 0, "codesign": 1, "services": 2}  # a module may import its own layer or below


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            rel = f.relative_to(root).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = f
    return mods


def _resolve(node: ast.ImportFrom, name: str, is_pkg: bool) -> str:
    """The absolute module of a `from` import (relative levels resolved)."""
    if node.level == 0:
        return node.module or ""
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    up = node.level - 1
    if up > len(base):
        raise ImportError(f"{name}: relative import beyond the top-level package")
    base = base[: len(base) - up]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    mods = project_modules(root)
    graph = {m: set() for m in mods}
    for name, path in mods.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):  # every statement, also inside functions and classes
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                mod = _resolve(node, name, is_pkg)
                for a in node.names:
                    sub = f"{mod}.{a.name}"
                    targets.append(sub if sub in mods else mod)
            for t in targets:
                # the longest project module that is t or a package containing it
                parts = t.split(".")
                while parts and ".".join(parts) not in mods:
                    parts.pop()
                if parts and ".".join(parts) != name:
                    graph[name].add(".".join(parts))
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as [a, b, ..., a], or None (iterative depth-first search)."""
    state = {m: 0 for m in graph}  # 0 new, 1 on the stack, 2 done
    for start in sorted(graph):
        if state[start]:
            continue
        stack = [(start, iter(sorted(graph[start])))]
        path = [start]
        state[start] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                state[node] = 2
                stack.pop()
                path.pop()
            elif state[nxt] == 1:
                return path[path.index(nxt):] + [nxt]
            elif state[nxt] == 0:
                state[nxt] = 1
                path.append(nxt)
                stack.append((nxt, iter(sorted(graph[nxt]))))
    return None


def test_the_graph_sees_function_level_and_relative_imports():
    g = import_graph()
    assert "codesign.pipeline" in g and "dcmg_model.schema" in g["codesign.pipeline"]
    assert "codesign.problem" in g["codesign.paper"]  # relative, module level
    assert "codesign.verify" in g["codesign.pipeline"]  # relative, inside a method
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_import_graph_is_acyclic():
    cyc = find_cycle(import_graph())
    assert cyc is None, "import cycle: " + " -> ".join(cyc)


def test_layering():
    bad = [(a, b) for a, deps in import_graph().items() for b in deps
           if LAYER[b.split(".")[0]] > LAYER[a.split(".")[0]]]
    assert not bad, f"imports against the layering dcmg_model <- codesign <- services: {sorted(bad)}"
