"""Cost per step against particle count (issue 7, item 4): jsph's elastic step (SPH internal
force, hourglass, viscosity; contact off) on a box target of 1e3 .. 2e5 particles.

The scene is the built-in `sphere` with the impactor shrunk to R = 6.25 um (about 60 particles), no contact, no
adhesion, no absorbing boundary, elastic material, and the target box resized to reach each
particle count at the scene's 2.5 um HCP spacing. Each size runs `--steps` steps through the
host driver (`jsph.run`, one chunk, time series sampled once per chunk) after compilation; the
JSON records microseconds per step, nanoseconds per particle-step and the fitted exponent of
cost ~ N^p (p = 1 is linear), with a PNG.

    python benchmarks/scaling.py                   # 1e3 .. 2e5
    python benchmarks/scaling.py --quick           # 1e3 .. 3e4
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import time
import traceback

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import vs_lammps  # noqa: E402

RESULTS = HERE / "results"
SPACING = 2.5e-6


def box_for(n_target: int, spacing=SPACING):
    """Cube side [m] for about n_target HCP particles (volume per particle s^3 / sqrt 2)."""
    return spacing * (n_target / math.sqrt(2.0)) ** (1.0 / 3.0)


def one(n_target, steps, precision):
    import jsph
    a = box_for(n_target)
    ov = ["contact.enabled=false", "adhesion.enabled=false", "boundary.absorbing=false",
          "material.plastic=false", f"numerics.precision={precision}",
          f"discretization.spacing={SPACING!r}", "geometry.impactor_radius=6.25e-6",
          f"geometry.target_size=[{a!r}, {a!r}, {a!r}]", f"run.chunk={steps}",
          f"run.record_every={steps}", "impact.velocity=20.0"]
    flat = jsph.load_scene("sphere", ov)
    t0 = time.perf_counter()
    sim = jsph.build(flat)
    t_build = time.perf_counter() - t0
    flat2 = dict(flat)
    flat2["run.t_end"] = steps * float(sim.params["run.dt"]) * (1 - 1e-6)
    sim = jsph.build(flat2)
    res = jsph.run(sim, progress=False, throw=False)
    s = res.summary
    n = sim.model.n
    return {"particles": n, "steps": s["steps"], "wall_seconds": s["wall_seconds"],
            "compile_seconds": s["compile_seconds"], "build_seconds": t_build,
            "us_per_step": 1e6 * s["wall_seconds"] / max(1, s["steps"]),
            "ns_per_particle_step": 1e9 * s["wall_seconds"] / max(1, s["steps"] * n),
            "particle_steps_per_second": s["particle_steps_per_second"],
            "neighbor_capacity": int(sim.model.capacity), "precision": s["precision"],
            "terms": list(sim.model.terms), "error": s.get("error")}


def fit_exponent(points):
    pts = [(p["particles"], p["us_per_step"]) for p in points if p.get("ok")]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def plot(doc, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.2, 4.4))
    for prec, pts in doc["series"].items():
        ok = [p for p in pts if p.get("ok")]
        if ok:
            ax.loglog([p["particles"] for p in ok], [p["us_per_step"] for p in ok], "o-",
                      label=f"jsph {prec} (p = {doc['exponent'].get(prec, float('nan')):.2f})")
    ok = [p for pts in doc["series"].values() for p in pts if p.get("ok")]
    if ok:
        n0 = min(p["particles"] for p in ok)
        c0 = min(p["us_per_step"] for p in ok if p["particles"] == n0)
        ns = np.array([n0, max(p["particles"] for p in ok)])
        ax.loglog(ns, c0 * ns / n0, "k--", alpha=0.4, label="linear")
    ax.set_xlabel("particles")
    ax.set_ylabel("wall time per step [us]")
    ax.set_title("jsph elastic step (contact off), cost per step")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="1000,3000,10000,30000,100000,200000")
    p.add_argument("--precisions", default="float32,float64")
    p.add_argument("--work", type=float, default=4e6,
                   help="particle-steps per size (steps = work / N, at least --min-steps)")
    p.add_argument("--min-steps", type=int, default=10)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--shared", default=None, metavar="NOTE")
    p.add_argument("--out", default=str(RESULTS / "scaling.json"))
    a = p.parse_args(argv)
    if a.quick:
        a.sizes, a.work = "1000,3000,10000,30000", 1e6
    sizes = [int(float(s)) for s in a.sizes.split(",") if s]
    precisions = sorted([s for s in a.precisions.split(",") if s], key=lambda s: s != "float32")
    doc = {"benchmark": "jsph cost per step vs particle count (elastic step, contact off)", "issue": 7,
           "machine": vs_lammps.machine_info(a.shared), "spacing": SPACING, "series": {}, "exponent": {}}
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for prec in precisions:          # float32 first: float64 turns x64 on for the process
        pts = doc["series"].setdefault(prec, [])
        for n in sizes:
            steps = max(a.min_steps, int(a.work / n))
            try:
                r = one(n, steps, prec)
                r["ok"] = r["error"] is None
                r["requested_particles"] = n
            except Exception as e:  # noqa: BLE001
                r = {"requested_particles": n, "ok": False, "reason": f"{type(e).__name__}: {e}",
                     "traceback_tail": traceback.format_exc().strip().splitlines()[-4:]}
            pts.append(r)
            print(f"[scaling] {prec} N={r.get('particles', n)}: "
                  + (f"{r['us_per_step']:.4g} us/step, {r['particle_steps_per_second']:.4g} p-steps/s"
                     if r.get("ok") else f"FAILED {r.get('reason', r.get('error'))}"), flush=True)
            doc["exponent"][prec] = fit_exponent(pts)
            out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    doc["machine"]["load_average_at_end"] = list(os.getloadavg())
    try:
        plot(doc, out.with_suffix(".png"))
        doc["png"] = out.with_suffix(".png").name
    except Exception as e:  # noqa: BLE001
        doc["plot_error"] = f"{type(e).__name__}: {e}"
    out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    print(f"wrote {out}; exponents {doc['exponent']}")
    return doc


if __name__ == "__main__":
    main()
