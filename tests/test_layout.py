"""The package's import graph, read from the source (`ast`, function-local imports included): no cycle
among modules, and no function-local import of the package's own modules outside the command-line
layer (vggt3_jax/cli/ may defer imports for a fast start and its Ctrl-C handling)."""

import ast
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "vggt3_jax")
PKG = "vggt3_jax"
DEFERRING = (f"{PKG}.cli",)  # packages whose modules may import first-party modules inside functions
ALLOWED_LOCAL = {}  # "module": "why" — function-local first-party imports outside DEFERRING (at most 5)


def modules() -> dict[str, str]:
    out = {}
    for folder, _, files in os.walk(ROOT):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                name = os.path.relpath(path, os.path.dirname(ROOT))[:-3].replace(os.sep, ".")
                out[name.removesuffix(".__init__")] = path
    return out


def _targets(module: str, is_package: bool, node, known) -> list[str]:
    """The first-party modules one import statement loads (`from p import m` of a module m -> p.m)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in known]
    base = module.split(".") if is_package else module.split(".")[:-1]
    if node.level:
        base = base[:len(base) - node.level + 1]
        source = ".".join(base + ([node.module] if node.module else []))
    else:
        source = node.module or ""
    found = [f"{source}.{a.name}" for a in node.names if f"{source}.{a.name}" in known]
    if source in known and len(found) < len(node.names):
        found.append(source)
    return found


def _packages(target: str, module: str, known) -> list[str]:
    """The packages importing `target` initialises first (their __init__ runs), less the importer's own
    (already initialising): `import a.b.c` from x runs a/__init__ and a/b/__init__, which may import back."""
    own = {".".join(module.split(".")[:i]) for i in range(1, module.count(".") + 2)}
    parts = target.split(".")
    return [p for p in (".".join(parts[:i]) for i in range(1, len(parts))) if p in known and p not in own]


def import_graph():
    """-> ({module: {imported modules}}, [(module, imported, line) of function-local imports])."""
    known = modules()
    graph, local = {m: set() for m in known}, []
    for module, path in known.items():
        with open(path) as f:
            tree = ast.parse(f.read(), path)
        in_function = {id(n) for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
                       for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _targets(module, path.endswith("__init__.py"), node, known):
                    graph[module] |= {target, *_packages(target, module, known)}
                    if id(node) in in_function:
                        local.append((module, target, node.lineno))
    return graph, local


def cycles(graph: dict) -> list[list[str]]:
    """Strongly connected components with more than one module, or a module importing itself."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):  # Tarjan's algorithm (recursion depth: the longest import chain, a few dozen)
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
            if len(comp) > 1 or v in graph[v]:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_package_has_no_import_cycle():
    graph, _ = import_graph()
    assert len(graph) > 50, "the walk found too few modules: is ROOT right?"
    assert cycles(graph) == []


def test_library_code_imports_its_own_modules_at_module_level():
    _, local = import_graph()
    outside = [(m, t, line) for m, t, line in local if not m.startswith(DEFERRING) and m not in ALLOWED_LOCAL]
    assert outside == [], "function-local first-party imports outside the command-line layer: " + repr(outside)
    assert len(ALLOWED_LOCAL) <= 5


def test_the_checks_see_a_cycle_and_a_local_import(tmp_path, monkeypatch):
    """The checks themselves: a package whose two modules import each other, one inside a function."""
    pkg = tmp_path / PKG
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from vggt3_jax import b\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n    return a\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", str(pkg))
    graph, local = import_graph()
    assert cycles(graph) == [[f"{PKG}.a", f"{PKG}.b"]]
    assert local == [(f"{PKG}.b", f"{PKG}.a", 2)]
