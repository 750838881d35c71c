"""The native library: where it is, whether it may be loaded, and loading it.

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

Choosing (`numerics.kernels`):
- ``"auto"`` (default): native if the default JAX backend is the CPU and the library builds,
  otherwise the pure-JAX loops, with one warning saying why;
- ``"native"``: native or a clear error (no compiler, build failure);
- ``"jax"``: the pure-JAX loops.

`reference_data` is the library's host-side rebuild of the reference data (ctypes).
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import sys
import warnings

import jax
import numpy as np

from ..core.errors import SingularReference
from ..core.keys import KEYS
from .ops import OP_TABLE, SIMD_PATHS

# The record CMakeLists.txt writes at install time (absent from a source checkout), imported as a
# submodule rather than by `from . import`, which would make this module import the package face
# (jsph/native/__init__.py) that imports it: an import cycle.
try:
    from ._native_build import SOURCE_HASH as _RECORDED_HASH  # noqa: F401
    BUILD_INFO = sys.modules[f"{__package__}._native_build"]
except ImportError:
    BUILD_INFO = None

_HERE = pathlib.Path(__file__).parent
SOURCES = (_HERE / "native_pairs.cc", _HERE / "native_adjoint.cc",    # one library
           _HERE / "native_material.cc", _HERE / "native_reference.cc")
HEADERS = (_HERE / "native_batch.h", _HERE / "native_common.h", _HERE / "native_dual.h",
           _HERE / "native_simd.h", _HERE / "native_packed.h")
# No -march: the baseline target, with the packed loops' ISA variants chosen at run time.
FLAGS = ("-O3", "-fno-math-errno", "-std=c++17")         # CMakeLists.txt compiles with these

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
            "jsph was not installed with its native library (no jsph/native/_native_build.py: run "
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


def packed_applies(dtype, dim: int) -> bool:
    """Whether the native pair loops of arrays of `dtype` in `dim` dimensions run the packed
    rows in this process (float32, 3-D, simd_path() not "portable"): the loops that recompute
    the pair weights from the reference geometry (native_packed.h)."""
    return np.dtype(dtype) == np.float32 and dim == 3 and simd_path() != "portable"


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
