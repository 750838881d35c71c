"""Time-step error against run time on the paper's sphere (§4, Table 3 protocol).

    python benchmarks/time_step.py                       # 4 velocities x 6 CFL factors, 2 workers
    python benchmarks/time_step.py --velocities 700 --cfl 0.1 0.4

The time step of an impact run is run.cfl x min(spacing, 0.85 h) / (c_L + v)
(jsph.scenes.build.choose_dt; the measured central-difference limit of the lattice is 1.22x that
bound at h = 1.2 spacing). The default factor 0.2 was chosen for stability, not from a measured
error. This script runs the same Table 3 cells (Johnson–Cook with heating, G_C = 0.02, no sigma_c
cap, re-referencing, to 0.35 µs, the energy-form hourglass control that finishes all 80 cells) at
several factors and reports each outcome's difference from the smallest factor, beside the run
time, so that the step of `paper_sphere.py` can be chosen from numbers.

The reference is jsph itself at the smallest factor (a self-convergence study: it measures the
time-discretisation error, not the distance to the paper or to the continuum). The spatial error
for comparison is in results/hourglass.json (the 100 m/s rebound moves by 23 % between
the 2.5 and 1.25 µm grids with this hourglass form).

Errors, each against the reference run of the same velocity:
- rebound: |v_r - v_r,ref| / v_impact (the rebound is near zero from 600 m/s: the particle has not
  left at 0.35 µs, so the difference is normalised by the impact velocity, not by itself);
- p_max, and T_max - T0: relative;
- stuck fraction at the end (Table 3's outcome) and its largest value during the run.

Output: results/time_step.json and results/time_step.png (error against run time).
Early stop as in paper_sphere.py, with a chunk of the same simulated time (250 steps at CFL 0.2).
"""
from __future__ import annotations

import argparse
import time

from _common import RESULTS, write
from paper_sphere import check_sets, chunk_for, run_cells, scene_value


def errors(row, ref):
    v, T0 = row["velocity"], scene_value("material.T0")
    return {"rebound_over_impact": abs(row["rebound_velocity"] - ref["rebound_velocity"]) / v,
           "p_max": abs(row["max_plastic_strain"] / ref["max_plastic_strain"] - 1.0),
           "T_rise": abs((row["max_temperature"] - T0) / (ref["max_temperature"] - T0) - 1.0),
           "stuck_fraction": abs((row["stuck_fraction"] or 0.0) - (ref["stuck_fraction"] or 0.0)),
           "stuck_nodes_max": row["stuck_nodes_max"] - ref["stuck_nodes_max"]}


def plot(rows, path):
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for key, ax, title in [("rebound_over_impact", axes[0], "|Δ rebound| / impact velocity"),
                           ("p_max", axes[1], "relative Δ max plastic strain"),
                           ("T_rise", axes[2], "relative Δ (T_max − T0)")]:
        for v in sorted({r["velocity"] for r in rows}):
            rs = sorted((r for r in rows if r["velocity"] == v and r["errors"] is not None
                         and r["cfl"] != min(q["cfl"] for q in rows if q["velocity"] == v)),
                        key=lambda r: r["cfl"])
            if not rs:
                continue
            x = [r["runtime_seconds"] for r in rs]
            y = [max(r["errors"][key], 1e-7) for r in rs]
            ax.loglog(x, y, "o-", label=f"{v} m/s")
            for r, xi, yi in zip(rs, x, y):
                ax.annotate(f"{r['cfl']:g}", (xi, yi), textcoords="offset points", xytext=(3, 3), fontsize=7)
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.FuncFormatter(
            lambda v, _: f"{v:g}" if v in (20, 30, 50, 200, 300) else ""))
        ax.set_xlabel("run time on one core, two runs side by side [s]")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Sphere, paper resolution, G_C = 0.02: difference from the smallest CFL factor "
                 "(labels: run.cfl)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--velocities", type=float, nargs="+", default=[100, 500, 700, 1000])
    ap.add_argument("--cfl", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    ap.add_argument("--gc", type=float, default=0.02)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--set", dest="sets", action="append", default=['numerics.hourglass_form="energy"'],
                    metavar="KEY=VALUE", help="scene key for every run (repeatable)")
    ap.add_argument("--tag", default="")
    a = ap.parse_args(argv)
    for cfl in a.cfl:   # a bad factor or --set names its key and range here, before any run
        check_sets("time_step.py", list(a.sets) + [f"run.cfl={cfl}"])
    tasks = []
    for v in a.velocities:
        for cfl in a.cfl:
            sets = list(a.sets) + [f"impact.velocity={v:g}", f"adhesion.G_c={a.gc}", "run.t_end=3.5e-7",
                                   f"run.cfl={cfl}", "run.stop_when_separated=true",
                                   f"run.chunk={chunk_for(cfl)}"]
            tasks.append(({"velocity": v, "G_c": a.gc, "cfl": cfl}, sets))
    t0 = time.perf_counter()
    rows = run_cells(tasks, a.jobs)
    wall = time.perf_counter() - t0
    for v in a.velocities:
        group = [r for r in rows if r["velocity"] == v]
        ref = min(group, key=lambda r: r["cfl"])
        for r in group:
            ok = r["error"] is None and ref["error"] is None
            r["errors"] = errors(r, ref) if ok else None
            r["reference_cfl"] = ref["cfl"]
    suffix = f"_{a.tag}" if a.tag else ""
    png = RESULTS / f"time_step{suffix}.png"
    plot(rows, png)
    out = write(f"time_step{suffix}.json", {"sets": list(a.sets), "cfl": a.cfl, "rows": rows,
                                             "wall_seconds": wall, "jobs": a.jobs, "figure": png.name})
    for r in rows:
        e = r["errors"] or {}
        print(f"v={r['velocity']:g} cfl={r['cfl']:g}: {r['steps']} steps {r['runtime_seconds']:.0f} s "
              f"rebound {r['rebound_velocity']:.3f} p_max {r['max_plastic_strain']:.4f} "
              f"T_max {r['max_temperature']:.1f} stuck {r['stuck_fraction']} "
              + " ".join(f"{k}={val:.2e}" for k, val in e.items()), flush=True)
    print(out, png)


if __name__ == "__main__":
    main()
