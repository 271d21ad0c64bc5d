"""The shape of the package (issue 28, "Show"): no import cycle between any two modules, and no
module a reader cannot hold in mind."""

from __future__ import annotations

from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "apmpc"

#: The largest module allowed, in lines.
MAX_LINES = 900


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(graph.modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.find_modules_directly_imported_by(w)))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_import_cycle_between_modules() -> None:
    """Every module-level and function-level import counts (imports under TYPE_CHECKING do
    not): no two modules of apmpc reach each other."""
    graph = grimp.build_graph("apmpc", exclude_type_checking_imports=True, cache_dir=None)
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph = grimp.ImportGraph()
    for name in ("p", "p.a", "p.b", "p.c"):
        graph.add_module(name)
    graph.add_import(importer="p.a", imported="p.b")
    graph.add_import(importer="p.b", imported="p.a")
    graph.add_import(importer="p.c", imported="p.a")
    assert _cycles(graph) == [["p.a", "p.b"]]


def test_no_module_is_over_900_lines() -> None:
    sizes = {str(p.relative_to(PACKAGE)): len(p.read_text(encoding="utf-8").splitlines())
             for p in PACKAGE.rglob("*.py")}
    assert {name: n for name, n in sizes.items() if n > MAX_LINES} == {}


#: The only bare ValueErrors left: none is about a caller's argument (those are InputError,
#: which the command line prints as one line); each is a malformed packet or an invariant
#: of apmpc's own wiring.
INTERNAL_VALUE_ERRORS = {
    "net/transport.py": "an answer for a plant whose key this process does not hold, and a "
                        "packet longer than the datagram limit (both caught and counted)",
    "thesis/base.py": "a target asked for a figure path with no plot directory",
    "loop/faults.py": "fault bits a decoded packet carries that no fault has (a malformed "
                      "packet, caught by the codec)",
    "loop/many_loops.py": "a loop wired to another medium than the one it runs on",
    "loop/plant_node.py": "a packet naming a local law the plant node does not have",
}


def _bare_value_errors() -> dict[str, int]:
    import ast
    found: dict[str, int] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            exc = node.exc if isinstance(node, ast.Raise) else None
            if isinstance(exc, ast.Call):
                exc = exc.func
            if isinstance(exc, ast.Name) and exc.id == "ValueError":
                rel = path.relative_to(PACKAGE).as_posix()
                found[rel] = found.get(rel, 0) + 1
    return found


def test_user_input_raises_input_error_not_a_bare_value_error() -> None:
    """Issue 28: "bare ValueError for user input becomes InputError".  A new ``raise
    ValueError`` fails here until it is an InputError or is listed with its reason."""
    found = _bare_value_errors()
    assert set(found) <= set(INTERNAL_VALUE_ERRORS), sorted(set(found) - set(INTERNAL_VALUE_ERRORS))
    assert sum(found.values()) <= 6, found


def test_a_bad_polytope_argument_is_one_located_input_error() -> None:
    from apmpc.errors import InputError
    from apmpc.sets.polytope import Polytope
    try:
        Polytope([[1.0, 0.0]], [1.0, 2.0])
    except InputError as exc:
        assert exc.one_line() == "argument: h: expected 1 entries (one per row of H), got 2"
    else:
        raise AssertionError("no InputError")
