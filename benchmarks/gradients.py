"""Cost of gradients: a forward run, a forward-mode derivative (jvp) and a reverse-mode gradient
(sqrt-checkpointed) of the rebound velocity with respect to adhesion.G_c, and the compiled
temporary memory of reverse mode against the step count, with and without checkpointing.

    python benchmarks/gradients.py [--scene sphere] [--quick]

Writes benchmarks/results/gradients.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def timed(fn, *args, repeats=3):
    import jax
    lowered = jax.jit(fn).lower(*args)
    t = time.perf_counter()
    comp = lowered.compile()
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(comp(*args))
        times.append(time.perf_counter() - t)
    mem = comp.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None
    return {"compile_seconds": compile_s, "seconds": sorted(times)[len(times) // 2],
            "temp_bytes": temp}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="sphere")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=30,
                    help="contact sweeps per step in the reverse-mode program")
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import jsph
    from jsph import gradients
    sets = ["material.plastic=false"] + (["discretization.spacing=5e-6"] if args.quick else [])
    sets.append("numerics.precision=float32")
    sim = jsph.build(jsph.load_scene(args.scene, sets))
    sim.n_steps = args.steps
    # Reverse mode cannot differentiate the contact solver's early-stopping while_loop: it runs
    # a fixed number of projected-Jacobi sweeps (contact.fixed_iterations). Its forward run is
    # timed too, so that each mode is compared with the forward run of the same program.
    fixed = sets + ["contact.fixed_iterations=true", f"contact.iterations={args.iterations}"]
    sim_fixed = jsph.build(jsph.load_scene(args.scene, fixed))
    sim_fixed.n_steps = args.steps
    wrt, of = "adhesion.G_c", "rebound_velocity"
    x0 = sim.params[wrt]
    f_plain = gradients.scalar_fn(sim, of, wrt)
    f_fixed = gradients.scalar_fn(sim_fixed, of, wrt)
    f_ckpt = gradients.scalar_fn(sim_fixed, of, wrt, checkpoint=True)
    out = {"scene": args.scene, "overrides": sets, "reverse_overrides": fixed,
           "particles": sim.model.n, "steps": args.steps, "wrt": wrt, "of": of,
           "load_average_start": os.getloadavg()}
    out["forward_run"] = timed(f_plain, x0)
    out["jvp"] = timed(lambda x: jax.jvp(f_plain, (x,), (jnp.ones_like(x),)), x0)
    out["forward_run_fixed_iterations"] = timed(f_fixed, x0)
    out["reverse_sqrt_checkpoint"] = timed(jax.grad(f_ckpt), x0)
    out["jvp_over_forward"] = out["jvp"]["seconds"] / out["forward_run"]["seconds"]
    out["reverse_over_forward"] = (out["reverse_sqrt_checkpoint"]["seconds"]
                                   / out["forward_run_fixed_iterations"]["seconds"])
    print(json.dumps({k: out[k] for k in ("forward_run", "jvp", "forward_run_fixed_iterations",
                                          "reverse_sqrt_checkpoint")}), flush=True)
    mem = []
    for n in ((16, 64, 256) if args.quick else (16, 64, 256, 1024)):
        row = {"steps": n}
        for name, ck in (("plain", False), ("sqrt_checkpoint", True)):
            sim_fixed.n_steps = n
            f = gradients.scalar_fn(sim_fixed, of, wrt, checkpoint=ck)
            comp = jax.jit(jax.grad(f)).lower(x0).compile()
            m = comp.memory_analysis()
            row[name + "_temp_bytes"] = getattr(m, "temp_size_in_bytes", None) if m is not None else None
        mem.append(row)
        print(json.dumps(row), flush=True)
    out["reverse_memory_vs_steps"] = mem
    out["load_average_end"] = os.getloadavg()
    from _common import write
    print(write("gradients.json", out))


if __name__ == "__main__":
    main()
