"""Contact solve convergence on the paper's sphere: sweeps per step and steps left above the
tolerance, for each solver (contact.solver) with and without the warm start.

    python benchmarks/contact_solve.py            # 600 and 1000 m/s, 60 ns, the scene's settings
    python benchmarks/contact_solve.py --quick    # 5 µm spacing

Writes benchmarks/results/contact_solve.json (contact_solve_quick.json with --quick): per case
the sweep count (mean and max over the steps), the largest final residual, the number of steps
that stopped above contact.tolerance (contact_unconverged_steps), the step's wall time and the
rebound velocity, so that a change of solver is seen not to change the physics.
"""
from __future__ import annotations

import argparse
import time

from _common import write

VARIANTS = [("jacobi", False), ("jacobi", True), ("accelerated", False), ("accelerated", True)]
FIELDS = ("contact_iterations_mean", "contact_iterations_max", "contact_residual_max",
          "contact_unconverged_steps", "steps", "wall_seconds", "rebound_velocity_relative",
          "max_plastic_strain", "error")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--velocities", type=float, nargs="*", default=[600.0, 1000.0])
    ap.add_argument("--t-end", type=float, default=6e-8)
    a = ap.parse_args(argv)
    import jsph
    from jsph.runs import driver
    base = [f"run.t_end={a.t_end}"] + (
        ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]"]
        if a.quick else [])
    rows = []
    for v in a.velocities:
        for solver, warm in VARIANTS:
            sets = base + [f"impact.velocity={v}", f'contact.solver="{solver}"',
                           f"contact.warm_start={'true' if warm else 'false'}"]
            t0 = time.perf_counter()
            r = driver.run(jsph.build(jsph.load_scene("sphere", sets)), progress=None, throw=False)
            row = {"velocity": v, "solver": solver, "warm_start": warm,
                   **{k: r.summary.get(k) for k in FIELDS},
                   "runtime_seconds": time.perf_counter() - t0}
            rows.append(row)
            print({k: row[k] for k in ("velocity", "solver", "warm_start",
                                       "contact_iterations_mean", "contact_iterations_max",
                                       "contact_residual_max", "contact_unconverged_steps",
                                       "wall_seconds")}, flush=True)
    cmd = "python benchmarks/contact_solve.py" + (" --quick" if a.quick else "")
    path = write("contact_solve_quick.json" if a.quick else "contact_solve.json",
                 {"command": cmd, "sets": base, "tolerance": 1e-6, "cases": rows})
    print(path)


if __name__ == "__main__":
    main()
