"""The architecture's rules, checked on the source (docs/architecture.md).

1. The trust boundary: every module of the independent checker (``certify.check``), and everything
   it imports, transitively, is the checker itself, the certificate format, the trusted kernels,
   ``systems``, the plumbing, or the two train modules that read weights. No search, no bounds.
   Checked twice: statically over every import statement (those inside functions included), and
   by importing each checker module in a fresh interpreter and listing ``sys.modules``.
2. The layers: the bounds import nothing of the search, the checker or the pipeline; the kernels
   and the certificate format import none of bounds, search or check.
3. No import cycles among the project's modules (imports inside functions included).
4. No private name (``_x``) imported from another module of the project.
"""

from __future__ import annotations

import ast
import json
import pathlib
import subprocess
import sys

import pytest

from tests.helpers import ROOT

PACKAGES = ("adaptcert", "systems", "train", "certify", "reports", "experiments")

#: what the checker may import (prefixes), its own modules included
CHECKER_MAY = ("certify.check", "certify.certificate", "certify.kernels", "systems", "adaptcert.plumbing",
               "train.nets", "train.checkpoint", "train.settings")
#: the certify package's own root (its __init__ imports nothing eagerly)
ROOTS = {"certify", "train", "adaptcert"}


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = p
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module an import of ``name`` loads (a name inside a module: that module)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(name: str) -> list[tuple[str, list[str], int]]:
    """(module imported, names imported from it, line) for every import statement of a module."""
    tree = ast.parse(MODULES[name].read_text())
    package = name if MODULES[name].name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            out.append((base, [a.name for a in node.names], node.lineno))
    return out


def _edges(name: str) -> set[str]:
    """The project modules a module imports (``from p import m`` of a submodule m counts as p.m)."""
    out = set()
    for mod, names, _ in _imports(name):
        for target in [f"{mod}.{n}" for n in names if f"{mod}.{n}" in MODULES] or [mod]:
            r = _resolve(target)
            if r is not None and r != name:
                out.add(r)
    return out


GRAPH = {m: _edges(m) for m in MODULES}


def _closure(start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        todo += GRAPH[m]
        # importing a.b.c runs a/__init__ and a.b/__init__ too
        parts = m.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts)) if ".".join(parts[:i]) in MODULES]
    return seen


def _allowed(m: str) -> bool:
    return m in ROOTS or any(m == p or m.startswith(p + ".") for p in CHECKER_MAY)


CHECKER = sorted(m for m in MODULES if m == "certify.check" or m.startswith("certify.check."))
#: (importing certify.check.__main__ runs the command)
IMPORTABLE = [m for m in CHECKER if not m.endswith("__main__")]


def test_there_is_a_checker_to_check():
    assert {"certify.check", "certify.check.verdict", "certify.check.loop", "certify.check.claims.level"} <= set(CHECKER)


@pytest.mark.parametrize("module", CHECKER)
def test_the_checker_imports_only_the_format_the_kernels_and_the_plant_statically(module):
    bad = sorted(m for m in _closure(module) if not _allowed(m))
    assert not bad, f"{module} imports, transitively, {bad}"


@pytest.mark.slow
def test_the_checker_loads_no_search_code_when_imported():
    """Each checker module imported in a fresh interpreter: the project modules then loaded."""
    code = ("import importlib, json, sys\n"
            f"for m in {IMPORTABLE!r}: importlib.import_module(m)\n"
            f"print(json.dumps(sorted(k for k in sys.modules if k.split('.')[0] in {list(PACKAGES)!r})))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    loaded = json.loads(out)
    assert "certify.check.verdict" in loaded
    bad = [m for m in loaded if not _allowed(m)]
    assert not bad, bad


def test_importing_certify_loads_nothing_of_its_groups():
    code = "import json, sys, certify\nprint(json.dumps(sorted(k for k in sys.modules if k.startswith('certify'))))\n"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert json.loads(out) == ["certify"]


def test_certify_names_load_on_first_use():
    import certify

    assert certify.Certificate is __import__("certify.certificate", fromlist=["Certificate"]).Certificate
    assert callable(certify.certify) and callable(certify.register_op)
    with pytest.raises(AttributeError):
        certify.no_such_name  # noqa: B018


@pytest.mark.parametrize("group, forbidden", [
    ("certify.bounds", ("certify.search", "certify.check", "certify.api", "certify.run", "certify.gate", "certify.sweep")),
    ("certify.kernels", ("certify.bounds", "certify.search", "certify.check", "certify.api")),
    ("certify.certificate", ("certify.bounds", "certify.search", "certify.check", "certify.kernels", "certify.api")),
    ("systems", ("certify", "train", "reports")),
])
def test_the_layers(group, forbidden):
    for m in (m for m in MODULES if m == group or m.startswith(group + ".")):
        bad = sorted(x for x in _closure(m) if any(x == f or x.startswith(f + ".") for f in forbidden))
        assert not bad, f"{m} imports {bad}"


def _cycles() -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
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

    sys.setrecursionlimit(10_000)
    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    assert not _cycles()


def test_no_private_names_across_modules():
    bad = []
    for m in MODULES:
        for mod, names, line in _imports(m):
            if _resolve(mod) is None or _resolve(mod) == m:
                continue
            bad += [f"{MODULES[m].relative_to(ROOT)}:{line} imports {n} from {mod}" for n in names
                    if n.startswith("_") and not n.startswith("__")]
    assert not bad, "\n".join(bad)


def test_the_graph_sees_real_edges():
    """The static reading finds the edges it should (the test above could pass on an empty graph)."""
    assert "certify.check.loop" in GRAPH["certify.check.verdict"]
    assert "certify.kernels.arith" in GRAPH["certify.check.loop"]
    assert "certify.bounds.graph" in GRAPH["certify.bounds.network"]
    assert "certify.search.roa" in _closure("certify.api")
