"""Why the paper-resolution sphere fails above 900 m/s, and what the hourglass coefficient does
-> benchmarks/results/hourglass.json

Each case is the `sphere` scene at the paper's resolution (2.5 µm, 737 + 16,270 particles,
Johnson–Cook, re-referencing on) run to 0.35 µs through `driver.run(throw=False)`. After every
reference-configuration update the script records the closest neighbour pair of the new reference
(over the spacing), where it is, and the largest hourglass pair weight V_i V_j W_ij / |X_ij|^2
relative to the initial lattice's: that weight grows as the inverse square of a reference pair's
length, so a collapsing pair makes the hourglass term stiff.

Cases (name: velocity, G_C, scene keys):
    v1000_hg0.1            1000 m/s, G_C 0.05, the default numerics.hourglass = 0.1
    v1000_hg0.1_dt_half    the same with run.cfl = 0.1 (is it the time step?)
    v1000_hg0              no hourglass control
    v1000_hg0.3 / _hg1     numerics.hourglass = 0.3 and 1.0
    v100_hg0.1 / _hg0.3    100 m/s, G_C 0.02: what a stronger hourglass term does at the low end
    v1000_energy0.1 / 0.3, v100_energy0.1 / 0.3
                           the same with numerics.hourglass_form = "energy" (the conservative
                           hourglass force, sph.hourglass_energy_force)
    v100_hg0.1_5um, v100_energy0.1_5um, v100_hg0.1_3.5um, v100_energy0.1_3.5um
                           the two alpha = 0.1 forms at 100 m/s on coarser grids (the same
                           75 x 75 x 33.4 µm block): does their rebound gap close with the grid?
    v100_hg0.1_1.25um, v100_energy0.1_1.25um
                           the same on a finer grid (141,243 particles), stopped once the
                           particle has left the substrate

    python benchmarks/hourglass.py                  # all cases, about 45 min on 2 cores
    python benchmarks/hourglass.py --cases v100_hg0.3   # replaces that case in hourglass.json
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from _common import RESULTS, machine, write

ENERGY = 'numerics.hourglass_form="energy"'
SEPARATE = ["run.stop_when_separated=true", "run.chunk=250"]
CASES = {
    "v1000_energy0.1": (1000, 0.05, [ENERGY]),
    "v1000_energy0.3": (1000, 0.05, [ENERGY, "numerics.hourglass=0.3"]),
    "v100_energy0.1": (100, 0.02, [ENERGY]),
    "v100_energy0.3": (100, 0.02, [ENERGY, "numerics.hourglass=0.3"]),
    "v1000_hg0.1": (1000, 0.05, []),
    "v1000_hg0.1_dt_half": (1000, 0.05, ["run.cfl=0.1"]),
    "v1000_hg0": (1000, 0.05, ["numerics.hourglass=0"]),
    "v1000_hg0.3": (1000, 0.05, ["numerics.hourglass=0.3"]),
    "v1000_hg1": (1000, 0.05, ["numerics.hourglass=1.0"]),
    "v100_hg0.1": (100, 0.02, []),
    "v100_hg0.3": (100, 0.02, ["numerics.hourglass=0.3"]),
    # does the 100 m/s rebound of the two forms converge with the grid? (5 and 3.5 µm; 2.5 above)
    "v100_hg0.1_5um": (100, 0.02, ["discretization.spacing=5e-6"]),
    "v100_energy0.1_5um": (100, 0.02, [ENERGY, "discretization.spacing=5e-6"]),
    "v100_hg0.1_3.5um": (100, 0.02, ["discretization.spacing=3.5e-6"]),
    "v100_energy0.1_3.5um": (100, 0.02, [ENERGY, "discretization.spacing=3.5e-6"]),
    # and on a finer one (1.25 µm, about 8x the particles): stopped once the particle has left
    # the substrate (run.stop_when_separated), which leaves its rebound velocity as it is
    "v100_hg0.1_1.25um": (100, 0.02, ["discretization.spacing=1.25e-6", *SEPARATE]),
    "v100_energy0.1_1.25um": (100, 0.02, [ENERGY, "discretization.spacing=1.25e-6", *SEPARATE]),
}


def reference_stats(sim, hg0):
    """Closest reference pair (over the spacing), its particles and body, the hourglass weight's
    maximum over the initial lattice's."""
    m = sim.model
    X = np.asarray(m.X, np.float64)
    j, hg = np.asarray(m.pairs["j"]), np.asarray(m.pairs["hg"], np.float64)
    r = np.where(hg > 0, np.sqrt(np.sum((X[j] - X[None]) ** 2, axis=-1)), np.inf)
    k, i = np.unravel_index(np.argmin(r), r.shape)
    return {"update": int(sim.info.get("rereferences", 0)),
            "min_pair_over_spacing": float(r[k, i] / m.spacing),
            "pair": [int(i), int(j[k, i])], "body": int(np.asarray(m.body)[i]),
            "pairs_below_0.1_spacing": int(np.sum(r < 0.1 * m.spacing)) // 2,
            "max_hourglass_weight_over_initial": float(hg.max() / hg0)}


def run_case(name):
    import jsph
    from jsph.runs import driver
    v, gc, sets = CASES[name]
    sim = jsph.build(jsph.load_scene("sphere", [f"impact.velocity={v}", f"adhesion.G_c={gc}"] + sets))
    hg0 = float(np.asarray(sim.model.pairs["hg"]).max())
    updates = [reference_stats(sim, hg0)]
    t0 = time.perf_counter()
    r = driver.run(sim, progress="log", throw=False,
                   on_model=lambda s: updates.append(reference_stats(s, hg0)))
    s, e = r.summary, r.summary["energy"]
    return {"case": name, "velocity": v, "G_c": gc, "sets": sets, "error": s["error"],
            "steps": s["steps"], "simulated_time": s["simulated_time"], "dt": s["dt"],
            "balance_error": e["balance_error"], "initial_energy": e["initial"], "work": e["work"],
            "rebound_velocity": s["rebound_velocity"], "sticks": s.get("sticks"),
            "max_plastic_strain": s["max_plastic_strain"], "max_temperature": s["max_temperature"],
            "rereferences": s.get("rereferences", 0), "reference_updates": updates,
            "particles": s["particles"], "separated_at": s.get("separated_at"),
            "runtime_seconds": time.perf_counter() - t0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--out", default="hourglass.json")
    a = ap.parse_args(argv)
    # one file for the study: a run of some cases replaces those cases and keeps the others, each
    # case with the machine it ran on
    old = RESULTS / a.out
    kept = [c for c in (json.loads(old.read_text())["cases"] if old.exists() else [])
            if c["case"] not in a.cases]
    rows = []
    for name in a.cases:
        rows.append({**run_case(name), "machine": machine()})
        row = rows[-1]
        print(f"{name}: error={row['error']} balance={row['balance_error']:.4f} "
              f"hourglass work={row['work'].get('hourglass', 0.0):.3e} J "
              f"rebound={row['rebound_velocity']:.2f} closest pair="
              f"{min(u['min_pair_over_spacing'] for u in row['reference_updates']):.2e} spacing "
              f"{row['runtime_seconds']:.0f} s", flush=True)
        path = write(a.out, {"resolution": "paper (2.5 µm) unless a case sets discretization.spacing",
                             "t_end": 3.5e-7, "cases": kept + rows})
    print(path)


if __name__ == "__main__":
    main()
