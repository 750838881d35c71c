"""The elastic 20 m/s sphere (the case under Fig. 8 of Profizi et al. 2016) at the paper's
resolution: does a normal, frictionless impact of a symmetric body bounce straight?

    python benchmarks/elastic_sphere.py                     # both placements, 2.5 µm (minutes each)
    python benchmarks/elastic_sphere.py --quick             # 5 µm spacing, 40x40x20 µm block
    python benchmarks/elastic_sphere.py --cases centred     # one placement only

Each case is `jsph run sphere --set material.plastic=false --set adhesion.enabled=false --set
impact.velocity=20 --set run.t_end=2e-7` with `geometry.placement` = "centred" (both bodies
centred on the axis as the lattice cuts them) or "symmetric" (the impactor's centre of mass over a
3-fold hollow of the target's top layer). Recorded per case: the rebound vector (lab and relative
to the substrate beneath the impactor), the impactor's spin, its energy split (centre-of-mass
motion, rigid spin, the rest of its kinetic energy, stored strain energy, each over the initial
kinetic energy), the largest lateral centre-of-mass speed over the run, and the outcome.

References: by symmetry a lateral velocity and a spin of zero; Hunter (1957, J. Mech. Phys. Solids
5, 162-171, doi:10.1016/0022-5096(57)90002-9): an elastic sphere on a thick elastic block loses a
few per cent of its energy to waves at these speeds, so the normal rebound is near 19-20 m/s for
the continuum (the scene's artificial viscosity and absorbing boundary take their own share).

Output: benchmarks/results/elastic_sphere_20.json (_quick with --quick), with the machine, the
load average before and after each case and the commands.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from _common import write

BASE = ["material.plastic=false", "adhesion.enabled=false", "impact.velocity=20", "run.t_end=2e-7"]
QUICK = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]"]
FIELDS = ("outcome", "rebound_velocity", "rebound_velocity_relative", "rebound_vector",
          "rebound_vector_relative", "substrate_velocity", "impactor_spin",
          "impactor_kinetic_translational", "impactor_kinetic_rotational",
          "impactor_kinetic_other", "impactor_internal", "separating", "particles", "steps", "dt",
          "wall_seconds", "compile_seconds", "error")


def command(sets) -> str:
    return "jsph run sphere " + " ".join(f"--set '{s}'" for s in sets)


def run_case(sets) -> dict:
    import jsph
    from jsph.runs import driver
    load0 = os.getloadavg()
    sim = jsph.build(jsph.load_scene("sphere", sets))
    r = driver.run(sim, progress=False, throw=False)
    s = r.summary
    out = {k: s.get(k) for k in FIELDS}
    e0 = s["energy"]["initial"]
    ke = out["impactor_kinetic_translational"] + out["impactor_kinetic_other"]
    out["fractions_of_initial"] = {
        "impactor_kinetic": ke / e0,
        "impactor_kinetic_translational": out["impactor_kinetic_translational"] / e0,
        "impactor_kinetic_rotational": out["impactor_kinetic_rotational"] / e0,
        "impactor_kinetic_other": out["impactor_kinetic_other"] / e0,
        "impactor_internal": out["impactor_internal"] / e0,
        **{k: v / e0 for k, v in s["energy"].items()
           if k.startswith("dissipated_") or k == "absorbed"}}
    out["kinetic_in_com_fraction"] = out["impactor_kinetic_translational"] / ke
    v = np.asarray(r.series["com_velocity"])[:, 0, :-1]
    t = np.asarray(r.series["t"])
    lat = np.linalg.norm(v, axis=1)
    k = int(np.argmax(lat))
    out["lateral_speed_max"] = float(lat[k])
    out["lateral_speed_max_at"] = float(t[k])
    out["energy_balance_error"] = s["energy"]["balance_error"]
    out["load_average_before_after"] = [load0[0], os.getloadavg()[0]]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="5 µm spacing, 40x40x20 µm block")
    ap.add_argument("--cases", nargs="*", default=["centred", "symmetric"],
                    choices=("centred", "symmetric"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="extra scene settings for every case")
    args = ap.parse_args(argv)
    extra = (QUICK if args.quick else []) + args.set
    cases = {}
    for name in args.cases:
        sets = BASE + extra + [f'geometry.placement="{name}"']
        t0 = time.perf_counter()
        row = run_case(sets)
        row["command"] = command(sets)
        row["runtime_seconds"] = time.perf_counter() - t0
        cases[name] = row
        print(name, {k: row[k] for k in ("rebound_vector", "rebound_vector_relative",
                                          "impactor_spin", "kinetic_in_com_fraction", "outcome")},
              flush=True)
    suffix = "_quick" if args.quick else ""
    path = write(f"elastic_sphere_20{suffix}.json", {
        "resolution": "5 µm (quick)" if args.quick else "paper (2.5 µm)", "sets": extra,
        "cases": cases,
        "references": {"lateral_velocity": 0.0, "spin": 0.0,
                       "normal_rebound_hunter_1957": "19-20 m/s (a few % of the energy in waves)"}})
    print(path)


if __name__ == "__main__":
    main()
