"""No import cycle in ``stvo``, ``stvo_map`` or ``viewers``.

The test builds the module import graph from the source with :mod:`ast` and looks for strongly
connected components (Tarjan's algorithm); a component of two or more modules (or a module
importing itself) is a cycle, reported as the path ``a:LINE -> b:LINE -> a``.

What counts as an edge ``a -> b`` (``b`` a module of the three packages):

* every ``import`` / ``from ... import`` statement of ``a``, at module level or inside a function
  or class (a cycle hidden by a function-level import is still a cycle); relative imports are
  resolved against ``a``'s package;
* ``import x.y.z`` and ``from x.y import z`` where ``x.y.z`` is a module: an edge to ``x.y.z``;
  ``from x.y import name`` (a name defined in ``x.y``): an edge to ``x.y`` (its ``__init__`` for a
  package).

Not counted: imports inside an ``if TYPE_CHECKING:`` block (never executed; type annotations only),
the implicit import of a module's parent packages (Python initialises them first, so a package's
``__init__`` importing its own submodules is not a cycle), and dynamic imports
(``importlib.import_module``).
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("stvo", "stvo_map", "viewers")


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    """``TYPE_CHECKING`` or ``typing.TYPE_CHECKING``."""
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_nodes(tree: ast.AST):
    """Every Import / ImportFrom node of ``tree`` outside ``if TYPE_CHECKING:`` bodies."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
            continue
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)  # the else branch runs
            continue
        stack.extend(ast.iter_child_nodes(node))


def module_imports(source: str, module: str, is_package: bool, known: set[str]) -> dict[str, int]:
    """``{imported module: first line}`` of ``source`` (the code of ``module``), restricted to the
    modules in ``known``."""
    out: dict[str, int] = {}

    def add(name: str, line: int) -> None:
        if name in known and (name not in out or line < out[name]):
            out[name] = line

    for node in _import_nodes(ast.parse(source)):
        if isinstance(node, ast.Import):
            for a in node.names:
                add(a.name, node.lineno)
            continue
        base = node.module or ""
        if node.level:
            pkg = module.split(".") if is_package else module.split(".")[:-1]
            pkg = pkg[: len(pkg) - (node.level - 1)]
            base = ".".join(pkg + ([base] if base else []))
        for a in node.names:
            sub = f"{base}.{a.name}"
            if a.name != "*" and sub in known:
                add(sub, node.lineno)  # `from pkg import submodule`
            else:
                add(base, node.lineno)  # a name defined in `base`
    return out


def import_graph(root: Path, packages=PACKAGES) -> dict[str, dict[str, int]]:
    """``{module: {imported module: line}}`` over every ``.py`` file of ``packages`` under ``root``."""
    files = {_module_name(p, root): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}
    known = set(files)
    return {m: module_imports(p.read_text(), m, p.name == "__init__.py", known) for m, p in files.items()}


def strongly_connected(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Tarjan's strongly connected components of ``graph`` (iterative), each a list of modules."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, {})))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    u = stack.pop()
                    on_stack.discard(u)
                    comp.append(u)
                    if u == v:
                        break
                out.append(sorted(comp))
    return out


def _cycle_path(graph: dict[str, dict[str, int]], comp: list[str]) -> list[str]:
    """One cycle through ``comp[0]`` inside the component (shortest, by breadth-first search)."""
    inside = set(comp)
    start = comp[0]
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return list(reversed(path)) + [start]
                if w in inside and w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start}")  # a component always has one


def find_cycles(graph: dict[str, dict[str, int]]) -> list[str]:
    """Every import cycle of ``graph``, one line each: ``a:LINE -> b:LINE -> a`` (LINE: where the
    module before the arrow imports the next)."""
    cycles = []
    for comp in strongly_connected(graph):
        if len(comp) == 1 and comp[0] not in graph[comp[0]]:
            continue
        path = _cycle_path(graph, comp)
        hops = [f"{a}:{graph[a][b]}" for a, b in zip(path, path[1:])]
        cycles.append(" -> ".join(hops + [path[-1]]) + (f"  (component of {len(comp)} modules: "
                                                         f"{', '.join(comp)})" if len(comp) > 2 else ""))
    return sorted(cycles)


def test_no_import_cycle_in_the_tree():
    graph = import_graph(REPO)
    assert len(graph) > 100 and sum(map(len, graph.values())) > 300  # the walk found the packages
    cycles = find_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_the_finder_reports_a_planted_cycle(tmp_path):
    pkg = tmp_path / "planted"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from planted import a\n")  # a package importing its submodule: no cycle
    (pkg / "a.py").write_text("import os\n\n\ndef f():\n    from planted.sub import b\n    return b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text('"""b"""\nfrom ..a import f\n')  # relative: planted.a
    # a type-only import back does not make a cycle
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from planted.d import D\n")
    (pkg / "d.py").write_text("from planted.c import TYPE_CHECKING\nD = 1\n")
    graph = import_graph(tmp_path, ("planted",))
    assert graph["planted.a"] == {"planted.sub.b": 5}
    assert graph["planted.sub.b"] == {"planted.a": 2}
    assert graph["planted.c"] == {} and graph["planted.d"] == {"planted.c": 1}
    assert find_cycles(graph) == ["planted.a:5 -> planted.sub.b:2 -> planted.a"]
    # a module importing itself is a cycle too
    (pkg / "d.py").write_text("import planted.d\n")
    assert find_cycles(import_graph(tmp_path, ("planted",))) == ["planted.a:5 -> planted.sub.b:2 -> planted.a",
                                                                  "planted.d:1 -> planted.d"]


def test_the_frontends_and_what_they_share():
    """``stvo.vo.dense`` and ``stvo.vo.sparse`` never import each other, and the shared modules of
    ``stvo.vo`` import neither, except ``factory`` (builds them) and ``config`` (composes their
    configs, ``stvo.vo.dense.config`` and ``stvo.vo.sparse.config``)."""
    graph = import_graph(REPO, ("stvo",))
    frontends = ("stvo.vo.dense", "stvo.vo.sparse")

    def frontend(m: str) -> str | None:
        return next((f for f in frontends if m == f or m.startswith(f + ".")), None)

    bad = []
    for m, targets in graph.items():
        if not m.startswith("stvo.vo"):
            continue
        own = frontend(m)
        for t, line in targets.items():
            other = frontend(t)
            if other is None or other == own:
                continue
            if own is None and (m == "stvo.vo.factory" or (m == "stvo.vo.config" and t == other + ".config")):
                continue
            bad.append(f"{m}:{line} imports {t}")
    assert graph["stvo.vo.factory"].keys() >= {"stvo.vo.dense.odometry", "stvo.vo.sparse.odometry"}
    assert not bad, "\n".join(bad)
