"""The import contract of the layered package, checked on the source (``ast``), not by importing it.

Layers, each importing only itself and those before it::

    base (_jax, errors, _version, _console) < model < control < sim < studies

``io`` (files) may import base, model, control and sim; model, control and sim never import io;
studies may import io. ``cli`` is the leaf: nothing but cli imports it; ``sosmc/__main__.py`` (``python -m
sosmc``) belongs to it. The package root
(``sosmc/__init__.py``, the public facade) imports the layers, so no layer imports the root
(``from .. import __version__`` is ``from .._version import __version__``).

Every import counts: module level, inside functions, under ``if TYPE_CHECKING``; relative imports
are resolved to module names. Besides the layer rules there must be no cycle between the top-level
subpackages, and no cycle among the imports a module runs when it is imported (module level, not
inside functions): that is the "half-built module" failure.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = "sosmc"

BASE = {"_jax", "errors", "_version", "_console"}
LAYERS = ("base", "model", "control", "sim", "studies")
ALLOWED = {
    "base": {"base"},
    "model": {"base", "model"},
    "control": {"base", "model", "control"},
    "sim": {"base", "model", "control", "sim"},
    "io": {"base", "model", "control", "sim", "io"},
    "studies": {"base", "model", "control", "sim", "io", "studies"},
    "root": {"base", "model", "control", "sim", "io", "studies", "root"},
    "cli": {"base", "model", "control", "sim", "io", "studies", "root", "cli"},
}

# Violations in files that are being rewritten by someone else right now; they still fail the test
# (the rules are not relaxed), the failure only says that they are known and who fixes them.
KNOWN = {
    ("src/sosmc/studies/reproduce.py", "sosmc"):
        "known: import __version__ from sosmc._version, not the package root; fixed in the reproduce rewrite",
}


def _modules() -> dict[str, Path]:
    mods = {}
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def group(module: str) -> str:
    """The layer of a module: its top-level subpackage, ``base`` or ``root``."""
    parts = module.split(".")
    if len(parts) == 1:
        return "root"
    if parts[1] == "__main__":  # python -m sosmc runs the command: the leaf layer, never imported
        return "cli"
    return "base" if parts[1] in BASE else parts[1]


class _Imports(ast.NodeVisitor):
    """(line, target module, executed at import time) of every import of the package in one module."""

    def __init__(self, module: str, is_package: bool, modules=None):
        self.module, self.is_package = module, is_package
        self.modules = MODULES if modules is None else modules
        self.found: list[tuple[int, str, bool]] = []
        self._depth = 0  # > 0 inside a function, `if TYPE_CHECKING:` or `if __name__ == "__main__":`

    def _deferred(self, node):
        self._depth += 1
        self.generic_visit(node)
        self._depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _deferred

    def visit_If(self, node):
        test = node.test
        name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else None
        main_guard = (isinstance(test, ast.Compare) and isinstance(test.left, ast.Name)
                      and test.left.id == "__name__" and len(test.comparators) == 1
                      and isinstance(test.comparators[0], ast.Constant) and test.comparators[0].value == "__main__")
        if name == "TYPE_CHECKING" or main_guard:  # not run when the module is imported
            self._depth += 1
            for child in node.body:
                self.visit(child)
            self._depth -= 1
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    def _add(self, line, target):
        if target == PACKAGE or target.startswith(PACKAGE + "."):
            self.found.append((line, target, self._depth == 0))

    def visit_Import(self, node):
        for alias in node.names:
            self._add(node.lineno, alias.name)

    def visit_ImportFrom(self, node):
        if node.level:
            base = self.module.split(".")
            if not self.is_package:
                base = base[:-1]
            if node.level > 1:
                base = base[: len(base) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module
        for alias in node.names:
            sub = f"{target}.{alias.name}"
            self._add(node.lineno, sub if sub in self.modules else target)


def imports() -> list[tuple[str, int, str, str, bool]]:
    """(importing module, line, imported module, file relative to the repository, at import time)."""
    rows = []
    for mod, path in MODULES.items():
        visitor = _Imports(mod, path.name == "__init__.py")
        visitor.visit(ast.parse(path.read_text(), str(path)))
        rel = path.relative_to(ROOT).as_posix()
        rows += [(mod, line, target, rel, eager) for line, target, eager in dict.fromkeys(visitor.found)]
    return rows


def _where(rel, line, mod, target, why):
    note = KNOWN.get((rel, target))
    return f"{rel}:{line}: {mod} imports {target} ({why})" + (f"  [{note}]" if note else "")


def _strongly_connected(graph: dict[str, set[str]]) -> list[set[str]]:
    """Tarjan's algorithm; the components with more than one node (or a self-loop) are the cycles."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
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
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_module_is_in_a_layer():
    unknown = sorted({group(m) for m in MODULES} - set(ALLOWED))
    assert not unknown, f"top-level module(s) {unknown} belong to no layer; add them to ALLOWED in this test"


def _resolve(module: str, source: str, is_package: bool = False):
    modules = {"sosmc", "sosmc._jax", "sosmc.errors", "sosmc.io.files", "sosmc.studies.optimal", "sosmc.cli",
               "sosmc.cli.app", "sosmc.cli.run", "sosmc.studies.montecarlo", "sosmc.studies.montecarlo.spec"}
    visitor = _Imports(module, is_package, modules)
    visitor.visit(ast.parse(source))
    return [(target, eager) for _, target, eager in visitor.found]


def test_the_resolver_sees_relative_and_function_level_imports():
    source = (
        "from ... import _jax\n"
        "from ...errors import ConfigError\n"
        "from ..optimal import rollout\n"
        "from . import spec\n"
        "import sosmc.io.files\n"
        "import numpy\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from ...cli.app import app\n"
        "def f():\n"
        "    from ...io.files import atomic_write\n"
        "if __name__ == '__main__':\n"
        "    from ...cli import main\n"
    )
    assert _resolve("sosmc.studies.montecarlo.study", source) == [
        ("sosmc._jax", True), ("sosmc.errors", True), ("sosmc.studies.optimal", True),
        ("sosmc.studies.montecarlo.spec", True), ("sosmc.io.files", True), ("sosmc.cli.app", False),
        ("sosmc.io.files", False), ("sosmc.cli", False)]
    # in a package's __init__, "." is the package itself
    assert _resolve("sosmc.cli", "from .app import app\nfrom . import run\n", is_package=True) == [
        ("sosmc.cli.app", True), ("sosmc.cli.run", True)]
    rows = imports()
    assert len(rows) > 100
    assert all(t in MODULES for _, _, t, _, _ in rows), "every import resolves to a module of the package"


def test_imports_respect_the_layers():
    bad = []
    for mod, line, target, rel, _ in imports():
        src, dst = group(mod), group(target)
        if dst == "cli" and src != "cli":
            bad.append(_where(rel, line, mod, target, "nothing imports cli, the leaf"))
        elif dst not in ALLOWED[src]:
            why = {"io": f"{src} never imports io (files)", "root": "no layer imports the package root facade"}.get(
                dst, f"{src} may import only {', '.join(sorted(ALLOWED[src]))}")
            bad.append(_where(rel, line, mod, target, why))
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def _cycle_report(edges: dict[tuple[str, str], list[str]], what: str) -> list[str]:
    """Each strongly connected component of the import graph ``edges``, with the imports that close it."""
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    bad = []
    for comp in _strongly_connected(graph):
        bad.append(f"{what} {', '.join(sorted(comp))}:")
        bad += [f"  {w}" for (a, b), ws in sorted(edges.items()) if a in comp and b in comp for w in ws]
    return bad


def test_no_cycle_between_top_level_subpackages():
    edges: dict[tuple[str, str], list[str]] = {}
    for mod, line, target, rel, _ in imports():
        a, b = group(mod), group(target)
        if a != b:
            edges.setdefault((a, b), []).append(_where(rel, line, mod, target, f"{a} -> {b}"))
    bad = _cycle_report(edges, "cycle between")
    assert not bad, "\n".join(bad)


def test_no_import_time_cycle_between_modules():
    edges: dict[tuple[str, str], list[str]] = {}
    for mod, line, target, rel, eager in imports():
        if eager and mod != target:
            edges.setdefault((mod, target), []).append(_where(rel, line, mod, target, "at import time"))
    bad = _cycle_report(edges, "modules importing each other at import time:")
    assert not bad, "\n".join(bad)
