"""The package's import graph: no cycles, no function-local imports of jsph modules (the usual way
to dodge a cycle), no dynamic imports of them; and the named error bits and the registries.

The graph is read from the source with `ast` (module-level and function-level imports alike), so
an import that only runs inside a function still counts as an edge."""
from __future__ import annotations

import ast
import pathlib
import re

import pytest

import jsph
from jsph import errors, terms

PKG_DIR = pathlib.Path(jsph.__file__).parent

# Function-local imports of jsph modules that are allowed, with the reason. Empty: every jsph
# import is at module level. (Third-party imports inside functions, e.g. matplotlib in jsph.plot
# or optax in jsph.calibrate, are not edges of this graph and are not listed.)
LOCAL_IMPORT_ALLOWED: dict[tuple[str, str], str] = {}


def _modules(root: pathlib.Path) -> dict[str, pathlib.Path]:
    pkg = root.name
    mods = {}
    for f in root.rglob("*.py"):
        parts = list(f.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = f
    assert pkg in mods
    return mods


def _targets(mods, cur: str, node) -> list[str]:
    """The package modules an import node refers to (`from . import a` names module a)."""
    out = []
    if isinstance(node, ast.Import):
        out = [a.name for a in node.names]
    else:
        if node.level:
            base = cur.split(".")
            if mods[cur].name != "__init__.py":
                base = base[:-1]
            base = base[:len(base) - (node.level - 1)]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        out = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
    return [m for m in out if m in mods and m != cur]


def _local_nodes(tree):
    """Import nodes inside a function (or a lambda) body, at any depth."""
    found = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                      ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)) and in_function:
                found.append(child)
            visit(child, inner)
    visit(tree, False)
    return found


def analyse(root: pathlib.Path):
    """(edges {module: set of modules}, local imports [(module, target, line)], dynamic imports
    [(module, line)]) of the package at `root`."""
    mods = _modules(root)
    pkg = root.name
    edges = {m: set() for m in mods}
    local, dynamic = [], []
    for m, f in mods.items():
        tree = ast.parse(f.read_text(), filename=str(f))
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                # the package face (__init__) re-exports the modules; importing it is no edge
                edges[m].update(t for t in _targets(mods, m, node) if t != pkg)
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                  and node.func.attr in ("import_module", "find_spec")):
                dynamic.append((m, node.lineno))
        for node in _local_nodes(tree):
            for t in _targets(mods, m, node):
                local.append((m, t, node.lineno))
    return edges, local, dynamic


def cycles(edges: dict) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), or a self loop."""
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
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
            if len(comp) > 1 or v in edges[v]:
                comps.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            strong(v)
    return comps


# ---------------------------------------------------------------------------------------------
# The checker catches what it must (a synthetic package with a cycle kept alive by a local import)
# ---------------------------------------------------------------------------------------------
def test_checker_finds_a_cycle_and_a_local_import(tmp_path):
    pkg = tmp_path / "fakepkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .a import f\n")
    (pkg / "a.py").write_text("from . import b\n\ndef f():\n    return b.g()\n")
    (pkg / "b.py").write_text("def g():\n    from .a import f\n    return f\n")
    (pkg / "c.py").write_text("import importlib\n\ndef h():\n"
                              "    return importlib.import_module('fakepkg.a')\n")
    edges, local, dynamic = analyse(pkg)
    assert cycles(edges) == [["fakepkg.a", "fakepkg.b"]]
    assert [(m, t) for m, t, _ in local] == [("fakepkg.b", "fakepkg.a")]
    assert [m for m, _ in dynamic] == ["fakepkg.c"]


# ---------------------------------------------------------------------------------------------
# jsph itself
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def graph():
    return analyse(PKG_DIR)


def test_no_import_cycles(graph):
    edges, _, _ = graph
    assert sum(map(len, edges.values())) > 50        # the walk did read the package
    assert cycles(edges) == []


def test_no_function_local_jsph_imports(graph):
    _, local, _ = graph
    bad = [f"{m}:{line} imports {t}" for m, t, line in local
           if (m, t) not in LOCAL_IMPORT_ALLOWED]
    assert bad == [], "import these at module level (or move the helper down): " + "; ".join(bad)


def test_no_dynamic_imports(graph):
    _, _, dynamic = graph
    assert dynamic == []


def test_low_modules_stay_low(graph):
    """The bottom of the graph: the error bits and the host reference data import no physics term,
    the step imports no scene builder, the terms import neither the step nor the builder."""
    edges, _, _ = graph
    assert edges["jsph.errors"] == set()
    assert not edges["jsph.reference"] & {"jsph.model", "jsph.sph", "jsph.step"}
    assert not edges["jsph.native"] & {"jsph.model", "jsph.sph"}
    assert not edges["jsph.step"] & {"jsph.build", "jsph.pointmass", "jsph.testscenes"}
    assert not edges["jsph.terms"] & {"jsph.step", "jsph.build", "jsph.diagnostics", "jsph.io"}


def test_no_material_name_comparisons():
    """The material law is chosen through `terms.material_of`; no other module compares its name."""
    pat = re.compile(r"""[=!]=\s*["'](elastic|johnson_cook)["']""")
    bad = [f"{f.name}:{i}" for f in PKG_DIR.glob("*.py") if f.name != "terms.py"
           for i, line in enumerate(f.read_text().splitlines(), 1) if pat.search(line)]
    assert bad == []


# ---------------------------------------------------------------------------------------------
# Named error bits and the registries
# ---------------------------------------------------------------------------------------------
def test_error_bits_are_named_and_distinct():
    bits = [int(b) for b in errors.ErrorBit]
    assert all(b > 0 and b & (b - 1) == 0 for b in bits)          # one bit each
    assert len(set(bits)) == len(bits)
    assert set(errors.ERROR_NAMES) == set(errors.ErrorBit)
    for b in errors.ErrorBit:
        assert getattr(errors, f"ERR_{b.name}") is b
    assert errors.CAPACITY_BITS == errors.ERR_CONTACT_OVERFLOW | errors.ERR_LINK_OVERFLOW


def test_host_code_tests_error_bits_by_name():
    """`code & 1`, `4 | 8` and the like: a raw number next to a bit operation on an error code."""
    pat = re.compile(r"(error\)?|code)\s*&\s*\(?\s*\d|\b\d+\s*\|\s*\d+\b")
    bad = [f"{f.name}:{i}: {line.strip()}" for f in PKG_DIR.glob("*.py")
           for i, line in enumerate(f.read_text().splitlines(), 1) if pat.search(line)]
    assert bad == []


def test_material_registry():
    assert set(terms.MATERIALS) == {"elastic", "johnson_cook"}

    class M:
        def __init__(self, material):
            self.opts = {} if material is None else {"material": material}

        def option(self, key, default=None):
            return self.opts.get(key, default)

        def has(self, term):
            return False
    assert terms.material_of(M(None)) is terms.ELASTIC
    assert terms.material_of(M("johnson_cook")) is terms.JOHNSON_COOK
    with pytest.raises(ValueError, match="material = 'rubber'"):
        terms.material_of(M("rubber"))
    assert terms.active(M(None)) == ()
    assert terms.hooks(M("johnson_cook"), "summarize") == [terms.JOHNSON_COOK.summarize]
