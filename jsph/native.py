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

Differentiation and batching keep working: each native op is a `jax.custom_jvp` whose tangent
rule is the JAX derivative of the pure-JAX function of `jsph.sph` (so forward and reverse mode
give exactly the pure-JAX derivatives, at the pure-JAX speed), and `vmap` runs the batch members
one after the other through the native loop (`vmap_method="sequential"`).

Choosing (`numerics.kernels`):
- ``"auto"`` (default): native if the default JAX backend is the CPU and the library builds,
  otherwise the pure-JAX loops, with one warning saying why;
- ``"native"``: native or a clear error (no compiler, build failure);
- ``"jax"``: the pure-JAX loops.

Building: ``$JSPH_CXX`` or ``$CXX`` or the first of g++/c++/clang++ on the PATH compiles the source
with jaxlib's FFI headers (``jax.ffi.include_dir()``) into ``$JSPH_CACHE_DIR`` (default
``~/.cache/jsph``), keyed by a hash of the source, the flags, the compiler and the jaxlib version
(not the CPU: the build is the same for every CPU), and written atomically (parallel processes
may build at the same time). About 40 s of CPU time on the 2-core AMD EPYC (the packed loops
are compiled once per ISA), once per machine and source.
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

import jax
import numpy as np

from .keys import KEYS

_HERE = pathlib.Path(__file__).parent
SOURCES = (_HERE / "native_pairs.cc", _HERE / "native_material.cc",   # one library
           _HERE / "native_reference.cc")
HEADERS = (_HERE / "native_common.h", _HERE / "native_simd.h", _HERE / "native_packed.h")
# No -march: the baseline target, with the packed loops' ISA variants chosen at run time.
FLAGS = ("-O3", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC")
SIMD_PATHS = ("portable", "avx2", "avx512")     # jsph::simd::Isa order (native_simd.h)
OPS = ("grad", "grad_viscosity", "force", "hourglass", "hourglass_energy", "viscosity", "jacobi",
       "material")
CHOICES = KEYS["numerics.kernels"].choices      # ("auto", "native", "jax")


class NativeUnavailable(ValueError):
    """The native loops cannot be used here (a configuration error: exit code 2 on the CLI)."""


def _compiler() -> str:
    for cand in (os.environ.get("JSPH_CXX"), os.environ.get("CXX"), "g++", "c++", "clang++"):
        if cand and (shutil.which(cand) or os.path.isfile(cand)):
            return cand
    raise NativeUnavailable("no C++ compiler found (set JSPH_CXX or CXX, or install g++)")


def _cache_dir() -> pathlib.Path:
    base = os.environ.get("JSPH_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "jsph")
    return pathlib.Path(base)


def build() -> pathlib.Path:
    """Path of the compiled library, compiling it if this source/flags/compiler/jaxlib has none
    yet."""
    cxx = _compiler()
    import jaxlib
    texts = [f.read_text() for f in (*SOURCES, *HEADERS)]
    key = hashlib.sha256("\n".join([*texts, cxx, " ".join(FLAGS),
                                    jaxlib.__version__]).encode()).hexdigest()[:16]
    out = _cache_dir() / f"libjsph_pairs-{key}.so"
    if out.exists():
        return out
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise NativeUnavailable(f"cache directory {out.parent} is not writable ({e}); "
                                f"set JSPH_CACHE_DIR") from None
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    cmd = [cxx, *FLAGS, "-I", jax.ffi.include_dir(), *map(str, SOURCES), "-o", str(tmp)]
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


@functools.lru_cache(maxsize=None)
def _library():
    """(ctypes library, '') or (None, the reason why it cannot be built or loaded); once per
    process."""
    try:
        return ctypes.cdll.LoadLibrary(str(build())), ""
    except NativeUnavailable as e:
        return None, str(e)
    except OSError as e:
        return None, f"loading the compiled library failed: {e}"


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
    for op in OPS:
        for sfx in ("F32", "F64"):
            fn = getattr(lib, f"Jsph{''.join(w.capitalize() for w in op.split('_'))}{sfx}")
            jax.ffi.register_ffi_target(f"jsph_{op}_{sfx.lower()}", jax.ffi.pycapsule(fn),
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


def wrap(op: str, pure, out_shapes, n_pure: int | None = None, **attrs):
    """The native op `jsph_<op>_<dtype>` as a function of arrays: its value comes from the C++
    loop, its derivatives from `jax.jvp(pure)` of the first `n_pure` arrays (all by default).
    Arrays past those are read by the native loop only: the reference geometry (X, V, L) from
    which the packed loops recompute the stored pair weights that `pure` reads; they are fixed
    data of the model, and their tangents are dropped, as the stored weights' are.
    `out_shapes(*arrays)` gives the result ShapeDtypeStructs; `attrs` are static numbers passed to
    the C++ side only (e.g. h; ints as int64, other numbers as float64)."""
    reason = _load()            # registers the targets (a model may say 'native' without resolve)
    if reason:
        raise NativeUnavailable(f"the model asks for the native loops, which are unavailable: "
                                f"{reason}")
    @jax.custom_jvp
    def f(*arrays):
        call = jax.ffi.ffi_call(f"jsph_{op}_{_suffix(arrays[0].dtype)}", out_shapes(*arrays),
                                vmap_method="sequential")
        return call(*arrays, **{k: (np.int64(v) if isinstance(v, (int, np.integer))
                                    else np.float64(v)) for k, v in attrs.items()})

    @f.defjvp
    def _jvp(primals, tangents):
        k = len(primals) if n_pure is None else n_pure
        return jax.jvp(pure, primals[:k], tangents[:k])
    return f


def kernel(model, op: str, pure, out_shapes, n_pure: int | None = None,
           native_attrs: dict | None = None, **attrs):
    """The loop `op` as the model's option 'kernels' (resolved at build time by `resolve`) says:
    `wrap(op, ...)` when it is 'native', else the pure-JAX function. `pure` takes the first
    `n_pure` arrays (all by default; the rest are the native side's own, see `wrap`) plus `attrs`
    as keywords; the native side gets `attrs` and `native_attrs` as FFI attributes."""
    bound = functools.partial(pure, **attrs)
    if model.option("kernels", "jax") == "native":
        return wrap(op, bound, out_shapes, n_pure, **attrs, **(native_attrs or {}))
    if n_pure is None:
        return bound
    return lambda *arrays: bound(*arrays[:n_pure])


def reference_data(X, volume, idx, h: float):
    """The float64 reference data of `model.reference_arrays` + `sph.pair_arrays` from the C++
    loop of `native_reference.cc` (host threads, numpy in and out), or None where the library is
    unavailable. X (n, d), volume (n,), idx (n, K) int32 with the sentinel n in empty slots.
    Returns a dict with gw (n, K, d), L (n, d, d), gw_sum (n, d), w_ref, dwdr_ref (n, K), and
    the slot-major j (K, n) int32, g, c (K, n, d), gsum (n, d), hg, dwdr (K, n). Raises
    model.SingularReference (a ValueError) naming the particle whose correction is singular."""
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
        from .model import SingularReference
        raise SingularReference(bad, int((idx[bad] < n).sum()))
    return out
