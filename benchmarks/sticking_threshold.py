"""How large must G_c be for the sphere to stick? An energy budget of the Cold Spray sphere (§4).

    python benchmarks/sticking_threshold.py            # quick sphere (5 µm), 3 velocities x 5 G_c
    python benchmarks/sticking_threshold.py --spacing 2.5e-6 --target 75e-6 75e-6 33.4e-6

Why this exists: with the paper's G_c = 0.02 J/m^2 jsph's sphere never sticks (Table 3 quick).
A cohesive zone can hold the particle only if the adhesion energy it can absorb, G_c * S (S the
area of all links, Eq. 11), is at least the elastic energy that would otherwise throw the particle
back, i.e. the kinetic energy 1/2 m v_r^2 of the rebound without adhesion. For the paper's
particle (R = 12.5 µm, m = 2.2e-11 kg) and a contact of the size of the particle's cross-section
(S ~ pi R^2 = 4.9e-10 m^2), G_c = 0.02 J/m^2 stores 1e-11 J: enough to stop a rebound slower than
about 1 m/s, while the Johnson–Cook rebound is tens of m/s (1e-8 J). This script measures the
threshold directly: a vmapped sweep over velocities and G_c (one compile), reporting per run
whether it sticks, the rebound velocity, the adhesion energy consumed, and the energy ratio
R = (1/2 m v_r0^2) / (G_c S) with v_r0 the rebound at the smallest G_c.

Writes benchmarks/results/sticking_threshold.json.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from _common import write


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--velocities", type=float, nargs="+", default=[300.0, 600.0, 900.0])
    ap.add_argument("--gc", type=float, nargs="+", default=[0.02, 1.0, 5.0, 20.0, 100.0])
    ap.add_argument("--spacing", type=float, default=5e-6)
    ap.add_argument("--target", type=float, nargs=3, default=[40e-6, 40e-6, 20e-6])
    args = ap.parse_args()
    import jsph
    from jsph.runs import sweep as sw
    base = [f"discretization.spacing={args.spacing}",
            f"geometry.target_size=[{args.target[0]}, {args.target[1]}, {args.target[2]}]",
            # As recorded in results/sticking_threshold.json: sweeps could not re-reference when
            # it was run (they can now, per member; drop this line to use it).
            "numerics.rereference=false"]
    flat = jsph.load_scene("sphere", base)
    sim = jsph.build(flat)
    imp = sim.model.impactor
    m_imp = float(np.sum(np.asarray(sim.model.volume)[np.asarray(sim.model.body) == imp])
                  * flat["material.rho"])
    t0 = time.perf_counter()
    res = sw.sweep(flat, {"impact.velocity": args.velocities, "adhesion.G_c": args.gc})
    wall = time.perf_counter() - t0
    rows = []
    for r in res.runs:
        e = r["energy"]
        rows.append({"velocity": r["impact.velocity"], "G_c": r["adhesion.G_c"],
                     "sticks": r.get("sticks"), "stuck_fraction": r.get("stuck_fraction"),
                     "rebound_velocity": r.get("rebound_velocity"),
                     "adhesion_energy_consumed": r.get("adhesion_energy_consumed"),
                     "max_plastic_strain": r.get("max_plastic_strain"),
                     "balance_error": e.get("balance_error"), "error": r.get("error")})
    # Energy ratio per velocity: rebound kinetic energy at the smallest G_c over G_c * S, where
    # S is measured as (energy consumed)/G_c in the runs where every link broke.
    gmin = min(args.gc)
    for v in args.velocities:
        base_row = next(x for x in rows if x["velocity"] == v and x["G_c"] == gmin)
        ke0 = 0.5 * m_imp * base_row["rebound_velocity"] ** 2
        area = base_row["adhesion_energy_consumed"] / gmin if not base_row["sticks"] else None
        for x in rows:
            if x["velocity"] == v:
                x["rebound_energy_at_min_gc"] = ke0
                x["link_area"] = area
                x["energy_ratio"] = ke0 / (x["G_c"] * area) if area else None
    thresholds = {}
    for v in args.velocities:
        stuck = [x["G_c"] for x in rows if x["velocity"] == v and x["sticks"]]
        free = [x["G_c"] for x in rows if x["velocity"] == v and not x["sticks"]]
        thresholds[f"{v:g}"] = {"largest_not_sticking": max(free) if free else None,
                                "smallest_sticking": min(stuck) if stuck else None}
    for x in rows:
        print(x, flush=True)
    print(thresholds)
    print(write("sticking_threshold.json", {
        "scene": "sphere", "overrides": base, "particles": sim.model.n,
        "impactor_mass_kg": m_imp, "runs": rows, "threshold_G_c": thresholds,
        "wall_seconds": wall, "compile_seconds": res.compile_seconds,
        "load_average": os.getloadavg()}))


if __name__ == "__main__":
    main()
