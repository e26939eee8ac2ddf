"""The package layering holds, no module imports itself back, and a class name means one class.

Layers, bottom up: ``planner`` <- ``controller`` <- ``service``; ``clients``, ``sim`` and
``bench`` sit at the edge and may import any layer, which never imports them. Every
import statement counts, at module level or inside a function (a deferred import is
still a dependency), except those under ``if TYPE_CHECKING:`` (annotations only).
The graph is read from the source with ``ast``: nothing is imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("planner", "controller", "service", "clients", "sim", "bench")
ALLOWED = {
    "planner": {"planner"},
    "controller": {"planner", "controller"},
    "service": {"planner", "controller", "service"},
    "clients": set(PACKAGES),
    "sim": set(PACKAGES),
    "bench": set(PACKAGES),
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, module: str, is_package: bool, known: set[str]) -> set[str]:
    """The project modules ``module`` imports (``from a import b`` counts ``a.b`` when that is a module, else ``a``)."""
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                out.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".")
                anchor = anchor[: len(anchor) - node.level + (1 if is_package else 0)]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                out.add(sub if sub in known else base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return {m for m in out if m.split(".")[0] in PACKAGES}


def import_graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    known = set(files)
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        deps = set()
        for m in _imports(tree, name, path.name == "__init__.py", known):
            while m not in known and "." in m:  # "planner.cell.Cell" style leftovers resolve to their module
                m = m.rsplit(".", 1)[0]
            if m in known and m != name:
                deps.add(m)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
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
            strong(v)
    return out


def test_the_graph_is_read() -> None:
    g = import_graph()
    assert "planner.cell" in g["planner.robot"] or "planner.robot" in g["planner.cell"]  # the scan sees imports, deferred ones too
    assert "controller.mpc" in g["controller.mpc_servo"]


def test_layers_import_only_downwards() -> None:
    bad = [f"{m} imports {d}" for m, deps in sorted(import_graph().items()) for d in sorted(deps) if d.split(".")[0] not in ALLOWED[m.split(".")[0]]]
    assert not bad, bad


def test_no_import_cycles() -> None:
    found = cycles(import_graph())
    assert not found, found


def test_class_names_are_unique() -> None:
    """Two module-level classes of one name (three ``Region``s, two ``_Strict``s before) are
    two concepts with one name: each gets the name of what it is."""
    where: dict[str, list[str]] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.parse(path.read_text(encoding="utf-8")).body:
                if isinstance(node, ast.ClassDef):
                    where.setdefault(node.name, []).append(_module_name(path))
    twice = {name: mods for name, mods in where.items() if len(mods) > 1}
    assert not twice, twice


def test_cycle_detection_finds_a_cycle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
