"""The package's shape: no import cycles (lazy imports inside functions count), no backend switching.

Oracle: the source itself, parsed with `ast` (every Import and ImportFrom node, at any depth).
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "legau_min"


def import_graph() -> dict[str, set[str]]:
    """module -> the legau_min modules it imports anywhere in its source (top level or inside a function)."""
    mods = {p.stem for p in PKG.glob("*.py")}
    graph = {}
    for path in sorted(PKG.glob("*.py")):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level == 1:  # from .x import y / from . import x
                    names = [node.module.split(".")[0]] if node.module else [a.name for a in node.names]
                elif node.level == 0 and node.module and node.module.split(".")[0] == "legau_min":
                    parts = node.module.split(".")
                    names = parts[1:2] if len(parts) > 1 else [a.name for a in node.names]
                else:
                    names = []
                deps.update(names)
            elif isinstance(node, ast.Import):
                deps.update(a.name.split(".")[1] for a in node.names if a.name.startswith("legau_min."))
        graph[path.stem] = {d for d in deps if d in mods and d != path.stem}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle [a, b, ..., a] of the directed graph, or None (depth-first search with colours)."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                return stack[stack.index(d) :] + [d]
            if d not in state and (c := visit(d)):
                return c
        state[m] = "done"
        stack.pop()
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_graph_sees_lazy_imports():
    # the known lazy edges must be in the graph, or the acyclicity test below would prove nothing
    g = import_graph()
    assert "load_checkpoint" in (PKG / "predict.py").read_text() and "checkpoints" in g["predict"]
    assert "shapes" in g["evaluate"] and "encoder" in g["model"]


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_model_and_encoder_do_not_reach_the_dataset():
    g = import_graph()
    for m in ("model", "encoder", "checkpoints", "splat", "categories"):
        assert not g[m] & {"data", "shapes", "train", "render"}, (m, g[m])


def test_no_module_switches_the_matplotlib_backend():
    # a library that calls matplotlib.use() takes the notebook's inline backend away (its figures vanish)
    for path in PKG.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "use":
                owner = node.func.value
                assert not (isinstance(owner, ast.Name) and owner.id in ("matplotlib", "mpl")), path.name
        assert "matplotlib.use(" not in path.read_text(), path.name
