"""Throughput of the elastic TLSPH step (issue 2 benchmark, issue 7 item 3) and the measured
stability limit of the scheme.

    python benchmarks/throughput.py [--quick] [--out benchmarks/results/throughput.json]
    python benchmarks/throughput.py --impact [--change "what changed"]   # JC + contact case only
    python benchmarks/throughput.py --kernels jax ...      # the pure-JAX pair loops (default auto)
    python benchmarks/throughput.py --terms                # per-term profile, both implementations
    python benchmarks/throughput.py --rereference          # one reference update, numpy vs native
    python benchmarks/throughput.py --unroll               # pure-JAX slot loops: unroll 4, 2, 1

Johnson-Cook + contact case (`--impact`, issue 7 item 3): the full sphere scene (Johnson-Cook,
contact, adhesion, absorbing sides) at 500 m/s, paper resolution; a compiled rollout brings it to
`--impact-warm` steps (the sphere touches after ~15 steps at 2.5 um, so the timed steps are all
during contact, with the candidate rebuilds and solver sweeps of a real impact), then a compiled
`fori_loop` of `--impact-steps` steps is timed (best of repeats, with the CPU time of the
process and the load average). The figure is written to benchmarks/results/throughput_impact.json
as {machine, change, case, particle_steps_per_second, ..., load_average}.

Particle sets: the sphere-on-block scene (jsph.load_scene('sphere', elastic, no contact, adhesion or
absorbing boundary): Al sphere R 12.5 um on a 75 x 75 x 33.4 um block, HCP, h = 1.2 spacing) at
the paper's spacing 2.5 um (~17k particles) and at two coarser spacings. For each size and
precision: particle-steps per second and microseconds per step of `jsph.make_step` (SPH internal
force + hourglass + viscosity, as the scene has them; `sph_only` without the last two), timed as the
median of repeats of a compiled `fori_loop` of `steps` steps (compile time apart, from
`.lower().compile()`), plus the host driver's guarded chunk (`driver.make_advance`, with its
`lax.cond` and per-step observation) for the main size.

Stability: the central-difference limit dt_crit = 2/omega_max of an HCP block, omega_max from a
power iteration on the linearised force operator (forward-mode AD), for several h/spacing, against
the limit `build.choose_dt` enforces, and a check (h = 1.2 spacing) that a run at 1.05 dt_crit blows up while
one at 0.95 dt_crit does not.

Timings on a shared machine are unreliable: the JSON records the load average before and after.
"""
from __future__ import annotations

import argparse
import math
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _common  # noqa: E402

import jsph  # noqa: E402
from jsph.core import geometry  # noqa: E402
from jsph.scenes.build import choose_dt  # noqa: E402
from jsph.runs.driver import make_advance  # noqa: E402
from jsph.physics.model import build_model  # noqa: E402
from jsph.scenes.scene import validate  # noqa: E402
from jsph.step import evaluate_forces, initial_state, make_step, masses, rollout  # noqa: E402

OFF = ["material.plastic=false", "contact.enabled=false", "adhesion.enabled=false",
       "boundary.absorbing=false"]

# Measured by hand in one process (old kernels monkeypatched back in), float32, the 17,007-particle
# set, shared machine (load average ~7-12 on 2 cores), 2026-12-13. Wall times are inflated by the
# other jobs; the CPU time of the process (min of 5) is the steadier comparison.
HISTORY = [
    {"change": "baseline a7a884a: (n, K, d, d) gathers + batched einsums", "ms_per_step": 360.5,
     "particle_steps_per_second": 4.72e4, "cpu_ms_per_step": 184.0},
    {"change": "slot loops (lax.fori_loop over K, unroll 4), precomputed slot-major pair arrays "
               "(model.pairs), self-index padding, component-wise arithmetic", "ms_per_step": 213.3,
     "particle_steps_per_second": 7.97e4, "cpu_ms_per_step": 90.4},
]


def _time(fn, args, repeats):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = compiled(*args)
    jax.block_until_ready(out)
    ts, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = compiled(*args)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    # CPU seconds of this process (all its threads) per repeat: less sensitive than wall time to
    # other jobs on a shared machine (but it counts the thread pool's spinning too)
    _time.cpu = float(np.min(cpu))
    return compile_s, float(np.median(ts)), ts


def bench_step(spacing, precision, steps, repeats, extra=(), kernels="auto"):
    flat = jsph.load_scene("sphere", OFF + [f"discretization.spacing={spacing!r}",
                                            f'numerics.precision="{precision}"',
                                            f"numerics.kernels={kernels}", *extra])
    t0 = time.perf_counter()
    sim = jsph.build(flat)
    build_s = time.perf_counter() - t0
    model = sim.model

    def many(model, p, s):      # the model is an argument: its arrays are not baked in as constants
        step = make_step(model)
        return jax.lax.fori_loop(0, steps, lambda i, s: step(p, s), s)
    state = sim.init(sim.params)
    compile_s, med, ts = _time(many, (model, sim.params, state), repeats)
    per = med / steps
    return sim, {"spacing": spacing, "precision": precision, "particles": model.n,
                 "kernels": model.option("kernels"),
                 "neighbor_capacity": model.capacity, "terms": list(model.terms),
                 "build_seconds": build_s, "compile_seconds": compile_s, "steps_per_repeat": steps,
                 "repeats": repeats, "us_per_step": per * 1e6,
                 "particle_steps_per_second": model.n / per,
                 "cpu_ms_per_step_min": _time.cpu / steps * 1e3,
                 "repeat_seconds": ts}


IMPACT = ["impact.velocity=500.0"]      # the sphere scene's own JC, contact, adhesion, absorbing


def bench_impact(spacing, precision, warm, steps, repeats, kernels="auto"):
    """Particle-steps/s of the Johnson-Cook + contact + adhesion step during the impact."""
    flat = jsph.load_scene("sphere", IMPACT + [f"discretization.spacing={spacing!r}",
                                               f'numerics.precision="{precision}"',
                                               f"numerics.kernels={kernels}"])
    sim = jsph.build(flat)
    model = sim.model

    def many(model, p, s, n):
        step = make_step(model)
        return jax.lax.fori_loop(0, n, lambda i, s: step(p, s), s)
    t0 = time.perf_counter()
    compiled = jax.jit(many).lower(model, sim.params, sim.init(sim.params),
                                   jnp.int32(steps)).compile()
    compile_s = time.perf_counter() - t0
    state = compiled(model, sim.params, sim.init(sim.params), jnp.int32(warm))
    jax.block_until_ready(state)
    ts, cpu, loads = [], [], []
    for _ in range(repeats):
        loads.append(os.getloadavg()[0])
        t, c = time.perf_counter(), time.process_time()
        end = compiled(model, sim.params, state, jnp.int32(steps))
        jax.block_until_ready(end)
        ts.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    sub = end.terms["contact"]
    best = float(np.min(ts))
    return {"case": f"sphere JC+contact+adhesion 500 m/s, {precision}, spacing {spacing:g} m",
            "kernels": model.option("kernels"),
            "particles": model.n, "surface_particles": int(model.extra["contact_surf"].shape[0]),
            "warm_steps": warm, "timed_steps": steps, "repeats": repeats,
            "compile_seconds": compile_s, "ms_per_step": best / steps * 1e3,
            "particle_steps_per_second": model.n * steps / best,
            "cpu_ms_per_step_min": float(np.min(cpu)) / steps * 1e3,
            "repeat_seconds": ts, "load_average": loads,
            "contacts_at_end": int(sub["n_contacts"]), "rebuilds_at_end": int(sub["rebuilds"]),
            "solver_sweeps_last_step": int(sub["iterations"])}


def bench_terms(spacing, warm, repeats):
    """Wall ms per call of each term of the Johnson-Cook + contact step, for both implementations
    of the loops (numerics.kernels = jax and native), on one state of the 500 m/s impact after
    `warm` steps (reached with the native step): the four pair sums, the stress update, the
    contact stage, a candidate rebuild and the whole step (mean of 20 steps)."""
    from jsph.physics import contact, plasticity, sph
    out = {}
    state = None
    for kernels in ("native", "jax"):
        flat = jsph.load_scene("sphere", IMPACT + [f"discretization.spacing={spacing!r}",
                                                   f"numerics.kernels={kernels}"])
        sim = jsph.build(flat)
        model, params = sim.model, sim.params
        many = jax.jit(lambda m, p, s, n: jax.lax.fori_loop(
            0, n, lambda i, s: make_step(m)(p, s), s))
        if state is None:
            state = many(model, params, sim.init(params), jnp.int32(warm))
            jax.block_until_ready(state)
        m = masses(model, params)
        v_half = state.v + 0.5 * params["run.dt"] * state.a
        F = sph.deformation_gradient(model, state.x)
        P = state.terms["sph"]["P"]
        E, a_hg = params["material.E"], params["numerics.hourglass"]
        calls = {
            "deformation_gradient": (lambda mo, x: sph.deformation_gradient(mo, x), (state.x,)),
            "internal_force": (lambda mo, P: sph.internal_force(mo, P), (P,)),
            "hourglass": (lambda mo, x, F: sph.hourglass_force(mo, x, F, E, a_hg), (state.x, F)),
            "hourglass_energy_form": (lambda mo, x, F: sph.hourglass_energy_force(mo, x, F, E, a_hg),
                                      (state.x, F)),
            "viscosity": (lambda mo, x, v, m: sph.viscosity_force(
                mo, x, v, m, params["material.rho"], 6000.0, 1.0, 2.0), (state.x, v_half, m)),
            "stress_update": (lambda mo, sub, F, v: plasticity.stress_update(
                mo, params, sub, F, v), (state.terms["sph"], F, v_half)),
            "contact_stage": (lambda mo, s, v, m: contact.contact_stage(mo, params, s, v, m),
                              (state, v_half, m)),
            "candidate_rebuild": (lambda mo, x: contact.build_candidates(
                mo, x[mo.extra["contact_surf"]]), (state.x,)),
        }
        row = {}
        for name, (fn, args) in calls.items():
            _, med, ts = _time(lambda mo, *a, fn=fn: fn(mo, *a), (model, *args), repeats)
            row[name] = float(np.min(ts)) * 1e3
        _, med, ts = _time(lambda mo, p, s: many(mo, p, s, jnp.int32(20)), (model, params, state),
                           repeats)
        row["whole_step"] = float(np.min(ts)) / 20 * 1e3
        out[kernels] = row
        print(kernels, {k: round(v, 2) for k, v in row.items()}, flush=True)
    sc = state.terms["contact"]
    return {"case": f"sphere JC+contact+adhesion 500 m/s, float32, spacing {spacing:g} m, state "
                    f"after {warm} steps", "particles": int(state.x.shape[0]),
            "contact_rows": dict(model.options)["contact.rows"],
            "surface_particles": int(model.extra["contact_surf"].shape[0]),
            "contacts": int(sc["n_contacts"]), "solver_sweeps": int(sc["iterations"]),
            "repeats": repeats, "unit": "wall ms per call (best of repeats)", "terms": out,
            "load_average": os.getloadavg()}


def bench_rereference(repeats: int):
    """One reference-configuration update (plasticity.rereference) of the paper's sphere, the
    numpy rebuild against the native one (native_reference.cc), alternating; positions perturbed
    by 5 % of the spacing so the neighbourhoods are not the lattice's."""
    from jsph.physics import plasticity
    from jsph.physics.model import with_option
    sim = jsph.build(jsph.load_scene("sphere", []))
    state = jax.jit(sim.init)(sim.params)
    rng = np.random.default_rng(0)
    dx = 0.05 * sim.model.spacing * rng.standard_normal(state.x.shape)
    state = state.replace(x=state.x + jnp.asarray(dx, state.x.dtype))
    models = {"native": with_option(sim.model, "kernels", "native"),
              "numpy": with_option(sim.model, "kernels", "jax")}
    times = {k: [] for k in models}
    for _ in range(repeats + 1):                 # the first round warms both paths up
        for name, model in models.items():
            t0 = time.perf_counter()
            new, _ = plasticity.rereference(model, state)
            jax.block_until_ready(new.pairs)
            times[name].append(time.perf_counter() - t0)
    return {"case": "sphere at 2.5 um, one reference update, perturbed positions",
            "particles": sim.model.n, "capacity": sim.model.capacity, "unit": "wall seconds",
            "seconds": {k: v[1:] for k, v in times.items()}, "warm_up_seconds":
            {k: v[0] for k, v in times.items()}, "load_average": os.getloadavg()}


def record_impact(entry: dict, change: str):
    """The impact case's figure -> benchmarks/results/throughput_impact.json (the current one:
    compare code versions interleaved on one machine, not against an older file)."""
    return _common.write("throughput_impact.json", {"change": change, **entry})


def bench_driver(sim, chunk, repeats):
    """The host driver's compiled chunk: guarded steps (lax.cond) + per-step observation."""
    advance = make_advance(sim, chunk, 1)
    state = sim.init(sim.params)
    n_end = jnp.asarray(10**9, jnp.int32)
    compile_s, med, _ = _time(advance, (sim.model, sim.params, state, n_end), repeats)
    return {"chunk": chunk, "compile_seconds": compile_s, "us_per_step": med / chunk * 1e6,
            "particle_steps_per_second": sim.model.n * chunk / med}


def omega_max(model, params, iters=200):
    st = initial_state(model, params, jnp.zeros_like(model.X))
    m = masses(model, params)[:, None]
    def force(u):
        forces = evaluate_forces(model, params, st.replace(x=model.X + u), jnp.zeros_like(u),
                                 m[:, 0], skip=("viscosity",))[0]
        return sum(forces.values())
    op = jax.jit(lambda v: -jax.jvp(force, (jnp.zeros_like(v),), (v,))[1] / m)
    v = jnp.asarray(np.random.default_rng(0).normal(size=model.X.shape))
    lam = 0.0
    for _ in range(iters):
        w = op(v)
        lam = float(jnp.vdot(v, w) / jnp.vdot(v, v))
        v = w / jnp.linalg.norm(w)
    return math.sqrt(lam)


def stability(h_factors, quick):
    E, nu, rho, s = 70e9, 0.3, 2700.0, 1e-3
    c_l = math.sqrt(E * (1 - nu) / ((1 + nu) * (1 - 2 * nu)) / rho)
    out = []
    for lattice, dim in [("hcp", 3), ("sc", 3), ("hcp", 2)]:
        for hf in h_factors:
            if (lattice, dim) != ("hcp", 3) and (quick or hf not in (0.8, 1.2)):
                continue
            size = (10e-3, 9e-3, 8e-3)[:dim]
            ps = geometry.box(size, s, lattice)
            terms = ("sph", "hourglass")
            model = build_model(ps, hf * s, terms, dtype=jnp.float64)
            params = {k: jnp.asarray(v, jnp.float64) for k, v in {
                "material.E": E, "material.nu": nu, "material.rho": rho, "run.dt": 1.0,
                "numerics.hourglass": 0.1}.items()}
            dt_crit = 2.0 / omega_max(model, params)
            _, limit = choose_dt(validate({"discretization.h_factor": hf}), s, c_l)
            row = {"lattice": lattice, "dim": dim, "h_factor": hf, "particles": ps.n,
                   "neighbor_capacity": model.capacity,
                   "dt_crit_over_spacing_by_cL": dt_crit * c_l / s,
                   "choose_dt_limit_over_spacing_by_cL": limit * c_l / s,
                   "old_limit_over_spacing_by_cL": 1.0}
            if lattice == "hcp" and dim == 3 and hf == 1.2:
                v0 = jnp.asarray(np.random.default_rng(1).normal(size=ps.x.shape) * 1e-3)
                step = make_step(model)
                ke0 = float(jnp.sum(masses(model, params)[:, None] * v0**2))
                for k in (0.95, 1.05):
                    p = {**params, "run.dt": jnp.asarray(k * dt_crit)}
                    end, _ = jax.jit(lambda p, st: rollout(step, p, st, 400))(
                        p, initial_state(model, p, v0))
                    ke = float(jnp.sum(masses(model, p)[:, None] * end.v**2))
                    row[f"kinetic_ratio_after_400_steps_at_{k}_dt_crit"] = (
                        ke / ke0 if math.isfinite(ke) else "non-finite (blew up)")
            out.append(row)
            print(f"stability {lattice} {dim}D h={hf}: dt_crit = {row['dt_crit_over_spacing_by_cL']:.3f}"
                  f" s/c_L, choose_dt limit {row['choose_dt_limit_over_spacing_by_cL']:.3f}", flush=True)
    return out


UNROLLS = (4, 2, 1)


def bench_unroll(spacings, steps, rounds):
    """The pure-JAX elastic step (numerics.kernels=jax) compiled with each slot-loop unrolling
    of UNROLLS ($JSPH_SLOT_UNROLL, jsph.physics.sph.slot_unroll): compile seconds (the better of
    two) of the `steps`-step program and of its forward-mode derivative in the velocities, the best
    seconds per step over `rounds` rounds that time the variants one after the other, with a check
    that every variant gives the same final positions to the bit."""
    from jsph.physics import sph
    rows, load0 = [], os.getloadavg()
    for sp in spacings:
        sim = jsph.build(jsph.load_scene("sphere", OFF + [f"discretization.spacing={sp!r}",
                                                          'numerics.precision="float32"',
                                                          "numerics.kernels=jax"]))
        s0 = sim.init(sim.params)

        progs, compile_s, jvp_compile_s = {}, {}, {}
        old = os.environ.get(sph.UNROLL_ENV)
        try:
            for u in UNROLLS * 2:           # each compiled twice, the faster kept (first-call costs)
                os.environ[sph.UNROLL_ENV] = str(u)
                jax.clear_caches()          # the setting is read when tracing: trace anew

                def many(model, p, s):
                    step = make_step(model)
                    return jax.lax.fori_loop(0, steps, lambda i, s: step(p, s), s)
                t = time.perf_counter()
                progs[u] = jax.jit(many).lower(sim.model, sim.params, s0).compile()
                compile_s[u] = min(compile_s.get(u, math.inf), time.perf_counter() - t)

                def tangent(model, p, s, dv):   # forward mode in the velocities: the tests' kind
                    return jax.jvp(lambda v: many(model, p, s.replace(v=v)).x, (s.v,), (dv,))
                t = time.perf_counter()
                jax.jit(tangent).lower(sim.model, sim.params, s0, s0.v).compile()
                jvp_compile_s[u] = min(jvp_compile_s.get(u, math.inf), time.perf_counter() - t)
        finally:
            if old is None:
                os.environ.pop(sph.UNROLL_ENV, None)
            else:
                os.environ[sph.UNROLL_ENV] = old
        best, x0, identical = {u: math.inf for u in UNROLLS}, None, True
        for _ in range(rounds):
            for u, c in progs.items():
                t = time.perf_counter()
                out = jax.block_until_ready(c(sim.model, sim.params, s0))
                best[u] = min(best[u], (time.perf_counter() - t) / steps)
                x = np.asarray(out.x)
                x0 = x if x0 is None else x0
                identical = identical and bool(np.array_equal(x, x0))
        rows.append({"spacing": sp, "particles": sim.model.n, "steps_per_round": steps,
                     "rounds": rounds, "identical_positions": identical,
                     "compile_seconds": {str(u): compile_s[u] for u in UNROLLS},
                     "jvp_compile_seconds": {str(u): jvp_compile_s[u] for u in UNROLLS},
                     "ms_per_step_best": {str(u): best[u] * 1e3 for u in UNROLLS}})
        print(f"{sim.model.n:6d} particles: compile " +
              ", ".join(f"unroll {u} {compile_s[u]:.2f} s" for u in UNROLLS) + "; jvp compile " +
              ", ".join(f"{jvp_compile_s[u]:.2f} s" for u in UNROLLS) + "; per step " +
              ", ".join(f"{best[u] * 1e3:.1f} ms" for u in UNROLLS) +
              f"; identical {identical}", flush=True)
    return {"benchmark": "pure-JAX slot loops: elastic step against $JSPH_SLOT_UNROLL",
            "unrolls": list(UNROLLS), "results": rows, "load_average_before": load0,
            "load_average_after": os.getloadavg()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes and repeats (smoke test)")
    ap.add_argument("--out", default=str(_common.RESULTS / "throughput.json"))
    ap.add_argument("--no-stability", action="store_true")
    ap.add_argument("--impact", action="store_true",
                    help="only the Johnson-Cook + contact impact case (throughput_impact.json)")
    ap.add_argument("--impact-spacing", type=float, default=2.5e-6)
    ap.add_argument("--impact-precision", default="float32")
    ap.add_argument("--impact-warm", type=int, default=100)
    ap.add_argument("--impact-steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--change", default="current tree", help="what the measured tree changes (recorded)")
    ap.add_argument("--terms", action="store_true",
                    help="only the per-term profile of the impact step, both implementations")
    ap.add_argument("--kernels", default="auto", choices=("auto", "native", "jax"),
                    help="numerics.kernels of every case (SPH pair loops)")
    ap.add_argument("--rereference", action="store_true",
                    help="only the reference update, numpy against native -> rereference.json")
    ap.add_argument("--unroll", action="store_true",
                    help="only the pure-JAX step against the slot-loop unrolling -> slot_unroll.json")
    a = ap.parse_args(argv)
    if a.unroll:
        r = bench_unroll([5e-6, 2.5e-6], 20, 2 if a.quick else 9)
        print(f"wrote {_common.write('slot_unroll.json', r)}")
        return
    if a.rereference:
        r = bench_rereference(max(a.repeats, 4))
        print({k: [round(t, 3) for t in v] for k, v in r["seconds"].items()})
        print(f"wrote {_common.write('rereference.json', r)}")
        return
    if a.terms:
        r = bench_terms(a.impact_spacing, 60, max(a.repeats, 5))
        print(f"wrote {_common.write('step_terms.json', r)}")
        return
    if a.impact:
        r = bench_impact(a.impact_spacing, a.impact_precision, a.impact_warm, a.impact_steps,
                         a.repeats, a.kernels)
        print(f"{r['case']}: {r['particles']} particles, {r['ms_per_step']:.1f} ms/step, "
              f"{r['particle_steps_per_second']:.3g} particle-steps/s (CPU "
              f"{r['cpu_ms_per_step_min']:.1f} ms/step, compile {r['compile_seconds']:.1f} s, "
              f"load {r['load_average']})", flush=True)
        print(f"wrote {record_impact(r, a.change)}")
        return
    load0 = os.getloadavg()
    spacings = [5e-6, 2.5e-6] if a.quick else [5e-6, 3.5e-6, 2.5e-6]
    steps, repeats = (2, 2) if a.quick else (5, 5)
    results = []
    main_sim = None
    for precision in ("float32", "float64"):
        for sp in spacings:
            sim, r = bench_step(sp, precision, steps, repeats, kernels=a.kernels)
            results.append(r)
            print(f"{precision} {r['particles']:6d} particles (K {r['neighbor_capacity']}): "
                  f"{r['us_per_step']:10.0f} us/step  {r['particle_steps_per_second']:.3g} "
                  f"particle-steps/s  (compile {r['compile_seconds']:.1f} s, "
                  f"{r['cpu_ms_per_step_min']:.1f} CPU ms/step)", flush=True)
            if sp == 2.5e-6 and precision == "float32":
                main_sim = sim
    extra = {}
    _, r = bench_step(2.5e-6, "float32", steps, repeats,
                      ["numerics.hourglass=0.0", "numerics.visc_alpha=0.0", "numerics.visc_beta=0.0"],
                      kernels=a.kernels)
    extra["sph_only_float32"] = r
    print(f"sph only float32: {r['us_per_step']:.0f} us/step {r['particle_steps_per_second']:.3g}")
    extra["driver_float32"] = bench_driver(main_sim, 5 if a.quick else 20, repeats)
    print(f"driver chunk float32: {extra['driver_float32']['us_per_step']:.0f} us/step")
    stab = [] if a.no_stability else stability([0.8, 1.0, 1.2] if a.quick else
                                                 [0.7, 0.8, 0.9, 1.0, 1.2, 1.5], a.quick)
    payload = {"benchmark": "elastic TLSPH step, sphere-on-block particle set",
               "kernels": a.kernels, "results": results,
               **extra, "stability": stab, "history": HISTORY,
               "bar_particle_steps_per_second": 2e7,
               "load_average_before": load0, "load_average_after": os.getloadavg(),
               "note": "shared 2-core machine: other jobs were running (see load averages)"}
    out = pathlib.Path(a.out)
    if out.resolve().parent == _common.RESULTS.resolve():
        path = _common.write(out.name, payload)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(__import__("json").dumps({"machine": _common.machine(), **payload}, indent=2))
        path = out
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
