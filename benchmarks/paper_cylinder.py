"""The six cylinder cases of Profizi et al. 2016 §3.3 (Figs. 4–6): x1, x10, x100 with and without
adhesion, at the paper's resolution (HCP, spacing 2.5 um = two SPH radii of 1.25 um: 591 + 2499
particles vs the paper's 618 + 2526) and time step
(7e-12 s x scale, 20 000 steps), elastic aluminium, G_c = 0.02 J/m^2, no sigma_c cap.

Writes benchmarks/results/paper_cylinder.json (per case: rebound velocity, stuck fractions,
consumed adhesion fractions, runtimes, device, down-sampled time series) and three PNGs:
fig4 (adhesion energy available), fig5 (mean gap over linked pairs), fig6 (energies per body).

    python benchmarks/paper_cylinder.py            # paper resolution (long on a CPU)
    python benchmarks/paper_cylinder.py --quick    # 5 um, auto dt, 4e-8 s x scale: a smoke run
    python benchmarks/paper_cylinder.py --auto-dt  # paper resolution and duration, dt = 0.2 CFL

What the paper reports: no adhesion, all sizes rebound at 12 m/s; with adhesion x1 and x10 stay
stuck having consumed 5.5 % and 55 % of the available adhesion energy after 20 000 steps, x100
separates at 1.64 m/s.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

from _common import machine

PAPER = {"rebound_no_adhesion": 12.0, "consumed_fraction": {"1": 0.055, "10": 0.55},
         "rebound_x100_adhesion": 1.64, "sticks": {"1": True, "10": True, "100": False}}


def case_overrides(scale, adhesion, quick, precision, auto_dt=False, steps=20000):
    sets = [("geometry.scale", scale), ("adhesion.enabled", adhesion),
            ("numerics.precision", precision)]
    if auto_dt:      # paper resolution and simulated time, dt = 0.2 x CFL (12x the paper's)
        sets += [("discretization.spacing", 2.5e-6), ("run.dt", 0.0),
                 ("run.t_end", 20000 * 7e-12 * scale), ("geometry.gap", 0.02)]
    elif quick:
        sets += [("discretization.spacing", 5e-6), ("geometry.gap", 0.01),
                 ("run.t_end", 4e-8 * scale)]
    else:
        sets += [("discretization.spacing", 2.5e-6), ("run.dt", 7e-12 * scale),
                 ("run.force_dt", True), ("run.t_end", steps * 7e-12 * scale),
                 ("geometry.gap", 0.02)]
    return sets


def run_case(scale, adhesion, quick, precision, every, auto_dt=False, steps=20000, sets=()):
    import jsph
    from jsph.runs import driver
    flat = jsph.load_scene("cylinder", case_overrides(scale, adhesion, quick, precision, auto_dt, steps)
                           + [("run.record_every", every), ("run.chunk", 50 * every)] + list(sets))
    sim = jsph.build(flat)
    t0 = time.perf_counter()
    res = driver.run(sim, progress=sys.stderr.isatty(), throw=False)
    wall = time.perf_counter() - t0
    s = res.summary
    ser = res.series
    keys = ("rebound_velocity", "stuck_fraction", "stuck_fraction_of_max", "sticks",
            "adhesion_energy_consumed", "adhesion_energy_available", "adhesion_energy_formed",
            "adhesion_energy_consumed_fraction", "adhesion_hidden_dissipation",
            "min_gap_over_spacing", "contact_residual_max",
            "contact_iterations_max", "steps", "dt", "particles", "particles_by_body",
            "wall_seconds", "compile_seconds", "particle_steps_per_second", "device", "error",
            "precision")
    out = {k: s.get(k) for k in keys}
    out["total_seconds"] = wall
    out["energy"] = s["energy"]
    out["series"] = {
        "step": np.asarray(ser["step"]).tolist(),
        "t": np.asarray(ser["t"]).tolist(),
        "impactor_velocity": np.asarray(ser["com_velocity"])[:, 0, -1].tolist(),
        "kinetic": np.asarray(ser["kinetic"]).tolist(),
        "internal": np.asarray(ser["internal"]).tolist(),
        "adhesion_available": np.asarray(ser["adhesion_available"]).tolist(),
        "adhesion_consumed": np.asarray(ser["adhesion_consumed"]).tolist(),
        "adhesion_formed": np.asarray(ser["adhesion_formed"]).tolist(),
        "mean_gap": np.asarray(ser["mean_gap"]).tolist(),
        "stuck_nodes": np.asarray(ser["stuck_nodes"]).tolist()}
    print(f"x{scale:g} adhesion={adhesion}: rebound {out['rebound_velocity']:.3f} m/s, "
          f"stuck {out['stuck_fraction']:.3f}, consumed {out['adhesion_energy_consumed_fraction']:.3f}, "
          f"{out['steps']} steps in {wall:.1f} s, error {out['error']}", flush=True)
    return out


def plots(results, outdir, tag):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    adh = {k: v for k, v in results.items() if v["adhesion"]}
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, r in adh.items():
        s = r["series"]
        ax.plot(s["step"], np.asarray(s["adhesion_available"]) / max(max(s["adhesion_formed"]), 1e-300),
                label=f"x{r['scale']:g}")
    ax.set_xlabel("step"); ax.set_ylabel("available / formed adhesion energy")
    ax.set_title("Fig. 4 style: adhesion energy available"); ax.legend()
    fig.tight_layout(); fig.savefig(outdir / f"paper_cylinder{tag}_fig4.png", dpi=120); plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for k, r in adh.items():
        s = r["series"]
        ax.plot(s["step"], np.asarray(s["mean_gap"]) / (r["scale"] * r["spacing"]), label=f"x{r['scale']:g}")
    ax.set_xlabel("step"); ax.set_ylabel("mean gap over linked pairs / spacing")
    ax.set_title("Fig. 5 style: mean gap"); ax.legend()
    fig.tight_layout(); fig.savefig(outdir / f"paper_cylinder{tag}_fig5.png", dpi=120); plt.close(fig)

    sel = [r for r in results.values() if r["scale"] in (10.0, 100.0)]
    fig, axes = plt.subplots(1, max(len(sel), 1), figsize=(4 * max(len(sel), 1), 3.6), squeeze=False)
    for ax, r in zip(axes[0], sel):
        s = r["series"]
        ke, ie = np.asarray(s["kinetic"]), np.asarray(s["internal"])
        e0 = ke[0].sum()
        for b, name in ((0, "impactor"), (1, "target")):
            ax.plot(s["step"], ke[:, b] / e0, label=f"kinetic {name}")
            ax.plot(s["step"], ie[:, b] / e0, "--", label=f"internal {name}")
        ax.set_title(f"x{r['scale']:g} {'with' if r['adhesion'] else 'without'} adhesion", fontsize=9)
        ax.set_xlabel("step")
    axes[0][0].set_ylabel("energy / initial kinetic"); axes[0][0].legend(fontsize=7)
    fig.tight_layout(); fig.savefig(outdir / f"paper_cylinder{tag}_fig6.png", dpi=120); plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="5 um, auto dt, short runs (smoke test)")
    ap.add_argument("--auto-dt", action="store_true",
                    help="paper resolution and duration with dt = 0.2 x CFL instead of 7e-12 s")
    ap.add_argument("--steps", type=int, default=20000,
                    help="paper mode: number of 7e-12 x scale steps (the paper ran 20000)")
    ap.add_argument("--precision", default="float64", choices=("float32", "float64"))
    ap.add_argument("--scales", default="1,10,100")
    ap.add_argument("--adhesion", default="0,1", help="which of without (0) / with (1) adhesion")
    ap.add_argument("--every", type=int, default=0, help="record every N steps (0: auto)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="scene overrides for every case, e.g. adhesion.work=gap")
    ap.add_argument("--tag", default="", help="appended to the output file names")
    args = ap.parse_args(argv)
    outdir = pathlib.Path(__file__).parent / "results"
    outdir.mkdir(parents=True, exist_ok=True)
    tag = "_quick" if args.quick else ("_autodt" if args.auto_dt else
                                       ("" if args.steps == 20000 else f"_{args.steps}steps"))
    tag += args.tag
    out = pathlib.Path(args.out) if args.out else outdir / f"paper_cylinder{tag}.json"
    every = args.every or (1 if args.quick else (2 if args.auto_dt else 20))
    results = {}
    for scale in [float(s) for s in args.scales.split(",")]:
        for adhesion in [a == "1" for a in args.adhesion.split(",")]:
            r = run_case(scale, adhesion, args.quick, args.precision, every, args.auto_dt, args.steps,
                         args.sets)
            r.update(scale=scale, adhesion=adhesion,
                     spacing=5e-6 if args.quick and not args.auto_dt else 2.5e-6)
            results[f"x{scale:g}_{'adhesion' if adhesion else 'free'}"] = r
            tmp = f"{out}.tmp"
            with open(tmp, "w") as f:
                json.dump({"machine": machine(), "paper": PAPER, "quick": args.quick, "sets": args.sets,
                           "command": " ".join(["python benchmarks/paper_cylinder.py"] + sys.argv[1:]),
                           "cases": results}, f, default=float)
            os.replace(tmp, out)
    plots(results, outdir, tag)
    print(json.dumps({k: {kk: v[kk] for kk in ("rebound_velocity", "stuck_fraction", "sticks",
                                               "adhesion_energy_consumed_fraction", "wall_seconds")}
                      for k, v in results.items()}, indent=1, default=float))


if __name__ == "__main__":
    main()
