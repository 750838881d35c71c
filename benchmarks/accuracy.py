"""Error against wall time (issue 7, item 2): "how fine must I go, and what does it cost?".

Each case sweeps resolution (spacing and/or time step) in float32 and float64 and records, per
point, the wall time of the run (compilation excluded, reported apart) and the error against a
reference from outside the engine where one exists:

- ``two_mass``: the two-mass problem of §3.1 (scene ``two-mass``) against its closed form
  (k = 0, Griffith: V = M V0/(M+m) + m/(M+m) |V0| sqrt(1 - 2 G_c (1/M + 1/m) / V0^2)) and against
  an independent scipy solve_ivp of the Dugdale link (k = 0.5, F_c = 0.5), over the time step.
- ``bar``: a free-free elastic bar (L = 400 um, 40 x 40 um section, simple cubic) started in its
  first longitudinal mode (peak velocity 2 m/s, strain 4e-4); the measured frequency and the
  wave speed c = 2 L f against the slender-bar values f = sqrt(E/rho) / (2 L) and sqrt(E/rho),
  L the discrete bar's length (particles along x times the spacing) (the Rayleigh lateral-inertia
  correction is below 0.1 % at this slenderness), over the spacing. Built directly from jsph's
  library (geometry.box, model.build_model, step.make_step), so it needs no scene of its own.
- ``sphere_elastic``: the 20 m/s elastic sphere-on-block rebound velocity against the finest run,
  over spacing and CFL number, with LAMMPS SMD run at the same resolutions (against its own
  finest, and jsph against LAMMPS at equal resolution).
- ``sphere_jc``: the 500 m/s Johnson-Cook impact (thermal softening off): maximum plastic strain
  and rebound velocity against the finest run.

Every point runs in its own try/except: a failure (a module not there yet, an unstable run)
is recorded with its reason and the sweep goes on. PNG per case (Pareto: error vs wall time) and
one JSON, under benchmarks/results/.

    python benchmarks/accuracy.py --quick                 # small sizes (minutes)
    python benchmarks/accuracy.py --cases bar,two_mass    # a subset
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import tempfile
import time
import traceback

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import vs_lammps  # noqa: E402  (same folder: machine_info, LAMMPS runner, sphere overrides)

RESULTS = HERE / "results"


def _fail(e) -> dict:
    return {"ok": False, "reason": f"{type(e).__name__}: {e}",
            "traceback_tail": traceback.format_exc().strip().splitlines()[-4:]}


def rel(a, b):
    return abs(a - b) / abs(b) if b else abs(a - b)


# --------------------------------------------------------------------------- two-mass
def two_mass_closed_form(M, m, V0, G_c):
    """k = 0, no cap: the link takes G_c from the relative kinetic energy at once (NOTES.md)."""
    mu = M * m / (M + m)
    w2 = V0 * V0 - 2.0 * G_c / mu
    if w2 < 0:
        return None           # stays stuck
    return M * V0 / (M + m) + m / (M + m) * math.sqrt(w2)


def two_mass_dugdale(M, m, V0, G_c, F_c, k, t_max=100.0):
    """Independent solution of the capped link (Dugdale): after the elastic rigid impact M and m
    separate under the constant cohesive force F_c until the gap reaches G_c / F_c; m is held by
    a spring k. Returns M's velocity after breaking (None if the gap closes first)."""
    from scipy.integrate import solve_ivp
    V1 = (M - m) / (M + m) * V0
    v1 = 2 * M / (M + m) * V0
    d = 1.0 if V0 < 0 else -1.0            # the direction M rebounds in (away from m)
    gap_c = G_c / F_c

    def f(t, y):                           # the link pulls M back (-d) and m forward (+d)
        xM, vM, xm, vm = y
        return [vM, -d * F_c / M, vm, (d * F_c - k * xm) / m]

    brk = lambda t, y: d * (y[0] - y[2]) - gap_c
    brk.terminal, brk.direction = True, 1
    close = lambda t, y: d * (y[0] - y[2]) + (0.0 if t > 1e-9 else 1.0)
    close.terminal, close.direction = True, -1
    sol = solve_ivp(f, [0, t_max], [0, V1, 0, v1], events=[brk, close], rtol=1e-12, atol=1e-14)
    if len(sol.t_events[0]) == 0:
        return None
    return d * sol.y_events[0][0][1]


def case_two_mass(args, precisions):
    import jsph
    cfgs = [{"name": "k0_griffith", "set": ["spring.k=0", "adhesion.sigma_c=inf"]},
            {"name": "k0.5_Fc0.5", "set": ["spring.k=0.5", "adhesion.sigma_c=0.5"]}]
    dts = [0.1, 0.03, 0.01] if args.quick else _floats(args.two_mass_dts)
    out = {"reference": {}, "points": []}
    for cfg in cfgs:
        try:
            flat = jsph.load_scene("two-mass", cfg["set"])
            M, m, V0, G_c = (flat["two_mass.M"], flat["two_mass.m"], flat["two_mass.V0"],
                             flat["adhesion.G_c"])
            F_c, k = flat["adhesion.sigma_c"], flat["spring.k"]
            if math.isinf(F_c):
                ref, how = two_mass_closed_form(M, m, V0, G_c), "closed form"
            else:
                ref, how = two_mass_dugdale(M, m, V0, G_c, F_c, k), "scipy solve_ivp (Dugdale link)"
            out["reference"][cfg["name"]] = {"rebound_velocity": ref, "method": how}
        except Exception as e:  # noqa: BLE001
            out["reference"][cfg["name"]] = _fail(e)
            continue
        for prec in precisions:
            for dt in dts:
                pt = {"config": cfg["name"], "precision": prec, "dt": dt}
                try:
                    flat = jsph.load_scene("two-mass", cfg["set"] + [
                        f"run.dt={dt!r}", "run.force_dt=true", f"numerics.precision={prec}"])
                    sim = jsph.build(flat)
                    res = jsph.run(sim, progress=False, throw=False)
                    s = res.summary
                    v = s.get("rebound_velocity")
                    pt.update({"ok": s.get("error") is None and v is not None, "value": v,
                               "error": rel(v, ref) if v is not None and ref is not None else None,
                               "wall_seconds": s["wall_seconds"], "compile_seconds": s["compile_seconds"],
                               "steps": s["steps"], "run_error": s.get("error")})
                except Exception as e:  # noqa: BLE001
                    pt.update(_fail(e))
                out["points"].append(pt)
                _say("two_mass", pt)
    return out


# --------------------------------------------------------------------------- bar
def bar_run(spacing, prec, L=400e-6, W=40e-6, periods=2.0, cfl=0.2, hourglass=0.1, amp=2.0):
    """Free-free bar in its first longitudinal mode; returns measured f and c = 2 L f."""
    import jax
    import jax.numpy as jnp
    import jsph
    from jsph.core import geometry
    from jsph.scenes.build import make_params, set_precision
    from jsph.physics.model import build_model
    from jsph.step import initial_state, make_step, masses

    flat = jsph.load_scene("sphere", [f"numerics.precision={prec}", f"numerics.hourglass={hourglass}",
                                      "numerics.visc_alpha=0", "numerics.visc_beta=0",
                                      "material.plastic=false"])
    dtype = set_precision(flat)
    E, rho, nu = flat["material.E"], flat["material.rho"], flat["material.nu"]
    c_bar = math.sqrt(E / rho)
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    c_l = math.sqrt((lam + 2 * mu) / rho)
    ps = geometry.box([L, W, W], spacing, "sc", 0, 0.5)
    h = 1.2 * spacing
    terms = ["sph"] + (["hourglass"] if hourglass > 0 else [])
    model = build_model(ps, h, terms, impactor=-1, options={"material": "elastic"}, dtype=dtype)
    dt = cfl * spacing / c_l
    # The discrete bar's length is its particle count along x times the spacing (each particle
    # carries a slab of thickness s); the box builder can drop a row when L/s rounds down.
    X = np.asarray(ps.x, np.float64)
    L_eff = float(X[:, 0].max() - X[:, 0].min()) + spacing
    f_ref = c_bar / (2 * L_eff)
    n = int(math.ceil(periods / f_ref / dt))
    params = make_params({**flat, "run.dt": dt}, dtype)
    xi = (X[:, 0] - X[:, 0].min()) / (X[:, 0].max() - X[:, 0].min())
    shape = np.cos(np.pi * xi)                                     # first free-free mode
    v0 = np.zeros_like(X)
    v0[:, 0] = amp * shape
    state = initial_state(model, params, jnp.asarray(v0, dtype))
    step = make_step(model)
    phi = jnp.asarray(shape, dtype)
    mass = masses(model, params)
    norm = jnp.sum(mass * phi * phi)

    def run(p, s):
        def body(s, _):
            s = step(p, s)
            return s, jnp.sum(mass * phi * s.v[:, 0]) / norm     # modal velocity
        return jax.lax.scan(body, s, None, length=n)

    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(params, state).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    final, q = compiled(params, state)
    jax.block_until_ready(q)
    wall = time.perf_counter() - t0
    q = np.asarray(q, np.float64)
    if not np.all(np.isfinite(q)) or int(final.error) != 0:
        raise RuntimeError(f"bar run unstable (error bits {int(final.error)})")
    t = dt * np.arange(1, n + 1)
    # Frequency from the zero crossings of the modal velocity (linear interpolation).
    sgn = np.sign(q)
    idx = np.nonzero(sgn[:-1] * sgn[1:] < 0)[0]
    tz = t[idx] - q[idx] * (t[idx + 1] - t[idx]) / (q[idx + 1] - q[idx])
    if len(tz) < 2:
        raise RuntimeError("fewer than two zero crossings: run longer")
    f = (len(tz) - 1) / (2.0 * (tz[-1] - tz[0]))
    return {"frequency": f, "frequency_ref": f_ref, "wave_speed": 2 * L_eff * f, "wave_speed_ref": c_bar,
            "length_effective": L_eff, "amplitude": amp,
            "particles": ps.n, "steps": n, "dt": dt, "wall_seconds": wall, "compile_seconds": t_compile,
            "amplitude_ratio_end": float(np.max(np.abs(q[-max(1, n // 4):])) / amp)}


def case_bar(args, precisions):
    # 40 um section: 13.3 um (3 particles across) is the coarsest with a regular correction.
    spacings = [13.333e-6, 10e-6] if args.quick else _floats(args.bar_spacings)
    cfls = [0.2] if args.quick else _floats(args.bar_cfls)
    out = {"reference": {"frequency": "sqrt(E/rho)/(2L), L = 400 um", "wave_speed": "sqrt(E/rho)"},
           "points": []}
    for prec in precisions:
        for sp in spacings:
            for cfl in cfls:
                pt = {"precision": prec, "spacing": sp, "cfl": cfl}
                try:
                    r = bar_run(sp, prec, cfl=cfl, amp=args.bar_amplitude)
                    pt.update(r)
                    pt.update({"ok": True, "error": rel(r["frequency"], r["frequency_ref"]),
                               "error_wave_speed": rel(r["wave_speed"], r["wave_speed_ref"])})
                except Exception as e:  # noqa: BLE001
                    pt.update(_fail(e))
                out["points"].append(pt)
                _say("bar", pt)
    return out


# --------------------------------------------------------------------------- spheres
def sphere_point(case, spacing, cfl, prec, after_contact):
    flat, geo, _, _ = vs_lammps.scene_for(case, spacing, prec, after_contact=after_contact,
                                          extra=[f"run.cfl={cfl}"])
    return vs_lammps.run_jsph(flat, geo), flat, geo


def _floats(text):
    return [float(v) for v in text.split(",") if v]


def sphere_sweep(case, args):
    if args.quick:
        spacings, cfls = [6e-6, 5e-6], [0.2]
    else:
        spacings = _floats(args.sphere_spacings)
        cfls = _floats(args.sphere_cfls if case == "elastic" else args.jc_cfls)
    # Simulated time after the first contact (the free flight before it depends on the lattice).
    t_end = {"elastic": 3.5e-8 if args.quick else 1.2e-7, "jc": 3.0e-8 if args.quick else 6.0e-8}[case]
    keys = ["rebound_velocity"] + (["max_plastic_strain", "crater_depth"] if case == "jc" else [])
    return spacings, cfls, t_end, keys


def case_sphere(case, args, precisions, workroot, with_lammps):
    """jsph over spacing x CFL for each precision (and LAMMPS SMD once, at the same points)."""
    spacings, cfls, t_end, keys = sphere_sweep(case, args)
    out = {"t_after_first_contact": t_end, "points": [], "lammps_points": []}
    for prec in precisions:
        for sp in spacings:
            for cfl in cfls:
                pt = {"code": "jsph", "precision": prec, "spacing": sp, "cfl": cfl}
                try:
                    j, _, _ = sphere_point(case, sp, cfl, prec, t_end)
                    pt.update({k: j.get(k) for k in keys})
                    pt.update({"ok": j.get("error") is None, "wall_seconds": j["wall_seconds"],
                               "compile_seconds": j["compile_seconds"], "particles": j["particles"],
                               "steps": j["steps"], "run_error": j.get("error")})
                except Exception as e:  # noqa: BLE001
                    pt.update(_fail(e))
                out["points"].append(pt)
                _say(f"sphere_{case}", pt)
    if with_lammps:
        for sp in (spacings if args.quick else _floats(args.lammps_spacings)):
            for cfl in (cfls if args.quick else _floats(args.lammps_cfls)):
                pt = {"code": "lammps", "ranks": args.lammps_ranks, "precision": "float64",
                      "spacing": sp, "cfl": cfl}
                try:
                    flat, geo, _, _ = vs_lammps.scene_for(case, sp, "float64", after_contact=t_end,
                                                          extra=[f"run.cfl={cfl}"])
                    dt, steps = vs_lammps.time_step(flat)
                    r = vs_lammps.run_lammps(case, flat, geo, dt, steps, args.lammps_ranks,
                                             workroot / f"acc_{case}_{sp:.3g}_{cfl}")
                    pt.update({k: r.get(k) for k in keys})
                    pt.update({"ok": True, "wall_seconds": r["loop_seconds"], "particles": r["atoms"],
                               "steps": r["steps"]})
                except Exception as e:  # noqa: BLE001
                    pt.update(_fail(e))
                out["lammps_points"].append(pt)
                _say(f"sphere_{case}", pt)
    return out


def finish_sphere(case, out, args):
    """Errors against each code's finest run (float64 preferred), and jsph against LAMMPS."""
    keys = sphere_sweep(case, args)[3]
    # Errors against each code's finest run (and jsph against LAMMPS at equal resolution).
    for pts, label in ((out.get("points", []), "jsph"), (out.get("lammps_points", []), "lammps")):
        good = [p for p in pts if p.get("ok")]
        if not good:
            continue
        fin = min(good, key=lambda p: (p["spacing"], p["cfl"], p["precision"] != "float64"))
        out[f"finest_{label}"] = {k: fin.get(k) for k in ["spacing", "cfl", "precision"] + keys}
        for p in good:
            p["reference"] = "self" if p is fin else f"finest {label}"
            for k in keys:
                if p.get(k) is not None and fin.get(k) is not None and p is not fin:
                    p[f"error_{k}"] = rel(p[k], fin[k])
            p["error"] = p.get(f"error_{keys[0]}") if case == "elastic" else p.get("error_max_plastic_strain")
    lam = {(p["spacing"], p["cfl"]): p for p in out.get("lammps_points", []) if p.get("ok")}
    for p in out["points"]:
        q = lam.get((p["spacing"], p["cfl"]))
        if p.get("ok") and q is not None and p.get("rebound_velocity") is not None:
            p["rebound_vs_lammps_same_resolution"] = rel(p["rebound_velocity"], q["rebound_velocity"])
    return out


# --------------------------------------------------------------------------- output
def _say(case, pt):
    if pt.get("ok") is False:
        print(f"[{case}] {pt.get('precision')} {pt.get('spacing', pt.get('dt'))}: FAILED {pt['reason']}",
              flush=True)
    else:
        e = pt.get("error")
        print(f"[{case}] {pt.get('code', 'jsph')} {pt.get('precision')} spacing={pt.get('spacing')} "
              f"dt/cfl={pt.get('dt', pt.get('cfl'))}: error={e if e is None else f'{e:.3g}'} "
              f"wall={pt.get('wall_seconds', 0):.3g}s", flush=True)


def pareto(points):
    """Non-dominated (wall, error) points, sorted by wall time."""
    pts = sorted((p for p in points if p.get("ok") and p.get("error") is not None
                  and p.get("wall_seconds")), key=lambda p: p["wall_seconds"])
    front, best = [], math.inf
    for p in pts:
        if p["error"] < best:
            front.append(p)
            best = p["error"]
    return front


def plot_case(name, data, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    groups = {}
    floor = 1e-16                     # an exact result (error 0) is drawn on this floor
    for p in data.get("points", []) + data.get("lammps_points", []):
        if p.get("ok") and p.get("error") is not None and p.get("wall_seconds"):
            q = dict(p, error=max(p["error"], floor))
            groups.setdefault((p.get("code", "jsph"), p.get("precision"), p.get("config")), []).append(q)
    if not groups:
        plt.close(fig)
        return False
    markers = {"jsph": "o", "lammps": "s"}
    for (code, prec, cfg), pts in sorted(groups.items(), key=lambda kv: str(kv[0])):
        label = f"{code} {prec}" + (f" {cfg}" if cfg else "")
        ax.scatter([p["wall_seconds"] for p in pts], [p["error"] for p in pts],
                   marker=markers.get(code, "o"), label=label, alpha=0.8)
        for p in pts:
            tag = (f"{p['spacing'] * 1e6:.3g}um" if "spacing" in p else "") + \
                  (f" cfl{p['cfl']}" if "cfl" in p else "") + (f" dt{p['dt']:g}" if "dt" in p else "")
            ax.annotate(tag.strip(), (p["wall_seconds"], p["error"]), fontsize=6, alpha=0.7,
                        xytext=(3, 3), textcoords="offset points")
        front = pareto(pts)
        if len(front) > 1:
            ax.step([p["wall_seconds"] for p in front], [p["error"] for p in front], where="post",
                    alpha=0.4)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time of the run [s] (compilation excluded)")
    ax.set_ylabel("relative error (0 drawn at 1e-16)")
    ax.set_title(name)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return True


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", default="two_mass,bar,sphere_elastic,sphere_jc")
    p.add_argument("--precisions", default="float32,float64")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--lammps", action=argparse.BooleanOptionalAction, default=True,
                   help="run LAMMPS SMD at the same resolutions for the elastic sphere")
    p.add_argument("--skip-lammps", action="store_true")
    p.add_argument("--lammps-ranks", type=int, default=2)
    p.add_argument("--sphere-spacings", default="6e-6,5e-6,4e-6,3.5e-6,2.5e-6",
                   help="jsph spacings [m] of the sphere cases")
    p.add_argument("--sphere-cfls", default="0.2,0.1", help="CFL numbers of the elastic sphere (jsph)")
    p.add_argument("--jc-cfls", default="0.2,0.1", help="CFL numbers of the Johnson-Cook sphere (jsph)")
    p.add_argument("--lammps-cfls", default="0.2,0.1")
    p.add_argument("--lammps-spacings", default="6e-6,5e-6,4e-6,3.5e-6,3e-6,2.5e-6",
                   help="LAMMPS SMD spacings [m] of the elastic sphere case")
    p.add_argument("--bar-spacings", default="13.333e-6,10e-6,8e-6,6.667e-6,5e-6")
    p.add_argument("--bar-cfls", default="0.4,0.2")
    p.add_argument("--bar-amplitude", type=float, default=2.0,
                   help="peak modal velocity [m/s] of the bar (strain = amplitude / c)")
    p.add_argument("--two-mass-dts", default="0.1,0.03,0.01,0.003,0.001")
    p.add_argument("--shared", default=None, metavar="NOTE")
    p.add_argument("--out", default=str(RESULTS / "accuracy.json"))
    args = p.parse_args(argv)
    # float32 first: float64 switches JAX's x64 mode on for the rest of the process.
    precisions = sorted([s for s in args.precisions.split(",") if s], key=lambda s: s != "float32")
    cases = [c for c in args.cases.split(",") if c]
    doc = {"benchmark": "jsph error against wall time", "issue": 7, "quick": args.quick,
           "machine": vs_lammps.machine_info(args.shared), "cases": {}}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    runners = {
        "two_mass": lambda prec, work, first: case_two_mass(args, [prec]),
        "bar": lambda prec, work, first: case_bar(args, [prec]),
        "sphere_elastic": lambda prec, work, first: case_sphere(
            "elastic", args, [prec], work, first and args.lammps and not args.skip_lammps),
        "sphere_jc": lambda prec, work, first: case_sphere("jc", args, [prec], work, False),
    }
    with tempfile.TemporaryDirectory(prefix="jsph_acc_") as tmp:
        work = pathlib.Path(tmp)
        # Precision outermost: float64 turns JAX's x64 mode on for the rest of the process, so
        # every float32 point runs before any float64 one.
        for ip, prec in enumerate(precisions):
            for c in cases:
                t0 = time.perf_counter()
                data = doc["cases"].setdefault(c, {"points": [], "seconds": 0.0})
                try:
                    if c not in runners:
                        raise ValueError(f"unknown case {c!r}")
                    new = runners[c](prec, work, ip == 0)
                    for k, v in new.items():
                        if isinstance(v, list):
                            data.setdefault(k, []).extend(v)
                        elif isinstance(v, dict) and isinstance(data.get(k), dict):
                            data[k].update(v)
                        else:
                            data[k] = v
                except Exception as e:  # noqa: BLE001
                    data.setdefault("failures", []).append({"precision": prec, **_fail(e)})
                data["seconds"] += time.perf_counter() - t0
                out.write_text(json.dumps(doc, indent=1, default=float) + "\n")  # partial results survive
        for c, data in doc["cases"].items():
            if c.startswith("sphere_"):
                try:
                    finish_sphere(c.split("_", 1)[1], data, args)
                except Exception as e:  # noqa: BLE001
                    data["finish_error"] = f"{type(e).__name__}: {e}"
            png = out.parent / f"{out.stem}_{c}.png"      # accuracy.json -> accuracy_<case>.png
            try:
                data["png"] = png.name if plot_case(c, data, png) else None
            except Exception as e:  # noqa: BLE001
                data["png"] = None
                data["plot_error"] = f"{type(e).__name__}: {e}"
    doc["machine"]["load_average_at_end"] = list(os.getloadavg())
    out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    print(f"wrote {out}")
    return doc


if __name__ == "__main__":
    main()
