"""Per-op cost of the tangents of the native pair sums: the JVP (one direction, and three
directions in one vmapped pass) of each op of jsph.physics.sph with the native tangent rule (the
native loop on the tangents where the op is linear) against the pure-JAX tangent rule, and the
native forward call alone, on a 3-D float32 lattice; interleaved A/B rounds, median. Tangents
in x, v, P and F; the masses are fixed, as in a run.

    python benchmarks/tangents.py [--spacing 5e-4] [--rounds 7] [--reference | --weights]

Writes benchmarks/results/tangents.json. With --reference the reference data (X, V, L and the
pair weights) carry tangents too, as after a traced reference update
(`jsph.physics.traced_reference`): the native rule then adds the stored-weight parts and the
hourglass sums' reference kernel; writes tangents_reference.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def interleaved_medians(progs: dict, rounds: int) -> dict:
    """{name: median seconds} of the compiled programs {name: (fn, args)}, timed in interleaved
    rounds (every program once per round, after a warm call), so they share the machine's load."""
    import jax
    import numpy as np
    times = {k: [] for k in progs}
    for _ in range(rounds):
        for k, (fn, a) in progs.items():
            jax.block_until_ready(fn(*a))
            t = time.perf_counter()
            jax.block_until_ready(fn(*a))
            times[k].append(time.perf_counter() - t)
    return {k: float(np.median(v)) for k, v in times.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacing", type=float, default=8e-4)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--reference", action="store_true",
                    help="tangents in the reference data as well (after a traced update)")
    ap.add_argument("--weights", action="store_true",
                    help="A/B of the batched weights' tangent kernels against one call per "
                         "direction of the op on the stored weights (tangents_weights.json)")
    args = ap.parse_args()
    if args.weights:
        return weights_ab(args)
    import numpy as np
    import jax
    import jax.numpy as jnp
    from jsph.core import geometry
    from jsph.physics import sph
    from jsph.physics.model import build_model
    from gradients import pure_tangents
    ps = geometry.box((1e-2, 1e-2, 1e-2), args.spacing, "hcp")
    model = build_model(ps, 1.2 * args.spacing, ("sph", "hourglass", "viscosity"),
                        options={"kernels": "native"}, dtype=jnp.float32)
    r = np.random.default_rng(0)
    n, d = model.n, model.dim
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    p0 = [f32(model.X + 1e-5 * r.standard_normal((n, d))), f32(30 * r.standard_normal((n, d))),
          f32(1e-6 * (1 + r.random(n))), f32(1e8 * r.standard_normal((n, d, d))),
          f32(np.eye(d) + 0.01 * r.standard_normal((n, d, d)))]
    t0 = [f32(r.standard_normal(a.shape)) for a in p0]
    base = {
        "F": lambda M, x, v, m, P, F: sph.deformation_gradient(M, x),
        "force": lambda M, x, v, m, P, F: sph.internal_force(M, P),
        "hourglass_energy": lambda M, x, v, m, P, F: sph.hourglass_energy_split(M, x, F, 7e10, 1.0),
        # the masses are fixed data here, as in a run (no tangent: the viscosity kernel's case)
        "F_and_viscosity": lambda M, x, v, m, P, F: sph.deformation_gradient_and_viscosity(
            M, x, v, p0[2], 2700.0, 6000.0, 1.0, 2.0),
    }
    if args.reference:
        import dataclasses
        from jsph.physics import traced_reference

        def ref_of(X, V):
            L, pairs, _ = traced_reference.kernel_data(X, V, model.nbr, model.nbr_mask, model.h)
            return {"X": X, "volume": V, "L": L, "pairs": {k: pairs[k] for k in model.pairs}}
        X0, V0 = f32(model.X), f32(model.volume)
        ref0, dref = jax.jvp(ref_of, (X0, V0), (f32(1e-5 * r.standard_normal(X0.shape)),
                                                 f32(0.05 * r.standard_normal(V0.shape)) * V0))
        p0.append(ref0)
        t0.append(dref)
        ops = {k: (lambda f: lambda x, v, m, P, F, ref: f(dataclasses.replace(model, **ref),
                                                          x, v, m, P, F))(f)
               for k, f in base.items()}
    else:
        ops = {k: (lambda f: lambda *p: f(model, *p))(f) for k, f in base.items()}
    stack3 = lambda t: (np.stack([t] * 3) if t.dtype == jax.dtypes.float0
                        else jnp.stack([t, -t, 2 * t]))
    T3 = jax.tree.map(stack3, t0)
    out = {"particles": n, "neighbour_slots": int(model.pairs["j"].shape[0]),
           "reference_tangents": args.reference, "load_average_start": os.getloadavg(),
           "ops": {}}
    for name, op in ops.items():
        progs = {"forward": (jax.jit(lambda p: op(*p)), (p0,))}
        for rule in ("native", "pure"):
            with pure_tangents(rule == "pure"):
                progs[f"jvp1_{rule}"] = (jax.jit(lambda p, t: jax.jvp(op, p, t)), (p0, t0))
                progs[f"jvp3_{rule}"] = (jax.jit(jax.vmap(lambda t: jax.jvp(op, p0, t)[1])), (T3,))
                for k in (f"jvp1_{rule}", f"jvp3_{rule}"):
                    fn, a = progs[k]
                    progs[k] = (fn.lower(*a).compile(), a)
        med = interleaved_medians(progs, args.rounds)
        out["ops"][name] = {"median_seconds": med,
                            "jvp1_native_over_pure": med["jvp1_native"] / med["jvp1_pure"],
                            "jvp3_native_over_pure": med["jvp3_native"] / med["jvp3_pure"]}
        print(name, json.dumps(out["ops"][name]), flush=True)
    out["load_average_end"] = os.getloadavg()
    from _common import write
    print(write("tangents_reference.json" if args.reference else "tangents.json", out))


def weights_ab(args):
    """The tangents in the stored pair weights (after a traced reference update) of F, the fused
    F + viscosity sums and the internal force, one and three directions: the batched kernels
    (jsph_grad_weights_jvp, jsph_grad_viscosity_weights_jvp, jsph_force_weights_jvp: every
    direction in one pass)
    against the op itself run on the weights' tangents once per direction (attribute stored=1),
    interleaved rounds, median; and the hourglass sums' two reference kernels, in the stored
    weight hg (jsph_hourglass_energy_ref_jvp, portable) and in the geometry (X, V) on the packed
    rows (jsph_hourglass_energy_geo_jvp, where the CPU runs them), for one and three."""
    import numpy as np
    import jax
    import jax.numpy as jnp
    from jsph.core import geometry
    from jsph import native
    from jsph.native import ffi
    from jsph.physics import sph
    from jsph.physics.model import build_model
    ps = geometry.box((1e-2, 1e-2, 1e-2), args.spacing, "hcp")
    M = build_model(ps, 1.2 * args.spacing, ("sph", "hourglass", "viscosity"),
                    options={"kernels": "native"}, dtype=jnp.float32)
    r = np.random.default_rng(0)
    n, d, h = M.n, M.dim, M.h
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    x, v = f32(M.X + 1e-5 * r.standard_normal((n, d))), f32(30 * r.standard_normal((n, d)))
    m, P = f32(1e-6 * (1 + r.random(n))), f32(1e8 * r.standard_normal((n, d, d)))
    F = f32(np.eye(d) + 0.01 * r.standard_normal((n, d, d)))
    pr = {k: f32(a) if a.dtype != jnp.int32 else a for k, a in M.pairs.items()}
    j, X, V, L = pr["j"], f32(M.X), f32(M.volume), f32(M.L)
    dX = f32(1e-5 * r.standard_normal((n, d)))
    three = lambda a: jnp.stack([a, -a, 2 * a])
    gv_shapes = lambda x, *_: (sph._tensor(x), sph._like(x), sph._like(x))
    gv_pure = lambda x, v, m, j, g, w: (sph._grad_sum(x, j, g),
                                        *sph._viscosity_sums(x, v, m, j, w, h=h))
    gv_old = ffi.linear("grad_viscosity", gv_pure, gv_shapes, (4, 5), 6, h=h, stored=1)
    gv_new = sph._viscosity_weights_part(M, grad=True)[1]
    f_shape = lambda P, j, c, gsum, *_: sph._like(gsum)
    f_old_c = ffi.linear("force", sph._force_sum, f_shape, (2, 3), 5, h=h, stored=1)
    f_old_v = ffi.linear("force", sph._force_sum, f_shape, (4,), 5, h=h, stored=1)
    f_new = sph._force_weights_part()[1]
    h_stored, h_geo = sph._hourglass_reference_ops(h)
    g_old = ffi.linear("grad", sph._grad_sum, lambda x, *_: sph._tensor(x), (2,), 3, h=h,
                       stored=1)
    g_new = sph._grad_weights_part(h)[1]
    gvp = [x, v, m, j, pr["g"], pr["dwdr"], X, V, L]
    fp = [P, j, pr["c"], pr["gsum"], V, X, L]
    hp = [x, F, j, X, pr["hg"]]
    fns = {
        "F/per_direction": lambda g: g_old(x, j, g, X, V, L),
        "F/batched": lambda g: g_new([x, j, pr["g"]], [g]),
        "F_and_viscosity/per_direction": lambda g, w: gv_old(x, v, m, j, g, w, X, V, L),
        "F_and_viscosity/batched": lambda g, w: gv_new(gvp, [g, w]),
        "force/per_direction": lambda c, s, V_: (f_old_c(P, j, c, s, V, X, L)
                                                 + f_old_v(P, j, pr["c"], pr["gsum"], V_, X, L)),
        "force/batched": lambda c, s, V_: f_new(fp, [c, s, V_]),
        "hourglass_energy_reference/stored": lambda a, b, c: h_stored(*hp, a, b),
        "hourglass_energy_reference/geometry": lambda a, b, c: h_geo(x, F, j, X, V, a, c),
    }
    targs = {"F": (pr["g"],), "F_and_viscosity": (pr["g"], pr["dwdr"]),
             "force": (pr["c"], pr["gsum"], V),
             "hourglass_energy_reference": (dX, pr["hg"], f32(0.01 * V))}
    progs = {}
    if not native.packed_applies(jnp.float32, d):
        del fns["hourglass_energy_reference/geometry"]
    for name, fn in fns.items():
        a = targs[name.split("/")[0]]
        progs[name + "/1"] = (jax.jit(fn), a)
        progs[name + "/3"] = (jax.jit(jax.vmap(fn)), tuple(three(t) for t in a))
    for k, (fn, a) in progs.items():
        progs[k] = (fn.lower(*a).compile(), a)
    med = interleaved_medians(progs, args.rounds)
    out = {"particles": n, "neighbour_slots": int(j.shape[0]), "rounds": args.rounds,
           "median_seconds": med}
    print(json.dumps(med, indent=1))
    from _common import write
    print(write("tangents_weights.json", out))


if __name__ == "__main__":
    main()
