"""Interleaved A/B timing of the native pair loops: the portable C++ loops (one gather per
neighbour value, the stored pair weights read) against the packed-row loops of
`jsph/native/native_packed.h` in each variant this CPU runs, AVX2 and AVX-512 (the pair weights
recomputed from X, V and L; F and the viscosity also in one fused pass, term `grad_viscosity`,
against the two portable loops back to back), on the state of the paper's sphere during the
500 m/s Johnson-Cook impact (the state of `throughput.py --terms`: 60 steps in).

    python benchmarks/pair_loops.py [--reps 150] [--threads 2] [--out pair_loops.json]
                                    [--extra-flags=-march=native]

The library is built for the baseline target (`native.FLAGS`, no -march), so its portable loops
are what a CPU without a packed variant runs; `--extra-flags=-march=native` compiles the harness
for this CPU instead, so that the portable loops are those of a -march=native build (the packed
variants are the same code either way: their target regions set their own ISA).

It writes the state's arrays to a temporary directory, compiles `benchmarks/pair_loops.cc` (which
includes `jsph/native/native_pairs.cc` itself, so both variants are the library's own code) with
the library's flags, and runs it: each repetition calls every variant once in turn, so the
machine's hour-to-hour drift (tens of percent here) hits all variants alike. The JSON has the
median, the minimum and the 90th percentile per variant, the median ratio portable / packed per
term, and each packed result's largest difference from the portable one relative to its largest
entry.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import _common  # noqa: E402

import jsph  # noqa: E402
from jsph import native  # noqa: E402
from jsph.physics import sph
from jsph.step import make_step, masses  # noqa: E402

HERE = pathlib.Path(__file__).parent


def impact_state(spacing, warm):
    """Arrays of the pair loops on the 500 m/s impact state after `warm` steps (float32)."""
    flat = jsph.load_scene("sphere", ["impact.velocity=500.0",
                                      f"discretization.spacing={spacing!r}"])
    sim = jsph.build(flat)
    model, params = sim.model, sim.params
    many = jax.jit(lambda m, p, s, k: jax.lax.fori_loop(0, k, lambda i, s: make_step(m)(p, s), s))
    state = many(model, params, sim.init(params), jnp.int32(warm))
    v_half = state.v + 0.5 * params["run.dt"] * state.a
    pr = model.pairs
    arrays = {"x": state.x, "v": v_half, "m": masses(model, params),
              "F": sph.deformation_gradient(model, state.x), "P": state.terms["sph"]["P"],
              "X": model.X, "j": pr["j"], "g": pr["g"], "c": pr["c"], "gsum": pr["gsum"],
              "hg": pr["hg"], "dwdr": pr["dwdr"], "vol": model.volume, "L": model.L,
              "h": np.array([model.h])}
    out = {k: np.ascontiguousarray(np.asarray(a, np.int32 if k == "j" else np.float32))
           for k, a in arrays.items()}
    out["shape"] = np.array(out["j"].shape[::-1], np.int64)       # (n, K)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spacing", type=float, default=2.5e-6)
    ap.add_argument("--warm", type=int, default=60)
    ap.add_argument("--reps", type=int, default=150)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="pair_loops.json")
    ap.add_argument("--extra-flags", default="", help="more compiler flags for the harness")
    a = ap.parse_args(argv)
    arrays = impact_state(a.spacing, a.warm)
    cxx = native.library._compiler()
    with tempfile.TemporaryDirectory() as tmp:
        for k, v in arrays.items():
            v.tofile(os.path.join(tmp, f"{k}.bin"))
        exe = os.path.join(tmp, "pair_loops")
        flags = [*native.FLAGS, *a.extra_flags.split()]
        cmd = [cxx, *flags, "-pthread", "-I", jax.ffi.include_dir(), str(HERE / "pair_loops.cc"),
               "-o", exe]
        built = subprocess.run(cmd, capture_output=True, text=True)
        if built.returncode != 0:
            raise SystemExit(f"pair_loops: compiling the harness failed ({' '.join(cmd)}):\n"
                             f"{built.stderr[-2000:]}")
        load0 = os.getloadavg()
        res = subprocess.run([exe, tmp, str(a.reps), str(a.threads)], check=True,
                             capture_output=True, text=True)
    r = json.loads(res.stdout)
    med = {(v["term"], v["impl"]): v["median_ms"] for v in r["variants"]}
    r["speedup_median"] = {f"{t} {impl}": med[(t, "portable")] / med[(t, impl)]
                           for t, impl in med if impl != "portable"}
    if a.threads == 1:      # the calling thread's CPU time is then the call's whole work
        cpu = {(v["term"], v["impl"]): v["median_thread_cpu_ms"] for v in r["variants"]}
        r["speedup_median_thread_cpu"] = {f"{t} {impl}": cpu[(t, "portable")] / cpu[(t, impl)]
                                          for t, impl in cpu if impl != "portable"}
    for v in r["variants"]:
        print(f"{v['term']:22s} {v['impl']:9s} median {v['median_ms']:.3f} ms  "
              f"(min {v['min_ms']:.3f}, p90 {v['p90_ms']:.3f}; thread CPU median "
              f"{v['median_thread_cpu_ms']:.3f})  "
              f"diff {v['max_rel_diff_vs_portable']:.2g}")
    print("speed-up (median):", {k: round(s, 2) for k, s in r["speedup_median"].items()})
    if "speedup_median_thread_cpu" in r:
        print("speed-up (median thread CPU time):",
              {k: round(s, 2) for k, s in r["speedup_median_thread_cpu"].items()})
    payload = {"case": f"sphere JC+contact+adhesion 500 m/s, float32, spacing {a.spacing:g} m, "
                       f"state after {a.warm} steps", "compiler": cxx,
               "flags": list(native.FLAGS) + a.extra_flags.split(),
               "library_simd_path": native.simd_path(), **r,
               "load_average_before": load0, "load_average_after": os.getloadavg(),
               "unit": "wall ms per call, all variants interleaved within each repetition; "
                       "thread CPU ms: CPU time of the calling thread (the whole call with "
                       "--threads 1, insensitive to waiting for a core on a loaded machine)"}
    print(f"wrote {_common.write(a.out, payload)}")


if __name__ == "__main__":
    main()
