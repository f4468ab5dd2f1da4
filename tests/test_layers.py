"""The import graph follows docs/DESIGN.md: no arrow from a lower package to a higher one, and no
cycle between files (or packages). Walks every import with `ast`, lazy ones inside functions too:
a lazy import is still a dependency, it only changes when it is paid for."""
from __future__ import annotations

import ast
from pathlib import Path
from typing import Dict, List, Set

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("opa_tasks", "perception", "policies", "checkpoints", "opa")
# DESIGN.md's table: what each package may import (besides itself)
ALLOWED = {
    "opa_tasks": set(),
    "perception": {"opa_tasks"},
    "policies": {"opa_tasks", "perception.scene_graph"},
    "checkpoints": {"policies"},
    "opa": {"opa_tasks", "perception", "policies", "checkpoints"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> Dict[str, Set[str]]:
    """{module: project modules it imports}, for every .py file of the five packages."""
    files = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph: Dict[str, Set[str]] = {}
    for mod, path in files.items():
        deps: Set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names: List[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for name in names:
                # the longest project module the name refers to (`from pkg import mod` names a module)
                while name and name not in files:
                    name = name.rpartition(".")[0]
                if name and name != mod:
                    deps.add(name)
        graph[mod] = deps
    return graph


def _allowed(src: str, dst: str) -> bool:
    sp, dp = src.split(".")[0], dst.split(".")[0]
    if sp == dp:
        return True
    return any(dst == a or dst.startswith(a + ".") for a in ALLOWED[sp])


def test_no_upward_imports():
    bad = sorted(f"{s} -> {d}" for s, deps in import_graph().items() for d in deps if not _allowed(s, d))
    assert not bad, "imports against docs/DESIGN.md's table:\n" + "\n".join(bad)


def _cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on: Set[str] = set()
    out: List[List[str]] = []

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


def test_no_cycles_between_files():
    graph = import_graph()
    # a package's __init__ re-exporting its own modules is not a cycle of meaning: drop init -> child edges
    flat = {m: {d for d in deps if not d.startswith(m + ".")} for m, deps in graph.items()}
    assert not _cycles(flat), f"import cycles: {_cycles(flat)}"


def test_no_cycles_between_packages():
    top: Dict[str, Set[str]] = {p: set() for p in PACKAGES}
    for s, deps in import_graph().items():
        top[s.split(".")[0]].update(d.split(".")[0] for d in deps if d.split(".")[0] != s.split(".")[0])
    assert not _cycles(top), f"package cycles: {_cycles(top)}"


def test_the_walk_sees_imports():
    # guards the checks above against a walk that finds nothing
    graph = import_graph()
    assert "opa_tasks.poses" in graph["perception.scene_graph"]
    assert "policies.opa.checkpoint_io" in graph["checkpoints"]
