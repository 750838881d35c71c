"""Native CPU loops (option ``numerics.kernels``): the SPH pair sums of `jsph.physics.sph`, the
contact solver sweeps of `jsph.physics.contact` (`native_pairs.cc`) and the Johnson–Cook
material-point update of `jsph.physics.plasticity` (`native_material.cc`) as XLA FFI custom calls
written in C++, with the pair sums' transposes for reverse mode (`native_adjoint.cc`), compiled into one library when jsph is installed (CMakeLists.txt). The same
library holds the host-side rebuild of the reference-configuration data (`native_reference.cc`, a
plain C function called through ctypes by `reference_data`), used by the builder and by every
reference update of a native model.

Why: on CPU, XLA compiles each slot of the pure-JAX pair loops into one elementwise kernel per
output component and recomputes the pair arithmetic in each; the native loops compute each pair
once and split the particles into blocks over XLA's intra-op thread pool (and, for float32 in
3-D on a CPU with AVX-512 or AVX2+FMA, read neighbour values from packed 64-byte rows instead of
one gather per value: `native_simd.h`, `native_packed.h`, `benchmarks/pair_loops.py`). The
material update is ~40 small XLA kernels over (n, 3, 3) arrays plus 24 fixed Newton iterations
on every particle; natively it is one pass per particle with a converged exit. Per-call figures
(2-core Xeon, 17,007 particles, float32, pure-JAX -> native) are in results/step_terms.json
(`benchmarks/throughput.py --terms`).

The package: `ops` declares every native op once (the op table, checked against the C++
bindings by tests/test_native.py) and the C++ enum orders; `library` finds, hash-checks, loads
(or, in the developer mode, compiles) the one shared library and calls its host-side reference
rebuild; `ffi` turns each op into a JAX function with its derivative and batching rules
(`kernel`, `wrap`, `linear`). The C++ sources (native_*.cc, native_*.h) sit beside them;
CMakeLists.txt builds them at install time. The names below are the package's face
(`jsph.native.kernel`, `jsph.native.simd_path`, ...).
"""
from .ffi import instantiate, is_zero, kernel, linear, wrap  # noqa: F401
from .library import (BUILD_INFO, BUILD_MODES, CHOICES, FLAGS, HEADERS, SOURCES,  # noqa: F401
                      NativeUnavailable, available, build, installed, library_path,
                      packed_applies, reference_data, resolve, simd_path, simd_supported,
                      source_hash, why_unavailable)
from .ops import NATIVE_EOS, OP_TABLE, OPS, SIMD_PATHS, Op  # noqa: F401

__all__ = ["instantiate", "is_zero", "kernel", "linear", "wrap", "BUILD_INFO", "BUILD_MODES",
           "CHOICES", "FLAGS", "HEADERS", "SOURCES", "NativeUnavailable", "available", "build",
           "installed", "library_path", "packed_applies", "reference_data", "resolve", "simd_path", "simd_supported",
           "source_hash", "why_unavailable", "NATIVE_EOS", "OP_TABLE", "OPS", "SIMD_PATHS", "Op"]
