"""Cost of one calibration iteration against a forward sweep of the same velocities: the
program `jsph calibrate` runs per iteration (the loss and its forward-mode derivative in the
fitted parameters, every velocity a member of one vmapped batch, `calibrate.loss_function`)
against the same batch program without the derivative (the loss alone: a forward sweep).

    python benchmarks/calibrate_iteration.py --repeats 3 --warmup 1   # paper resolution, 10 velocities
    python benchmarks/calibrate_iteration.py --quick --steps 300

The scene's sphere (Johnson–Cook, contact, traced reference updates) with the bond law of
`calibrate_window.py` (exponential law, plastic-strain activation), float32; the fitted
parameters adhesion.G_c and adhesion.activation_threshold (two directions); 100 to 1000 m/s in
steps of 100 m/s. The runs are cut to --steps time steps (run.t_end = steps * dt), so that the
paper's resolution fits in minutes: the ratio is per step, and the first steps (before and
after the first reference updates, with contact) are the costly part of a differentiated step.
Writes benchmarks/results/calibrate_iteration.json (or --out). `JSPH_SIMD=avx2` times the AVX2
loops on a CPU that has AVX-512 (`calibrate_iteration_avx2.json`).
"""
from __future__ import annotations

import argparse
import math
import os
import time

from _common import write
from calibrate_window import LAW, QUICK


def timed(programs: dict, args, repeats=2, warmup=1):
    """{name: {compile_seconds, seconds (the fastest call), all_seconds}} of the programs, timed
    interleaved: every round calls each program once, so a change in the shared machine's speed
    during the run (tens of per cent within minutes here) falls on all of them alike."""
    import jax
    comps, out = {}, {}
    for name, fn in programs.items():
        t = time.perf_counter()
        comps[name] = jax.jit(fn).lower(*args).compile()
        out[name] = {"compile_seconds": time.perf_counter() - t, "all_seconds": []}
    for _ in range(warmup):                 # compiled already: a warm-up call only allocates
        for comp in comps.values():
            jax.block_until_ready(comp(*args))
    for _ in range(repeats):
        for name, comp in comps.items():
            t = time.perf_counter()
            jax.block_until_ready(comp(*args))
            out[name]["all_seconds"].append(time.perf_counter() - t)
    for o in out.values():
        o["seconds"] = min(o["all_seconds"])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="5 µm sphere on a 40x40x20 µm block")
    ap.add_argument("--steps", type=int, default=100, help="time steps per run")
    ap.add_argument("--velocities", type=float, nargs="*",
                    default=[100.0 * k for k in range(1, 11)])
    ap.add_argument("--fit", nargs="*", default=["adhesion.G_c", "adhesion.activation_threshold"])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=1, help="untimed calls before the timed ones")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import jax.numpy as jnp
    import numpy as np
    import jsph
    from jsph.runs import calibrate
    sets = (QUICK if args.quick else []) + LAW + ["numerics.precision=float32"]
    dt = jsph.build(jsph.load_scene("sphere", sets + [
        f"impact.velocity={max(args.velocities)}"])).params["run.dt"]
    sets.append(f"run.t_end={args.steps * float(dt):.6g}")
    flat = jsph.load_scene("sphere", sets)
    vel = [float(v) for v in args.velocities]
    sim, P, n_end, weight, pad, n_max = calibrate._prepare(flat, vel, args.fit, 1)
    window = (650.0, math.inf)
    target = np.asarray([1.0 if window[0] <= vel[i] <= window[1] else -1.0 for i in pad],
                        np.dtype(sim.dtype))
    batch = {"params": P, "n_end": n_end, "target": target, "weight": weight}
    loss = calibrate.make_loss(sim, n_max, args.fit, "window", 1.0, "sticking_margin")
    theta = jnp.log(jnp.asarray([flat[k] for k in args.fit], sim.dtype))
    simd = os.environ.get("JSPH_SIMD")          # a pair-loop variant chosen by hand
    out = {"command": (f"JSPH_SIMD={simd} " if simd else "")
           + "python benchmarks/calibrate_iteration.py"
           + (" --quick" if args.quick else "") + f" --steps {args.steps}"
           + f" --repeats {args.repeats} --warmup {args.warmup}"
           + (f" --out {args.out}" if args.out else ""),
           "sets": sets, "velocities": vel, "fit": args.fit, "steps": int(n_max),
           "particles": int(sim.model.n), "load_average_start": os.getloadavg()}
    out["warmup_calls"] = args.warmup
    out.update(timed({"forward_sweep": lambda th, b: loss(th, b),
                      "iteration": calibrate.iteration(loss)}, (theta, batch),
                     repeats=args.repeats, warmup=args.warmup))
    print("forward sweep", out["forward_sweep"], flush=True)
    print("iteration", out["iteration"], flush=True)
    out["iteration_over_forward_sweep"] = out["iteration"]["seconds"] / out["forward_sweep"]["seconds"]
    # the same ratio round by round (each round's two calls a minute or two apart)
    out["iteration_over_forward_sweep_per_round"] = [
        i / f for i, f in zip(out["iteration"]["all_seconds"], out["forward_sweep"]["all_seconds"])]
    out["goal"] = 3.0
    out["load_average_end"] = os.getloadavg()
    print(out["iteration_over_forward_sweep"])
    print(write(args.out or ("calibrate_iteration_quick.json" if args.quick
                             else "calibrate_iteration.json"), out))


if __name__ == "__main__":
    main()
