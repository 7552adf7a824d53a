"""The package's modules import each other without circles.

Every ``import`` and ``from ... import`` of a hevbook module is an edge, the lazy ones inside
functions included: a circle that only a function-level import hides is still a circle, since
the two modules then cannot be read (or moved) one without the other. A helper that two
modules share lives below both.
"""

from __future__ import annotations

import ast
import pathlib

import hevbook

PACKAGE = pathlib.Path(hevbook.__file__).parent


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, name: str, is_package: bool, modules: set) -> set:
    """The hevbook modules that the module ``name`` (source text ``source``) imports; a name
    imported from a package counts as its submodule when one of that name exists."""
    package = name if is_package else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "hevbook")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "hevbook":
                continue
            subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules]
            found.update(subs if subs else [target])
    return {m for m in found if m in modules and m != name}


def import_graph() -> dict:
    """``{module: set of hevbook modules it imports}`` for every module of the package."""
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {_module_name(p) for p in paths}
    return {_module_name(p): imports_of(p.read_text(), _module_name(p), p.name == "__init__.py",
                                        modules) for p in paths}


def circles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_module_imports_itself_round_a_circle():
    found = circles(import_graph())
    assert not found, "import circles (each a set of modules that import one another):\n  " + \
        "\n  ".join(" <-> ".join(c) for c in found)


def test_the_graph_sees_lazy_imports_and_finds_a_circle():
    """The check sees imports inside functions, or it could not catch the circles it was
    written for (``bench`` and ``marl.benchmark`` importing each other lazily)."""
    modules = {"hevbook.bench", "hevbook.marl", "hevbook.marl.benchmark"}
    bench = "def run():\n    from .marl.benchmark import bench_train\n"
    marl_bench = "def bench_train():\n    from ..bench import machine_info\n"
    graph = {"hevbook.bench": imports_of(bench, "hevbook.bench", False, modules),
             "hevbook.marl.benchmark": imports_of(marl_bench, "hevbook.marl.benchmark", False,
                                                  modules),
             "hevbook.marl": set()}
    assert graph["hevbook.marl.benchmark"] == {"hevbook.bench"}
    assert circles(graph) == [["hevbook.bench", "hevbook.marl.benchmark"]]
