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
from jsph.core import errors
from jsph.physics import terms

PKG_DIR = pathlib.Path(jsph.__file__).parent

# Function-local imports of jsph modules that are allowed, with the reason. Empty: every jsph
# import is at module level. (Third-party imports inside functions, e.g. matplotlib in
# jsph.cli.plot or optax in jsph.runs.calibrate, are not edges of this graph and are not listed.)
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
                # the root package face (__init__) re-exports the modules; importing it is no
                # edge. A subpackage's face is a module like any other: a module of
                # jsph/native/ importing jsph.native, whose __init__ imports it, is a cycle.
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


def _edges_of(edges, prefix: str) -> set:
    """The modules imported by the module `prefix` or by any module of the package `prefix`."""
    return set().union(*(t for m, t in edges.items() if m == prefix or m.startswith(prefix + ".")))


def test_low_modules_stay_low(graph):
    """The bottom of the graph: the error bits and the host reference data import no physics term,
    the native package neither the model nor the SPH sums, the step imports no scene builder, the
    terms import neither the step nor the builder."""
    edges, _, _ = graph
    assert edges["jsph.core.errors"] == set()
    assert not edges["jsph.physics.reference"] & {"jsph.physics.model", "jsph.physics.sph", "jsph.step"}
    assert not _edges_of(edges, "jsph.native") & {"jsph.physics.model", "jsph.physics.sph"}
    assert not edges["jsph.step"] & {"jsph.scenes.build", "jsph.scenes.impact", "jsph.scenes.two_mass",
                                     "jsph.scenes.testscenes"}
    assert not edges["jsph.physics.terms"] & {"jsph.step", "jsph.scenes.build", "jsph.diagnostics",
                                              "jsph.io", "jsph.io.hdf5"}


# ---------------------------------------------------------------------------------------------
# The folder layers (docs/architecture.md): each top-level folder (or top-level module) of the
# package is one layer; a module imports modules of its own layer or of lower ones, never higher.
# ---------------------------------------------------------------------------------------------
LAYERS = (
    ("core",),                  # configuration, error bits, kernel, neighbours, particle sets
    ("native",),                # the op table and the C++ library (imports core only)
    ("physics",),               # Model and reference data, terms, material laws, contact/
    ("step", "diagnostics"),    # the pipeline and what it records
    ("scenes",),                # scene files, their loader, the builder registry, the builders
    ("runs",),                  # driver, sweep, gradients, calibrate, sharding
    ("io",),                    # run files (HDF5, XDMF)
    ("cli", "__main__"),        # the command line
)


def layer_of(module: str) -> int | None:
    """The layer index of a module `pkg.<top>[...]` (None for the package face itself)."""
    parts = module.split(".")
    if len(parts) == 1:
        return None
    for k, tops in enumerate(LAYERS):
        if parts[1] in tops:
            return k
    raise AssertionError(f"{module}: its folder/module {parts[1]!r} is in no layer of LAYERS")


def layer_violations(edges: dict) -> list[str]:
    return sorted(f"{m} imports {t}" for m, ts in edges.items() for t in ts
                  if layer_of(m) is not None and layer_of(t) is not None
                  and layer_of(t) > layer_of(m))


def test_layer_checker_finds_an_upward_import(tmp_path):
    pkg = tmp_path / "fakepkg"
    for d in ("core", "physics"):
        (pkg / d).mkdir(parents=True)
        (pkg / d / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "core" / "a.py").write_text("from ..physics import b\n")
    (pkg / "physics" / "b.py").write_text("from ..core import a\n")
    edges, _, _ = analyse(pkg)
    assert layer_violations(edges) == ["fakepkg.core.a imports fakepkg.physics",
                                       "fakepkg.core.a imports fakepkg.physics.b"]


def test_every_module_is_in_a_layer(graph):
    edges, _, _ = graph
    for m in edges:
        layer_of(m)                 # raises for a folder that is in no layer


def test_imports_point_down_the_layers(graph):
    """core -> native -> physics -> step/diagnostics -> scenes -> runs -> io -> cli: no module of a
    lower folder imports one of a higher folder."""
    edges, _, _ = graph
    assert layer_violations(edges) == []


def test_no_material_name_comparisons():
    """The material law is chosen through `terms.material_of`; no other module compares its name."""
    pat = re.compile(r"""[=!]=\s*["'](elastic|johnson_cook)["']""")
    bad = [f"{f.name}:{i}" for f in PKG_DIR.rglob("*.py") if f.name != "terms.py"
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
    bad = [f"{f.name}:{i}: {line.strip()}" for f in PKG_DIR.rglob("*.py")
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
