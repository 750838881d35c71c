"""Stability of the sphere impact on stiff and extreme cases (issue 4) -> benchmarks/results/stability*.json

Cases (each a variant of the `sphere` scene: Johnson–Cook, adhesion G_c = 0.02, absorbing sides,
reference update on, 600 m/s unless stated):

    jc_1000_f32 / jc_1000_f64   1000 m/s to 0.35 µs, float32 and float64
    sigma_c_1600                 sigma_c = 1600 MPa (Dugdale cap), 600 m/s
    G_c_0.05                     G_c = 0.05 J/m^2, 600 m/s
    yield_x1000_20               yield stress x1000 (A and B): the elastic limit of Fig. 8, 20 m/s
    E_x10                        E x 10 (stiffer: the time step shrinks by sqrt(10)), 600 m/s
    mie_gruneisen_1000           1000 m/s with the Mie–Grüneisen pressure (Steinberg's Al)
    no_rereference_1000          1000 m/s, total-Lagrangian without the reference update

For each: finished or stopped with which error, energy balance error, largest interpenetration
(most negative pinball gap over the spacing), plastic strain / temperature maxima, reference
updates, runtime. Every run is a fresh process-level `driver.run(throw=False)`, so a failing case
is recorded, not fatal.

    python benchmarks/stability.py            # paper resolution (2.5 µm): long on 2 cores
    python benchmarks/stability.py --quick    # 5 µm spacing, smaller block: minutes
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from _common import write

CASES = {
    "jc_1000_f32": ["impact.velocity=1000", 'numerics.precision="float32"'],
    "jc_1000_f64": ["impact.velocity=1000", 'numerics.precision="float64"'],
    "sigma_c_1600": ["adhesion.sigma_c=1.6e9"],
    "G_c_0.05": ["adhesion.G_c=0.05"],
    "yield_x1000_20": ["material.A=148.4e9", "material.B=345.5e9", "impact.velocity=20"],
    "E_x10": ["material.E=700e9"],
    "mie_gruneisen_1000": ["impact.velocity=1000", 'material.eos="mie-gruneisen"'],
    "no_rereference_1000": ["impact.velocity=1000", "numerics.rereference=false"],
}
QUICK = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]"]


def run_case(name, sets, t_end):
    import jsph
    from jsph.runs import driver
    flat = jsph.load_scene("sphere", sets + [f"run.t_end={t_end}"])
    t0 = time.perf_counter()
    try:
        sim = jsph.build(flat)
        r = driver.run(sim, progress="log", throw=False)
    except Exception as e:      # a build/setup failure is a result too
        return {"case": name, "sets": sets, "finished": False, "error": f"{type(e).__name__}: {e}",
                "runtime_seconds": time.perf_counter() - t0}
    s = r.summary
    e = s["energy"]
    return {"case": name, "sets": sets, "finished": s["error"] is None and not s["interrupted"],
            "error": s["error"], "steps": s["steps"], "simulated_time": s["simulated_time"],
            "particles": s["particles"], "dt": s["dt"],
            "balance_error": e.get("balance_error"), "max_balance_error": e.get("max_balance_error"),
            "largest_interpenetration_over_spacing": -min(0.0, s.get("min_gap_over_spacing", 0.0)),
            "max_plastic_strain": s.get("max_plastic_strain"),
            "max_temperature": s.get("max_temperature"), "rereferences": s.get("rereferences", 0),
            "min_reference_pair_over_spacing": s.get("min_reference_pair_over_spacing"),
            "rebound_velocity": s.get("rebound_velocity"), "sticks": s.get("sticks"),
            "stuck_fraction": s.get("stuck_fraction"),
            "any_nan": bool(not np.all(np.isfinite(np.asarray(r.state.x)))),
            "energy": e, "runtime_seconds": time.perf_counter() - t0,
            "wall_seconds": s["wall_seconds"], "compile_seconds": s["compile_seconds"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="5 µm spacing and a 40x40x20 µm block")
    ap.add_argument("--cases", nargs="*", default=list(CASES), help=f"subset of {list(CASES)}")
    ap.add_argument("--t-end", type=float, default=3.5e-7)
    ap.add_argument("--out", default=None, help="JSON name under benchmarks/results/")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="scene key for every case (repeatable), e.g. numerics.hourglass=0.3")
    a = ap.parse_args(argv)
    base = (QUICK if a.quick else []) + list(a.sets)
    rows = []
    for name in a.cases:
        row = run_case(name, base + CASES[name], a.t_end)
        rows.append(row)
        print(f"{name:16s} finished={row['finished']} balance={row.get('balance_error')} "
              f"interpenetration={row.get('largest_interpenetration_over_spacing')} "
              f"p_max={row.get('max_plastic_strain')} T_max={row.get('max_temperature')} "
              f"rereferences={row.get('rereferences')} {row['runtime_seconds']:.0f}s "
              f"error={row.get('error')}", flush=True)
    out = a.out or ("stability_quick.json" if a.quick else "stability.json")
    path = write(out, {"resolution": "quick (5 µm)" if a.quick else "paper (2.5 µm)",
                       "t_end": a.t_end, "sets": list(a.sets), "cases": rows})
    print(path)


if __name__ == "__main__":
    main()
