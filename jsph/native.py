"""Native CPU loops (option ``numerics.kernels``): the SPH pair sums of `jsph.sph`, the
contact solver sweeps of `jsph.contact` (`native_pairs.cc`) and the Johnson–Cook material-point
update of `jsph.plasticity` (`native_material.cc`) as XLA FFI custom calls written in C++,
compiled on first use into one library. The same library holds the host-side rebuild of the
reference-configuration data (`native_reference.cc`, a plain C function called through ctypes by
`reference_data`), used by the builder and by every reference update of a native model.

Why: on CPU, XLA compiles each slot of the pure-JAX pair loops into one elementwise kernel per
output component and recomputes the pair arithmetic in each; the native loops compute each pair
once and split the particles into blocks over XLA's intra-op thread pool (and, for float32 in
3-D on a CPU with AVX-512 or AVX2+FMA, read neighbour values from packed 64-byte rows instead of
one gather per value: `native_simd.h`, `native_packed.h`, `benchmarks/pair_loops.py`). The
material update is ~40 small XLA kernels over (n, 3, 3) arrays plus 24 fixed Newton iterations
on every particle; natively it is one pass per particle with a converged exit. Per-call figures
(2-core Xeon, 17,007 particles, float32, pure-JAX -> native) are in results/step_terms.json
(`benchmarks/throughput.py --terms`).

Which pair-loop variant runs (`simd_path()`): the library holds the packed loops twice, compiled
for AVX-512 (x86-64-v4) and for AVX2+FMA (x86-64-v3) in target regions of one translation unit,
and the rest for the compiler's baseline target (no `-march`), so one build serves every x86-64
CPU. At the first call the library takes the best variant the CPU and the OS support
(`__builtin_cpu_supports`): "avx512", else "avx2", else "portable" (also float64 and 2-D
everywhere, and every non-x86 CPU). ``$JSPH_SIMD`` = "portable" | "avx2" | "avx512" picks a
lower variant (benchmarks, tests); a value the CPU cannot run or an unknown one is refused with
a ValueError. Variants differ in the last bits of the recomputed pair weights (the reciprocal
square root estimate, `native_simd.h`), so a scene gives the same trajectory wherever it runs on
the same variant.

Differentiation and batching keep working: each native op is a `jax.custom_jvp`. The ops that
are linear in their differentiated inputs for the model's fixed reference data (F in x, the
internal force in P, the energy-form hourglass sums in (x, F)) take as tangent the native loop
applied to the tangents (`linear`), with the pure-JAX transpose for reverse mode; the others
(viscosity and the fused F + viscosity op, Ganzenmüller's hourglass force, the Johnson–Cook
update) take the JAX derivative of the pure-JAX function, at the pure-JAX speed, and the
contact solve its implicit derivative (`contact._jacobi_tangent`). Both give the pure-JAX derivatives to round-off
(tests/test_native.py). `vmap` runs the batch members one after the other through the native
loop (`vmap_method="sequential"`), tangent directions included.

Choosing (`numerics.kernels`):
- ``"auto"`` (default): native if the default JAX backend is the CPU and the library builds,
  otherwise the pure-JAX loops, with one warning saying why;
- ``"native"``: native or a clear error (no compiler, build failure);
- ``"jax"``: the pure-JAX loops.

Building: the library is compiled when jsph is installed (`pip install -e .`: scikit-build-core
runs CMakeLists.txt with the compiler CMake finds and jaxlib's FFI headers) into the package as
``libjsph_native.so``, beside ``_native_build.py``, which records the hash of the sources it was
compiled from, the compiler and the jaxlib version. A process loads that library only when its
hash equals the hash of the sources beside this module (`source_hash`), so a C++ edit without a
reinstall, or a stray file of the same name, is never run: the loops then fall back with the
reason ("reinstall jsph"). No compiler is needed at run time. ``$JSPH_NATIVE_BUILD`` =
"install" (default) | "runtime":
- "runtime" is the developer mode: ``$JSPH_CXX`` or ``$CXX`` or the first of g++/c++/clang++ on
  the PATH compiles the sources beside this module with the same flags into ``$JSPH_CACHE_DIR``
  (default ``~/.cache/jsph``), keyed by the source hash, the compiler and the jaxlib version, and
  written atomically (parallel processes may build at the same time); about 40 s of CPU time on
  the 2-core AMD EPYC, once per source. For editing the C++ without reinstalling, or for running
  a source checkout that was never installed.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.core import ShapedArray
from jax.custom_derivatives import SymbolicZero
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from .errors import SingularReference
from .keys import KEYS

try:    # the record CMakeLists.txt writes at install time; absent from a source checkout
    from . import _native_build as BUILD_INFO
except ImportError:
    BUILD_INFO = None

_HERE = pathlib.Path(__file__).parent
SOURCES = (_HERE / "native_pairs.cc", _HERE / "native_material.cc",   # one library
           _HERE / "native_reference.cc")
HEADERS = (_HERE / "native_common.h", _HERE / "native_simd.h", _HERE / "native_packed.h")
# No -march: the baseline target, with the packed loops' ISA variants chosen at run time.
FLAGS = ("-O3", "-fno-math-errno", "-std=c++17")         # CMakeLists.txt compiles with these
SIMD_PATHS = ("portable", "avx2", "avx512")     # jsph::simd::Isa order (native_simd.h)


class Op(NamedTuple):
    """One native op, declared once. `args`: the array arguments in call order, an ":i32" suffix
    for int32 arrays (the rest are the run's float type); the first `n_pure` (all where None)
    are the pure-JAX function's, the others the native loop's own (`wrap`). `attrs`: the FFI
    attributes as (name, C type), in the order of the handler's binding. `rets`: the outputs,
    same suffix rule. The C++ side binds `Jsph<Name>F32` / `F64` with exactly these, in this
    order; tests/test_native.py::test_op_table_matches_the_cpp_bindings reads the bindings and
    the implementation signatures from the source and compares, and `_native_call` checks every
    call against the table, so an order kept in sync by hand fails loudly, not silently."""
    name: str
    args: tuple
    n_pure: int | None
    attrs: tuple
    rets: tuple

    @property
    def symbol(self) -> str:
        return "Jsph" + "".join(w.capitalize() for w in self.name.split("_"))


_H = (("h", "double"),)
OP_TABLE = {op.name: op for op in (
    Op("grad", ("x", "j:i32", "g", "X", "vol", "L"), 3, _H, ("F",)),
    Op("grad_viscosity", ("x", "v", "m", "j:i32", "g", "dwdr", "X", "vol", "L"), 6, _H,
       ("F", "A", "B")),
    Op("force", ("P", "j:i32", "c", "gsum", "vol", "X", "L"), 5, _H, ("f",)),
    Op("hourglass", ("x", "F", "j:i32", "X", "hg", "vol"), 5, _H, ("f",)),
    Op("hourglass_energy", ("x", "F", "j:i32", "X", "hg", "vol"), 5, _H, ("s", "Pi")),
    Op("viscosity", ("x", "v", "m", "j:i32", "dwdr", "X"), 5, _H, ("A", "B")),
    Op("jacobi", ("vs", "a:i32", "b:i32", "nrm", "ulo", "uhi", "cap", "ws", "wt", "ok:i32", "ims",
                  "vref", "P0"), None,
       (("tol", "double"), ("iters", "int64_t"), ("accel", "int64_t")),
       ("vs_out", "P", "res", "it:i32")),
    Op("material", ("c", "Fo", "Fn", "sig", "Po", "p", "T_", "J0", "V"), None,
       (("eos_index", "int64_t"), ("softening", "int64_t"), ("iterations", "int64_t")),
       ("sig_out", "P_out", "p_out", "pdot_out", "T_out", "de_out", "dwp_out", "strain_out")),
)}
OPS = tuple(OP_TABLE)
# The equations of state in the order of the material loop's eos_index (native_material.cc:
# 0 linear, 1 Mie–Grüneisen), independent of the order of the key's choices.
NATIVE_EOS = ("linear", "mie-gruneisen")
CHOICES = KEYS["numerics.kernels"].choices      # ("auto", "native", "jax")


class NativeUnavailable(ValueError):
    """The native loops cannot be used here (a configuration error: exit code 2 on the CLI)."""


BUILD_MODES = ("install", "runtime")


def _build_mode() -> str:
    mode = os.environ.get("JSPH_NATIVE_BUILD") or "install"
    if mode not in BUILD_MODES:
        raise ValueError(f"JSPH_NATIVE_BUILD = {mode!r}: must be one of {', '.join(BUILD_MODES)} "
                         f"(or unset for the library built at install)")
    return mode


def source_hash() -> str:
    """SHA-256 over the per-file SHA-256 hex digests (one per line) of the native sources beside
    this module, in file-name order: the hash CMakeLists.txt compiles into the library."""
    files = sorted(p.name for p in (*SOURCES, *HEADERS))
    digests = "".join(hashlib.sha256((_HERE / f).read_bytes()).hexdigest() + "\n" for f in files)
    return hashlib.sha256(digests.encode()).hexdigest()


def _compiler() -> str:
    for cand in (os.environ.get("JSPH_CXX"), os.environ.get("CXX"), "g++", "c++", "clang++"):
        if cand and (shutil.which(cand) or os.path.isfile(cand)):
            return cand
    raise NativeUnavailable("no C++ compiler found (set JSPH_CXX or CXX, or install g++)")


def _cache_dir() -> pathlib.Path:
    base = os.environ.get("JSPH_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "jsph")
    return pathlib.Path(base)


def installed() -> pathlib.Path:
    """Path of the library built at install time, checked against the sources beside this
    module. Raises NativeUnavailable naming why it cannot be used."""
    info = BUILD_INFO
    if info is None:
        raise NativeUnavailable(
            "jsph was not installed with its native library (no jsph/_native_build.py: run "
            "`pip install -e .`, or set JSPH_NATIVE_BUILD=runtime to compile it at run time)")
    if info.LIBRARY is None:
        raise NativeUnavailable(info.REASON or "the install built no native library")
    if info.SOURCE_HASH != source_hash():
        raise NativeUnavailable(
            "the installed native library was built from other sources than those beside "
            f"{pathlib.Path(__file__).name} (edited since the install?): reinstall jsph "
            "(`pip install -e .`), or set JSPH_NATIVE_BUILD=runtime")
    path = pathlib.Path(info.__file__).parent / info.LIBRARY
    if not path.is_file():
        raise NativeUnavailable(f"the installed native library {path} is missing: reinstall jsph")
    return path


def build() -> pathlib.Path:
    """Developer mode (JSPH_NATIVE_BUILD=runtime): path of the library compiled at run time from
    the sources beside this module, compiling it if this source/compiler/jaxlib has none yet."""
    cxx = _compiler()
    import jaxlib
    src = source_hash()
    key = hashlib.sha256("\n".join([src, cxx, " ".join(FLAGS),
                                    jaxlib.__version__]).encode()).hexdigest()[:16]
    out = _cache_dir() / f"libjsph_native-{key}.so"
    if out.exists():
        return out
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise NativeUnavailable(f"cache directory {out.parent} is not writable ({e}); "
                                f"set JSPH_CACHE_DIR") from None
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    cmd = [cxx, *FLAGS, "-shared", "-fPIC", f'-DJSPH_SOURCE_HASH="{src}"',
           "-I", jax.ffi.include_dir(), *map(str, SOURCES), "-o", str(tmp)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise NativeUnavailable(f"compiler {cxx!r} could not run: {e}") from None
    if res.returncode != 0:
        tmp.unlink(missing_ok=True)
        tail = "\n".join(res.stderr.strip().splitlines()[-8:])
        raise NativeUnavailable(f"building {' + '.join(f.name for f in SOURCES)} failed ({' '.join(cmd)}):\n{tail}")
    os.replace(tmp, out)
    return out


def library_path() -> pathlib.Path:
    """The library this process loads: the installed one, or the run-time build in developer
    mode. Raises NativeUnavailable naming why there is none."""
    return build() if _build_mode() == "runtime" else installed()


@functools.lru_cache(maxsize=None)
def _library():
    """(ctypes library, '') or (None, the reason why it cannot be built or loaded); once per
    process. The library's own record of its sources must match those beside this module."""
    try:
        path = library_path()
        lib = ctypes.cdll.LoadLibrary(str(path))
    except NativeUnavailable as e:
        return None, str(e)
    except OSError as e:
        return None, f"loading the compiled library failed: {e}"
    lib.jsph_source_hash.restype = ctypes.c_char_p
    built_from = lib.jsph_source_hash().decode()
    if built_from != source_hash():
        return None, (f"{path} was compiled from other sources (hash {built_from[:12]}, the "
                      f"sources here {source_hash()[:12]}): reinstall jsph")
    return lib, ""


@functools.lru_cache(maxsize=None)
def _load() -> str:
    """Build, load and register the FFI targets once per process. Returns '' or the reason why
    the native loops are unavailable."""
    if jax.default_backend() != "cpu":
        return (f"the default JAX backend is {jax.default_backend()!r}, "
                "the native loops are CPU-only")
    lib, reason = _library()
    if lib is None:
        return reason
    simd_path()                 # a bad $JSPH_SIMD is refused before any loop runs
    for op in OP_TABLE.values():
        for sfx in ("F32", "F64"):
            jax.ffi.register_ffi_target(f"jsph_{op.name}_{sfx.lower()}",
                                        jax.ffi.pycapsule(getattr(lib, op.symbol + sfx)),
                                        platform="cpu")
    return ""


def _simd_request() -> str | None:
    """$JSPH_SIMD if set (not empty), checked against SIMD_PATHS."""
    want = os.environ.get("JSPH_SIMD") or None
    if want is not None and want not in SIMD_PATHS:
        raise ValueError(f"JSPH_SIMD = {want!r}: must be one of {', '.join(SIMD_PATHS)} "
                         f"(or unset for the best this CPU runs)")
    return want


def simd_supported() -> str:
    """The best pair-loop variant this CPU runs ("avx512", "avx2" or "portable"), whatever
    $JSPH_SIMD says. Raises NativeUnavailable where the library cannot be built or loaded."""
    lib, reason = _library()
    if lib is None:
        raise NativeUnavailable(reason)
    lib.jsph_simd_supported.restype = ctypes.c_int64
    return SIMD_PATHS[lib.jsph_simd_supported()]


def simd_path() -> str:
    """The pair-loop variant the native float32 3-D loops of this process run: "avx512" or
    "avx2" (packed neighbour rows) or "portable" (see the module docstring). Raises ValueError
    where $JSPH_SIMD names an unknown variant or one this CPU cannot run, NativeUnavailable where
    the library cannot be built or loaded."""
    want, best = _simd_request(), simd_supported()
    if want is not None and SIMD_PATHS.index(want) > SIMD_PATHS.index(best):
        raise ValueError(f"JSPH_SIMD = {want!r}: this CPU runs at most {best!r} "
                         f"(allowed: {', '.join(SIMD_PATHS[:SIMD_PATHS.index(best) + 1])})")
    lib, _ = _library()
    lib.jsph_simd_isa.restype = ctypes.c_int64
    return SIMD_PATHS[lib.jsph_simd_isa()]


def available() -> bool:
    return _load() == ""


def why_unavailable() -> str:
    return _load()


@functools.lru_cache(maxsize=None)
def _warn_once(reason: str):
    warnings.warn(f"jsph: using the pure-JAX pair loops (numerics.kernels = 'auto'): {reason}",
                  RuntimeWarning, stacklevel=3)


def resolve(choice: str) -> str:
    """'native' or 'jax' for the key value `choice` (see the module docstring)."""
    if choice not in CHOICES:
        raise ValueError(f"numerics.kernels = {choice!r}: must be one of {', '.join(CHOICES)}")
    if choice == "jax":
        return "jax"
    reason = _load()
    if not reason:
        return "native"
    if choice == "native":
        raise NativeUnavailable(f"numerics.kernels = 'native' but the native pair loops are "
                                f"unavailable: {reason}. Use numerics.kernels = 'jax' or 'auto'.")
    _warn_once(reason)
    return "jax"


def _suffix(dtype) -> str:
    dtype = np.dtype(dtype)
    if dtype == np.float32:
        return "f32"
    if dtype == np.float64:
        return "f64"
    raise TypeError(f"native pair loops support float32 and float64, not {dtype}")


def _ffi_attrs(attrs: dict) -> dict:
    return {k: (np.int64(v) if isinstance(v, (int, np.integer)) else np.float64(v))
            for k, v in attrs.items()}


def _native_call(op: str, out_shapes, attrs: dict):
    """arrays -> the FFI call jsph_<op>_<dtype> on them (no derivative rule of its own), checked
    against the op's entry in OP_TABLE: the array count and dtypes, the attribute names."""
    spec = OP_TABLE[op]
    if set(attrs) != {a for a, _ in spec.attrs}:
        raise TypeError(f"native op {op!r}: attributes {sorted(attrs)}, the table declares "
                        f"{[a for a, _ in spec.attrs]}")

    def call(*arrays):
        if len(arrays) != len(spec.args):
            raise TypeError(f"native op {op!r}: {len(arrays)} arrays, the table declares "
                            f"{len(spec.args)} ({', '.join(spec.args)})")
        for name, a in zip(spec.args, arrays):
            if name.endswith(":i32") != (jnp.asarray(a).dtype == jnp.int32):
                raise TypeError(f"native op {op!r}: argument {name.split(':')[0]!r} has dtype "
                                f"{jnp.asarray(a).dtype}")
        fn = jax.ffi.ffi_call(f"jsph_{op}_{_suffix(arrays[0].dtype)}", out_shapes(*arrays),
                              vmap_method="sequential")
        return fn(*arrays, **_ffi_attrs(attrs))
    return call


def is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def instantiate(t, p):
    """A tangent as an array: zeros (float0 for integer primals) where it is a symbolic zero."""
    if not is_zero(t):
        return t
    p = jnp.asarray(p)
    if jnp.issubdtype(p.dtype, jnp.inexact):
        return jnp.zeros(p.shape, p.dtype)
    return np.zeros(p.shape, jax.dtypes.float0)


# ---------------------------------------------------------------------------------------------
# Native tangents of the linear pair sums. F = sum_j (x_j - x_i) (x) L_i gw_ij is linear in x,
# the internal force in P, the energy-form hourglass sums in (x, F) together, for the fixed
# reference data of the model (neighbours, weights, X, V, L). For those ops the JVP is the native
# op applied to the tangent, and the transpose (reverse mode) is the pure-JAX transpose of the
# pure function (its vjp), the adjoint pair sum. A primitive carries that pair of
# rules (jvp: linear; transpose: pure; vmap: one native call per batch member, e.g. per tangent
# direction, each at the native speed), because an FFI call by itself has neither.
# ---------------------------------------------------------------------------------------------
class _LinearSpec:
    """The static description of one linear native op (a primitive parameter: hashed by id)."""
    __slots__ = ("call", "pure", "lin", "n_args", "n_pure", "out_shapes", "treedef")

    def __init__(self, call, pure, lin, n_args, n_pure, out_shapes):
        self.call, self.pure, self.lin, self.n_pure = call, pure, tuple(lin), n_pure
        self.n_args, self.out_shapes, self.treedef = n_args, out_shapes, None

    def merge(self, lin_args, res_args):
        """The full argument list from the linear arguments and the others (in order)."""
        lin_it, res_it = iter(lin_args), iter(res_args)
        return [next(lin_it) if i in self.lin else next(res_it) for i in range(self.n_args)]


_linear_p = Primitive("jsph_native_linear")
_linear_p.multiple_results = True


def _linear_apply(*args, spec):
    k = len(spec.lin)
    out = spec.call(*spec.merge(args[:k], args[k:]))
    return jax.tree_util.tree_leaves(out)


def _linear_abstract(*avals, spec):
    k = len(spec.lin)
    shapes = spec.out_shapes(*spec.merge(avals[:k], avals[k:]))
    return [ShapedArray(s.shape, s.dtype) for s in jax.tree_util.tree_leaves(shapes)]


def _linear_jvp(primals, tangents, *, spec):
    k = len(spec.lin)
    out = _linear_p.bind(*primals, spec=spec)
    lin_t = [ad.instantiate_zeros(t) for t in tangents[:k]]
    return out, _linear_p.bind(*lin_t, *primals[k:], spec=spec)


def _linear_transpose(cts, *args, spec):
    k = len(spec.lin)
    res = args[k:]
    assert all(ad.is_undefined_primal(a) for a in args[:k])
    assert not any(ad.is_undefined_primal(a) for a in res)
    lin_avals = [jax.ShapeDtypeStruct(a.aval.shape, a.aval.dtype) for a in args[:k]]
    out_avals = _linear_abstract(*[a.aval for a in args[:k]], *[jax.typeof(r) for r in res],
                                 spec=spec)
    cts = [jnp.zeros(a.shape, a.dtype) if type(c) is ad.Zero else c
           for c, a in zip(cts, out_avals)]

    def f(*lin):
        full = spec.merge(lin, res)
        return tuple(jax.tree_util.tree_leaves(spec.pure(*full[:spec.n_pure])))
    # The transpose of a linear map is its vjp at any point; vjp rather than linear_transpose
    # because the pure loops gather linear and fixed columns in one concatenated row (the
    # hourglass sums' [x, F, X]), which linear_transpose rejects as not structurally linear.
    _, pullback = jax.vjp(f, *[jnp.zeros(a.shape, a.dtype) for a in lin_avals])
    lin_cts = pullback(tuple(cts))
    return [*lin_cts, *([None] * len(res))]


def _linear_batch(args, dims, *, spec):
    """One native call per batch member (a leading axis moved to 0): each is a native-speed pass;
    sequential, as the primal FFI calls are batched (`vmap_method="sequential"`)."""
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    moved = [a if d is None else jnp.moveaxis(a, d, 0) for a, d in zip(args, dims)]
    mapped = [d is not None for d in dims]

    def one(sl):
        it = iter(sl)
        return _linear_p.bind(*[next(it) if m else a for a, m in zip(moved, mapped)], spec=spec)
    batched = [a for a, m in zip(moved, mapped) if m]
    if size <= 8:           # short: unrolled, no loop around the FFI calls
        outs = [one([a[i] for a in batched]) for i in range(size)]
        outs = [jnp.stack(o) for o in zip(*outs)]
    else:
        outs = jax.lax.map(one, batched)
    return outs, [0] * len(outs)


_linear_p.def_impl(_linear_apply)
_linear_p.def_abstract_eval(_linear_abstract)
mlir.register_lowering(_linear_p, mlir.lower_fun(_linear_apply, multiple_results=True))
ad.primitive_jvps[_linear_p] = _linear_jvp
ad.primitive_transposes[_linear_p] = _linear_transpose
batching.primitive_batchers[_linear_p] = _linear_batch


def linear(op: str, pure, out_shapes, lin, n_pure: int | None = None, **attrs):
    """The native op `jsph_<op>` as a function that is linear in the arguments at positions
    `lin` (the others fixed data): its value comes from the C++ loop, its JVP is the same loop
    on the tangents, its transpose the pure-JAX transpose of `pure` (the first `n_pure` arrays).
    Used as the tangent of `wrap`'s ops that are linear; callable on its own, e.g. for the
    linear part of a fused op."""
    call = _native_call(op, out_shapes, attrs)

    def f(*arrays):
        spec = _LinearSpec(call, pure, lin, len(arrays), n_pure or len(arrays), out_shapes)
        lin_args = [arrays[i] for i in spec.lin]
        res_args = [a for i, a in enumerate(arrays) if i not in spec.lin]
        flat = _linear_p.bind(*lin_args, *res_args, spec=spec)
        return jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(out_shapes(*arrays)), flat)
    return f


def wrap(op: str, pure, out_shapes, n_pure: int | None = None, linear_in=None, jvp=None,
         **attrs):
    """The native op `jsph_<op>_<dtype>` as a function of arrays: its value comes from the C++
    loop, its derivatives from `jax.jvp(pure)` of the first `n_pure` arrays (all by default).
    Arrays past those are read by the native loop only: the reference geometry (X, V, L) from
    which the packed loops recompute the stored pair weights that `pure` reads; they are fixed
    data of the model, and their tangents are dropped, as the stored weights' are.
    `out_shapes(*arrays)` gives the result ShapeDtypeStructs; `attrs` are static numbers passed to
    the C++ side only (e.g. h; ints as int64, other numbers as float64).

    Native tangents: `linear_in` (positions among the first n_pure) names the arguments in which
    the op is linear, jointly, for fixed values of the others. Where the others' tangents are
    zero (the model's reference data, constant in a run) the tangent is the native op on the
    tangents of those arguments (`linear`); otherwise it is `jax.jvp(pure)`. `jvp(primals,
    tangents, out)`, where given, is tried first: it gets the tangents with symbolic zeros
    (`jax.custom_derivatives.SymbolicZero`) and the native outputs, and returns the output
    tangents, or None for the pure rule."""
    reason = _load()            # registers the targets (a model may say 'native' without resolve)
    if reason:
        raise NativeUnavailable(f"the model asks for the native loops, which are unavailable: "
                                f"{reason}")
    call = _native_call(op, out_shapes, attrs)
    lin_fn = None if linear_in is None else linear(op, pure, out_shapes, linear_in, n_pure,
                                                   **attrs)

    @jax.custom_jvp
    def f(*arrays):
        return call(*arrays)

    def _jvp(primals, tangents):
        k = len(primals) if n_pure is None else n_pure
        if jvp is not None:
            out = call(*primals)
            got = jvp(primals, tangents, out)
            if got is not None:
                return out, got
        if lin_fn is not None and all(is_zero(t) for i, t in enumerate(tangents[:k])
                                      if i not in linear_in):
            if all(is_zero(tangents[i]) for i in linear_in):
                out = call(*primals)
                return out, jax.tree_util.tree_map(jnp.zeros_like, out)
            lin_t = [instantiate(tangents[i], primals[i]) if i in linear_in else p
                     for i, p in enumerate(primals)]
            return call(*primals), lin_fn(*lin_t)
        return jax.jvp(pure, primals[:k], tuple(instantiate(t, p) for t, p in
                                                zip(tangents[:k], primals[:k])))
    f.defjvp(_jvp, symbolic_zeros=True)
    return f


def kernel(model, op: str, pure, out_shapes, native_attrs: dict | None = None, linear_in=None,
           jvp=None, **attrs):
    """The loop `op` as the model's option 'kernels' (resolved at build time by `resolve`) says:
    `wrap(op, ...)` when it is 'native', else the pure-JAX function. `pure` takes the op's first
    `OP_TABLE[op].n_pure` arrays (all where None; the rest are the native side's own, see
    `wrap`) plus `attrs` as keywords; the native side gets `attrs` and `native_attrs` as FFI
    attributes. `linear_in` and `jvp` choose native tangents (see `wrap`)."""
    n_pure = OP_TABLE[op].n_pure
    bound = functools.partial(pure, **attrs)
    if model.option("kernels", "jax") == "native":
        return wrap(op, bound, out_shapes, n_pure, linear_in=linear_in, jvp=jvp, **attrs,
                    **(native_attrs or {}))
    if n_pure is None:
        return bound
    return lambda *arrays: bound(*arrays[:n_pure])


def reference_data(X, volume, idx, h: float):
    """The float64 reference data of `model.reference_arrays` + `sph.pair_arrays` from the C++
    loop of `native_reference.cc` (host threads, numpy in and out), or None where the library is
    unavailable. X (n, d), volume (n,), idx (n, K) int32 with the sentinel n in empty slots.
    Returns a dict with gw (n, K, d), L (n, d, d), gw_sum (n, d), w_ref, dwdr_ref (n, K), and
    the slot-major j (K, n) int32, g, c (K, n, d), gsum (n, d), hg, dwdr (K, n). Raises
    errors.SingularReference (a ValueError) naming the particle whose correction is singular."""
    lib, _ = _library()
    if lib is None:
        return None
    X = np.ascontiguousarray(X, np.float64)
    vol = np.ascontiguousarray(volume, np.float64)
    idx = np.ascontiguousarray(idx, np.int32)
    n, d = X.shape
    K = idx.shape[1]
    out = {"gw": (n, K, d), "L": (n, d, d), "gw_sum": (n, d), "w_ref": (n, K), "dwdr_ref": (n, K),
           "j": (K, n), "g": (K, n, d), "c": (K, n, d), "gsum": (n, d), "hg": (K, n),
           "dwdr": (K, n)}
    out = {k: np.empty(shape, np.int32 if k == "j" else np.float64) for k, shape in out.items()}
    fn = lib.jsph_reference
    fn.restype = ctypes.c_int64
    ptr = lambda a: a.ctypes.data_as(ctypes.c_void_p)
    bad = fn(ctypes.c_int64(n), ctypes.c_int64(K), ctypes.c_int64(d), ctypes.c_double(h),
             ptr(X), ptr(vol), ptr(idx), *(ptr(out[k]) for k in (
                 "gw", "L", "gw_sum", "w_ref", "dwdr_ref", "j", "g", "c", "gsum", "hg", "dwdr")),
             ctypes.c_int64(os.cpu_count() or 1))
    if bad >= 0:
        raise SingularReference(bad, int((idx[bad] < n).sum()))
    return out
