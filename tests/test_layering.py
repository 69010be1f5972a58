"""The dependency rule, read from the source (AST): the foundation at the bottom, then capture →
calibration → online, the app on top; nothing imports upward and there are no import circles.

Every import counts — module level, inside functions and under ``TYPE_CHECKING`` alike: a lazy
import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("rig", "capture", "calibration", "online")
#: Layer names, bottom first.
LAYERS = ("foundation", "capture", "calibration", "online", "app")


def layer(module: str) -> str:
    """The layer a first-party module belongs to (see README, Layout)."""
    top = module.split(".")[0]
    if top == "rig":
        parts = module.split(".")
        return "app" if len(parts) > 1 and parts[1] in ("app", "__main__") else "foundation"
    return top


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(name: str) -> bool:
    p = REPO.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _imports(path: Path, module: str) -> set[str]:
    """First-party modules ``path`` imports (``from a.b import c`` counts ``a.b.c`` when c is a
    module, else ``a.b``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            names = [f"{base}.{a.name}" if _is_module(f"{base}.{a.name}") else base
                     for a in node.names]
        else:
            continue
        out.update(n for n in names if n.split(".")[0] in PACKAGES)
    return out


def import_graph() -> dict[str, set[str]]:
    graph = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            name = _module_name(path)
            graph[name] = _imports(path, name) - {name}
    return graph


GRAPH = import_graph()


def test_the_graph_is_read():
    """The reader sees the imports it must judge (a broken reader would pass everything)."""
    assert "capture.pipeline" in GRAPH and "rig.app.daemon" in GRAPH
    assert "capture.multiview" in GRAPH["capture.pipeline"]
    assert "rig.errors" in GRAPH["capture.pipeline"]
    assert {"capture.pipeline", "online.finetune"} <= GRAPH["rig.app.daemon"]


def test_layer_of():
    assert layer("rig") == layer("rig.errors") == layer("rig.views") == "foundation"
    assert layer("rig.app.daemon") == layer("rig.__main__") == "app"
    assert layer("capture.sim.rig") == "capture" and layer("online.stream") == "online"


@pytest.mark.parametrize("low", LAYERS)
def test_nothing_imports_upward(low):
    upward = [
        f"{m} ({layer(m)}) imports {d} ({layer(d)})"
        for m, deps in sorted(GRAPH.items()) if layer(m) == low
        for d in sorted(deps) if LAYERS.index(layer(d)) > LAYERS.index(low)
    ]
    assert upward == []


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_circles():
    assert _cycles(GRAPH) == []
