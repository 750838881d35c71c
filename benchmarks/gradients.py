"""Cost of gradients against a forward run: forward mode with one direction (jvp) and with three
directions in one batched pass (vmap of jvp), and a reverse-mode gradient (checkpointed on
the levels `gradients.checkpoint_levels` picks, or --levels), of the rebound velocity; each
with the native tangents of the linear pair sums (the library's rule, jsph.native) and,
interleaved on the same machine, with every tangent taken from the pure-JAX functions (the
rule before native tangents). Every program is compiled first, then all are called in rounds,
one call each per round (`timed_interleaved`), so that they are compared under the same load
and each ratio is also taken within a round (`ratios_per_round`). Also the
compiled temporary memory of reverse mode against the step count, on one (a plain scan), two
and three checkpoint levels, each with `gradients.estimated_memory`.

    python benchmarks/gradients.py [--scene sphere] [--quick] [--steps 200]
    python benchmarks/gradients.py --plastic --steps 200 --repeats 1 --no-memory --programs jvp_1 \
        --out gradients_plastic.json
    python benchmarks/gradients.py --plastic --steps 0 --repeats 0 --no-memory --programs reverse \
        --rules native_tangents --out gradients_plastic_reverse.json

--steps 0 runs the scene's whole run (0.35 us, 2,278 steps at the paper's resolution); --repeats 0
times each program's first call alone (buffer allocation included), for programs too long to
repeat.

The sphere is elastic (material.plastic = false) unless --plastic: then it is the scene's
Johnson–Cook sphere with contact and adhesion, as Table 3 runs it (the paper's resolution
without --quick, 17,007 particles). Writes benchmarks/results/gradients.json (or --out NAME.json).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def compiled(fn, *args):
    """(the compiled program, {compile_seconds, temp_bytes})."""
    import jax
    lowered = jax.jit(fn).lower(*args)
    t = time.perf_counter()
    comp = lowered.compile()
    compile_s = time.perf_counter() - t
    mem = comp.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None
    return comp, {"compile_seconds": compile_s, "temp_bytes": temp}


def timed_interleaved(programs: dict, repeats: int) -> dict:
    """{name: {seconds (the median of the rounds), all_seconds}} of compiled programs {name: (comp, args)},
    timed interleaved: each program's first call (buffers allocated; with repeats 0 it is the
    time), then `repeats` rounds that call every program once, so that a change in the shared
    machine's speed during the run (up to 2x within minutes here) falls on all of them alike and
    the ratios are taken within a round."""
    import jax
    out = {name: {"all_seconds": []} for name in programs}
    for name, (comp, args) in programs.items():
        t = time.perf_counter()
        jax.block_until_ready(comp(*args))
        if not repeats:
            out[name]["all_seconds"].append(time.perf_counter() - t)
    for _ in range(repeats):
        for name, (comp, args) in programs.items():
            t = time.perf_counter()
            jax.block_until_ready(comp(*args))
            out[name]["all_seconds"].append(time.perf_counter() - t)
    for o in out.values():
        o["seconds"] = statistics.median(o["all_seconds"])
    return out


@contextlib.contextmanager
def pure_tangents(on: bool):
    """With on: every native pair op takes its tangent from the pure-JAX function (no native
    tangents), by dropping wrap's native tangent parts (linear_in, parts, jvp) while
    the programs are traced; the contact solve keeps its implicit derivative (its `jvp`), which
    defines the derivative. The patch is on jsph.native.ffi.wrap, the name `native.kernel`
    calls."""
    from jsph.native import ffi
    orig = ffi.wrap

    def pure_wrap(op, *a, linear_in=None, jvp=None, parts=(), **k):
        return orig(op, *a, jvp=jvp if op == "jacobi" else None, **k)
    if on:
        ffi.wrap = pure_wrap
    try:
        yield
    finally:
        ffi.wrap = orig


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="sphere")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--plastic", action="store_true",
                    help="the scene's Johnson–Cook sphere (default: elastic)")
    ap.add_argument("--steps", type=int, default=200, help="steps of each run (0: the scene's run)")
    ap.add_argument("--repeats", type=int, default=2,
                    help="timed runs of each derivative program (0: its first call alone)")
    ap.add_argument("--levels", type=int, default=None,
                    help="reverse mode's checkpoint levels (default: gradients.checkpoint_levels)")
    ap.add_argument("--no-memory", action="store_true", help="skip the memory-vs-steps table")
    ap.add_argument("--programs", nargs="*", default=["jvp_1", "jvp_3", "reverse"],
                    choices=["jvp_1", "jvp_3", "reverse"],
                    help="the derivative programs to time (default all three)")
    ap.add_argument("--rules", nargs="*", default=["native_tangents", "pure_tangents"],
                    choices=["native_tangents", "pure_tangents"],
                    help="the derivative rules to time (default both, interleaved)")
    ap.add_argument("--out", default="gradients.json")
    args = ap.parse_args()
    import jax
    import jsph
    from jsph.runs import gradients
    sets = ([] if args.plastic else ["material.plastic=false"]) + (
        ["discretization.spacing=5e-6"] if args.quick else [])
    sets.append("numerics.precision=float32")
    sim = jsph.build(jsph.load_scene(args.scene, sets))
    if sim.model.option("kernels") != "native":
        raise SystemExit("gradients.py times the native tangents (against the pure-JAX ones), but "
                         f"this model runs kernels={sim.model.option('kernels')!r}: the native "
                         "library is unavailable (reinstall jsph after a C++ edit)")
    sim.n_steps = args.steps or sim.n_steps
    steps = sim.n_steps
    levels = args.levels or gradients.checkpoint_levels(sim, steps)
    # Every mode differentiates the scene's own program: the contact solve stops at its
    # tolerance and is differentiated through its optimality conditions (forward and reverse).
    of = "rebound_velocity"
    # sigma_c is inf (Griffith) in this scene, where it has no derivative: the three directions
    # are G_c, the impact velocity and Young's modulus.
    three = ["adhesion.G_c", "impact.velocity", "material.E"]
    one = three[:1]
    xs1 = {k: sim.params[k] for k in one}
    xs3 = {k: sim.params[k] for k in three}
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        model = next(ln.split(":", 1)[1].strip() for ln in lscpu.splitlines()
                     if ln.startswith("Model name"))
    except (OSError, StopIteration):
        model = "unknown"
    out = {"scene": args.scene, "overrides": sets,
           "particles": sim.model.n, "steps": steps, "repeats": args.repeats, "of": of,
           "one_direction": one,
           "three_directions": three, "kernels": sim.model.option("kernels"),
           "lscpu_model": model, "load_average_start": os.getloadavg()}
    log = lambda k, v: print(json.dumps({k: {"seconds": v["seconds"],
                                             "compile_seconds": v["compile_seconds"]}}), flush=True)
    progs = {"jvp_1": (sim, one, xs1, "forward"), "jvp_3": (sim, three, xs3, "forward"),
             "reverse": (sim, one, xs1, "reverse")}
    progs = {k: v for k, v in progs.items() if k in args.programs}
    comps, info = {}, {}
    comps["forward_run"], info["forward_run"] = compiled(gradients.dict_fn(sim, of, one), xs1)
    for name, (s, keys, xs, mode) in progs.items():
        for rule in args.rules:
            with pure_tangents(rule == "pure_tangents"):   # the rule applies while tracing
                fn = gradients.derivative_fn(s, of, keys, mode, levels=levels)
                comps[f"{name}/{rule}"], info[f"{name}/{rule}"] = compiled(fn, xs)
            if mode == "reverse":
                info[f"{name}/{rule}"].update(
                    checkpoint_levels=levels,
                    checkpoint_lengths=list(gradients.checkpoint_lengths(steps, levels)),
                    estimated_bytes=gradients.estimated_memory(sim, steps, levels))
    xs_of = lambda key: xs3 if key.startswith("jvp_3") else xs1
    times = timed_interleaved({k: (c, (xs_of(k),)) for k, c in comps.items()}, args.repeats)
    for key, t in times.items():
        res = {**info[key], **t}
        log(key, res)
        if key == "forward_run":
            out[key] = res
        else:
            name, rule = key.split("/")
            out.setdefault(name, {})[rule] = res
    fwd = out["forward_run"]["seconds"]
    over = {"jvp_1": "jvp_1_over_forward", "jvp_3": "jvp_3_over_forward",
            "reverse": "reverse_over_forward"}
    out["ratios"] = {rule: {over[k]: out[k][rule]["seconds"] / fwd for k in progs}
                     for rule in args.rules}
    # within each round (the same load): the program's call over that round's forward run
    out["ratios_per_round"] = {
        rule: {over[k]: [a / b for a, b in zip(out[k][rule]["all_seconds"],
                                               out["forward_run"]["all_seconds"])]
               for k in progs} for rule in args.rules}
    out["goals"] = {"jvp_1_over_forward": 2.0, "jvp_3_over_forward": 3.0, "reverse_over_forward": 5.0}
    print(json.dumps(out["ratios"]), flush=True)
    if not args.no_memory:
        mem = []
        for n in ((16, 100) if args.quick else (16, 64, 256)):
            row = {"steps": n}
            for name, ck in (("plain", 1), ("sqrt_checkpoint", 2), ("levels_3", 3)):
                sim.n_steps = n
                f = gradients.scalar_fn(sim, of, one[0], checkpoint=ck)
                comp = jax.jit(jax.grad(f)).lower(xs1[one[0]]).compile()
                m = comp.memory_analysis()
                row[name + "_temp_bytes"] = getattr(m, "temp_size_in_bytes", None) if m is not None else None
                row[name + "_estimated_bytes"] = gradients.estimated_memory(sim, n, ck)
            mem.append(row)
            print(json.dumps(row), flush=True)
        out["reverse_memory_vs_steps"] = mem
    out["load_average_end"] = os.getloadavg()
    from _common import write
    print(write(args.out, out))


if __name__ == "__main__":
    main()
