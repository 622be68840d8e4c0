"""Imports run one way: no circle among the package's modules (function-level imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"schemas": "mocap_retrieval.schemas", "transforms": "mocap_retrieval.transforms", "pipelines": "mocap_retrieval.pipelines"}


def _modules() -> dict[str, Path]:
    mods = {}
    for folder, name in PACKAGES.items():
        for path in (REPO / folder).rglob("*.py"):
            parts = list(path.relative_to(REPO / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([name, *parts])] = path
    return mods


def _graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    graph = {}
    for mod, path in mods.items():
        base = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                stem = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else [])) if node.level else (node.module or "")
                for target in (stem, *(f"{stem}.{a.name}" for a in node.names)):
                    if target in mods and target != mod:
                        deps.add(target)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name in mods)
        graph[mod] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_checker_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_circles():
    mods = _modules()
    assert "mocap_retrieval.transforms.distance" in mods
    assert _cycles(_graph(mods)) == []


def test_layers_import_downwards_only():
    """schemas/ imports nothing of the package above it; transforms/ never imports pipelines/."""
    graph = _graph(_modules())
    up = {mod: sorted(d for d in deps if d.startswith("mocap_retrieval.pipelines"))
          for mod, deps in graph.items() if mod.startswith("mocap_retrieval.transforms")}
    assert {m: d for m, d in up.items() if d} == {}
    schema_up = {mod: sorted(d for d in deps if not d.startswith("mocap_retrieval.schemas"))
                 for mod, deps in graph.items() if mod.startswith("mocap_retrieval.schemas")}
    assert {m: d for m, d in schema_up.items() if d} == {}


def test_no_module_over_the_size_bound():
    """One concept per module: none of the package's modules grows past ~700 lines."""
    sizes = {mod: len(path.read_text().splitlines()) for mod, path in _modules().items()}
    assert {m: n for m, n in sizes.items() if n > 720} == {}
