"""Error against run time on the paper's sphere: a convergence study over spacing and time step.

    python benchmarks/convergence.py                 # every case missing from the result file
    python benchmarks/convergence.py --jobs 2        # two one-core workers side by side
    python benchmarks/convergence.py --report        # table, orders and plot from the file only
    python benchmarks/convergence.py --only space    # one group: space, time, variants, domain

Writes benchmarks/results/convergence.json (every run, the reference, the errors, the observed
orders and the cheapest setting for 1 %, 5 % and 10 % error) and convergence.png (error against
run time per quantity). Run time is the stepping time of a run (`wall_seconds`), compile
excluded: compiled programs are reused between cases of the same shape, so compile time says
more about the case order than about the setting. Cases already in the file are not run again, so the study can be built
up over several invocations; the file is rewritten after every case.

The runs: the Al sphere of the `sphere` scene, Johnson–Cook with adiabatic heating, contact, no
adhesion (the sticking outcome is a separate question: this is the mechanics it sits on), the
energy-form hourglass control, at 100, 500, 600 and 700 m/s, each run until the particle has
left the surface (`run.stop_when_separated`) or to 0.35 µs. The block is 50 x 50 x 25 µm with
absorbing sides and bottom instead of the scene's 75 x 75 x 33.4 µm, so that the 1.25 µm
reference (about 51,000 particles) fits the time of a session on two cores; the "domain" group
runs the scene's block at 2.5 µm beside it to measure what the smaller block changes.

Groups
- space: spacing 5, 3.5, 2.5, 1.75 µm at CFL 0.4;
- time: CFL 0.2 and 0.8 at 2.5 µm (0.4 is in "space");
- reference: 1.25 µm at CFL 0.4, whose step is that of 2.5 µm at CFL 0.2: finer in space than
  every other run and as fine in time as all but one;
- variants: 2.5 µm, CFL 0.4, with the Ganzenmüller hourglass form (every velocity) and with
  numerics.visc_alpha halved (500, 600 and 700 m/s): is the rebound collapse between 500 and
  600 m/s a property of one numerical setting, and what does the hourglass form cost?;
- domain: the scene's 75 x 75 x 33.4 µm block at 2.5 µm, CFL 0.4.

Quantities, each against the reference run at the same velocity: the rebound velocity relative
to the substrate patch (`rebound_velocity_relative`, jsph.physics.outcome), the peak accumulated
plastic strain p_max, the peak temperature rise T_max - T0 and the crater depth (`crater_depth`).
The error of a case is |q - q_ref| / |q_ref|, except for the rebound, whose error is taken relative
to the impact speed (|u - u_ref| / v0: a rebound that collapses to a few m/s would otherwise turn
a 1 m/s difference into 50 %). The observed order in space is the least-squares slope of
log(error) against log(spacing) over the "space" group; in time, the slope of the differences
between successive CFL factors at 2.5 µm (Richardson, no reference needed).
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

import numpy as np

from _common import RESULTS, write

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import paper_sphere as ps  # noqa: E402  (run_cells: one-core workers, partial file per case)

NAME = "convergence.json"
VELOCITIES = [100, 500, 600, 700]
BLOCK = "geometry.target_size=[50e-6, 50e-6, 25e-6]"
BASE = ['numerics.hourglass_form="energy"', "adhesion.enabled=false",
        "run.stop_when_separated=true", "run.t_end=3.5e-7"]
QUANTITIES = ("rebound", "p_max", "T_rise", "crater_depth")
LEVELS = (0.01, 0.05, 0.10)


def chunk(spacing: float, cfl: float) -> int:
    """Steps per chunk of the early stop: the same simulated time (about 19 ns) at every spacing
    and CFL factor (250 steps at 2.5 µm, CFL 0.2), so the separation test's window is fixed."""
    return max(50, round(250 * (0.2 / cfl) * (2.5e-6 / spacing)))


def case(group: str, v: int, spacing: float, cfl: float, extra=(), block=BLOCK) -> tuple:
    label = {"group": group, "velocity": v, "spacing": spacing, "cfl": cfl,
             "extra": list(extra), "block": block}
    sets = BASE + ([block] if block else []) + list(extra) + [
        f"impact.velocity={v}", f"discretization.spacing={spacing}", f"run.cfl={cfl}",
        f"run.chunk={chunk(spacing, cfl)}"]
    return label, sets


def cases() -> list[tuple]:
    out = []
    for v in VELOCITIES:
        for s in (5e-6, 3.5e-6, 2.5e-6, 1.75e-6):
            out.append(case("space", v, s, 0.4))
        for c in (0.2, 0.8):
            out.append(case("time", v, 2.5e-6, c))
        out.append(case("reference", v, 1.25e-6, 0.4))
        out.append(case("domain", v, 2.5e-6, 0.4, block=None))
        out.append(case("variants", v, 2.5e-6, 0.4, ['numerics.hourglass_form="ganzenmuller"']))
        if v >= 500:
            out.append(case("variants", v, 2.5e-6, 0.4, ["numerics.visc_alpha=0.25"]))
    # cheapest first (particles x steps ~ spacing^-4 / cfl; the scene's block ~2.2x the small
    # one), so that a study cut short has its cheap cases and a quick look comes early
    cost = lambda t: ((2.5e-6 / t[0]["spacing"]) ** 4 * (0.4 / t[0]["cfl"])
                      * (2.2 if t[0]["block"] is None else 1.0))
    return sorted(out, key=cost)


def key(label: dict) -> str:
    return json.dumps({k: label[k] for k in ("velocity", "spacing", "cfl", "extra", "block")},
                      sort_keys=True)


def run_row(label, sets):
    """One case: the quantities, run time and the run's health."""
    import time
    import jsph
    from jsph.runs import driver
    t0 = time.perf_counter()
    sim = jsph.build(jsph.load_scene("sphere", sets))
    r = driver.run(sim, progress="log", throw=False)
    s = r.summary
    T0 = float(sim.scene.get("material.T0", 300.0))
    return {**label, "particles": s.get("particles"), "steps": s.get("steps"),
            "dt": s.get("dt"), "simulated_time": s.get("simulated_time"),
            "wall_seconds": s.get("wall_seconds"), "compile_seconds": s.get("compile_seconds"),
            "runtime_seconds": time.perf_counter() - t0,
            "outcome": s.get("outcome"), "error": s.get("error"),
            "rebound": s.get("rebound_velocity_relative"),
            "p_max": s.get("max_plastic_strain"),
            "T_rise": (s.get("max_temperature") or T0) - T0,
            "crater_depth": s.get("crater_depth"),
            "balance_error": (s.get("energy") or {}).get("max_balance_error"),
            "contact_iterations_max": s.get("contact_iterations_max"),
            "contact_residual_max": s.get("contact_residual_max")}


def _cell(task):
    return run_row(*task)


def _err(q, row, ref):
    a, b = row.get(q), ref.get(q)
    if a is None or b is None or (isinstance(a, float) and math.isnan(a)):
        return None
    if q == "rebound":
        return abs(a - b) / row["velocity"]
    return abs(a - b) / abs(b) if b else None


def analyse(runs: list[dict]) -> dict:
    """Errors against the reference, observed orders, and the cheapest setting per error level."""
    refs = {r["velocity"]: r for r in runs if r["group"] == "reference" and not r.get("error")}
    for r in runs:
        ref = refs.get(r["velocity"])
        r["errors"] = ({q: _err(q, r, ref) for q in QUANTITIES}
                       if ref is not None and r is not ref else None)
    orders = {"space": {}, "time": {}}
    for q in QUANTITIES:
        # space: slope of log error against log spacing, every velocity pooled
        pts = [(math.log(r["spacing"]), math.log(r["errors"][q])) for r in runs
               if r["group"] == "space" and r["errors"] and r["errors"].get(q)]
        if len(pts) >= 3:
            x, y = np.array(pts).T
            orders["space"][q] = float(np.polyfit(x, y, 1)[0])
        # time: differences between successive CFL factors at 2.5 µm (Richardson)
        slopes = []
        for v in VELOCITIES:
            byc = {r["cfl"]: r.get(q) for r in runs if r["velocity"] == v and r["spacing"] == 2.5e-6
                   and r["group"] in ("space", "time") and r.get(q) is not None}
            cs = sorted(byc)
            d = [abs(byc[cs[k + 1]] - byc[cs[k]]) for k in range(len(cs) - 1)]
            for k in range(len(d) - 1):
                if d[k] > 0 and d[k + 1] > 0:
                    slopes.append(math.log(d[k + 1] / d[k]) / math.log(cs[k + 2] / cs[k + 1]))
        if slopes:
            orders["time"][q] = float(np.median(slopes))
    # settings (spacing, cfl) with their worst error over velocities and their mean run time
    settings = {}
    for r in runs:
        if r["group"] not in ("space", "time") or not r["errors"]:
            continue
        s = settings.setdefault((r["spacing"], r["cfl"]), {"errors": {q: [] for q in QUANTITIES},
                                                           "seconds": []})
        for q in QUANTITIES:
            if r["errors"].get(q) is not None:
                s["errors"][q].append(r["errors"][q])
        s["seconds"].append(r["wall_seconds"])
    table = []
    for (sp, c), s in sorted(settings.items()):
        table.append({"spacing": sp, "cfl": c, "seconds_mean": float(np.mean(s["seconds"])),
                      "velocities": len(s["seconds"]),
                      "worst_error": {q: (max(e) if e else None) for q, e in s["errors"].items()}})
    cheapest = {}
    for lev in LEVELS:
        cheapest[f"{lev:.0%}"] = {}
        for q in QUANTITIES + ("all",):
            ok = [t for t in table if all(
                (t["worst_error"][qq] is not None and t["worst_error"][qq] <= lev)
                for qq in (QUANTITIES if q == "all" else (q,)))]
            best = min(ok, key=lambda t: t["seconds_mean"]) if ok else None
            cheapest[f"{lev:.0%}"][q] = (None if best is None else
                                         {"spacing": best["spacing"], "cfl": best["cfl"],
                                          "seconds_mean": best["seconds_mean"]})
    return {"orders": orders, "settings": table, "cheapest": cheapest}


def plot(runs: list[dict], path: pathlib.Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(QUANTITIES), figsize=(4.2 * len(QUANTITIES), 3.8), sharex=True)
    names = {"rebound": "rebound (relative) / v0", "p_max": "p_max", "T_rise": "T_max - T0",
             "crater_depth": "crater depth"}
    marks = {"space": "o", "time": "s", "variants": "^", "domain": "D"}
    colours = dict(zip(VELOCITIES, ("C0", "C1", "C2", "C3")))
    for ax, q in zip(axes, QUANTITIES):
        for g, m in marks.items():
            for v in VELOCITIES:
                pts = sorted((r["wall_seconds"], r["errors"][q]) for r in runs
                             if r["group"] == g and r["velocity"] == v and r["errors"]
                             and r["errors"].get(q))
                if pts:
                    x, y = zip(*pts)
                    ax.plot(x, y, marker=m, ls="-" if g in ("space", "time") else "none",
                            color=colours[v], alpha=0.85,
                            label=f"{v} m/s" if (g == "space" and q == QUANTITIES[0]) else None)
        for lev in LEVELS:
            ax.axhline(lev, color="0.6", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"error in {names[q]}")
        ax.set_xlabel("run time [s], compile excluded")
    axes[0].set_ylabel("error against the 1.25 µm reference")
    axes[0].legend(fontsize=8, title="o spacing, □ CFL,\n△ variant, ◇ full block", title_fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=1, help="one-core worker processes side by side")
    ap.add_argument("--only", nargs="*", choices=("space", "time", "reference", "variants", "domain"))
    ap.add_argument("--velocities", type=int, nargs="*", default=VELOCITIES)
    ap.add_argument("--report", action="store_true", help="no runs: analyse and plot the file")
    a = ap.parse_args(argv)
    path = RESULTS / NAME
    prev = json.loads(path.read_text()) if path.exists() else {}
    old = prev.get("runs", [])
    done = {key(r): r for r in old}
    todo = [] if a.report else [t for t in cases() if key(t[0]) not in done
                                and (a.only is None or t[0]["group"] in a.only)
                                and t[0]["velocity"] in a.velocities]
    command = ("python benchmarks/convergence.py " + " ".join(argv if argv is not None else sys.argv[1:])
               if not a.report else prev.get("command", "python benchmarks/convergence.py"))

    def save(rows):
        done.update({key(r): r for r in rows})      # every case so far, old and new
        runs = list(done.values())
        out = {"command": command.strip(), "base": BASE, "block": BLOCK, "runs": runs,
               **analyse(runs)}
        write(NAME, out)
        plot(runs, RESULTS / "convergence.png")

    if todo:
        print(f"{len(todo)} cases to run", flush=True)
        ps._cell = _cell                # run_cells' worker: this study's row
        ps._report = lambda row: (print(f"{row['group']} v={row['velocity']} s={row['spacing']} "
                                        f"cfl={row['cfl']} {row['extra']}: rebound {row['rebound']} "
                                        f"p_max {row['p_max']} crater {row['crater_depth']} "
                                        f"{row['runtime_seconds']:.0f} s {row['error'] or ''}",
                                        flush=True) or row)
        ps.run_cells(todo, a.jobs, on_row=save)
    save([])


if __name__ == "__main__":
    main()
