"""The Cold Spray sphere study of Profizi et al. (2016), §4: Table 3, Fig. 8 and Figs. 9–11.

    python benchmarks/paper_sphere.py                      # paper resolution: 80 + 32 runs (hours here)
    python benchmarks/paper_sphere.py --quick              # 5 µm spacing, 40x40x20 µm block
    python benchmarks/paper_sphere.py --quick --only table3 --velocities 300 600 900 --gc 0.02 0.05
    python benchmarks/paper_sphere.py --sweep              # Table 3 as vmapped sweeps
    (jsph.runs.sweep) python benchmarks/paper_sphere.py --combine A.json B.json --tag all   # one
    Table 3, no runs

Outputs under benchmarks/results/, paper_sphere<suffix>.json with suffix _quick (--quick) and
_<tag> (--tag); a figure is paper_sphere_<part><suffix>.png, or paper_sphere<suffix>.png when the
tag starts with the part's name:
- the JSON: every run's summary fields (outcome, stuck fractions, sticks and sticks_paper, the
  stuck_nodes series as its change points `stuck_nodes_steps`, rebound velocity in the lab and
  relative to the substrate, maxima of plastic strain and temperature, energy parts, runtime),
  the paper's Table 3 and the agreement;
- table3: Table 3 as a heatmap beside the paper's;
- fig8: rebound velocity / impact velocity against sigma_c (elastic, 20 m/s, yield x1000 as in
  the paper), built-in base and absorbing boundaries;
- shapes: deformed shapes (slice |y| < spacing) at 300, 600, 700 m/s, G_c = 0.02, coloured by
  accumulated plastic strain, von Mises stress and temperature (Figs. 9–11).

The committed results (docs/validation.md gives each command): paper_sphere_table3.json (--tag
table3), paper_sphere_table3_default_hourglass.json (--combine of the default-hourglass columns),
paper_sphere_fig8.json (--tag fig8), paper_sphere_paper_dt.json (--tag paper_dt).

Table 3 protocol (§4.4): Johnson–Cook with adiabatic heating, no sigma_c cap, run to 0.35 µs; the
percentage is the share of the impactor's nodes still in an active link at the end; "sticks" when
it exceeds 1 %. Sequential runs use the host driver, `--sweep` vmaps each G_c row over the
velocities (one compile, `jsph.runs.sweep`); both with the reference-configuration update (in the
sweep each member re-references on its own).

Sequential runs stop once the particle has flown off the substrate (`run.stop_when_separated`:
no contact impulse and no link for a whole chunk of 250 steps at CFL 0.2, the same simulated time
at another --cfl, the gap grown over it and above a quarter spacing), recorded as `separated_at`:
from then on the particle is a free body, so its rebound velocity and stuck fraction are those of
the full 0.35 µs. `--full-length` runs every case to the end.
"""
from __future__ import annotations

import argparse
import functools
import os
import pathlib
import time

import numpy as np

from _common import RESULTS, write

VELOCITIES = [100, 200, 300, 400, 500, 600, 700, 800, 900, 1000]
GC = [0.002, 0.01, 0.015, 0.017, 0.018, 0.019, 0.020, 0.05]
# Table 3 of the paper: % of stuck SPH nodes, rows = velocity, columns = G_c (above).
PAPER_TABLE3 = np.array([
    [0, 0, 0, 0, 0, 0, 0, 5], [0, 0, 0, 0, 0, 0, 0, 19], [0, 0, 0, 0, 0, 0, 0, 19],
    [0, 0, 0, 4, 1, 7, 12, 47], [0, 0, 1, 1, 3, 3, 6, 37], [0, 1, 6, 14, 19, 20, 24, 51],
    [0, 0, 0, 0, 0, 0, 0, 48], [0, 0, 0, 0, 0, 9, 9, 40], [0, 11, 21, 21, 21, 22, 22, 36],
    [18, 23, 31, 31, 31, 31, 31, 38]], float)
SIGMA_C = [100e6, 200e6, 300e6, 400e6, 500e6, 600e6, 700e6, 800e6, 900e6, 1000e6, 1100e6, 1200e6,
           1300e6, 1400e6, 1500e6, 1600e6]
# a run's outcome (jsph.physics.outcome) as marked in a Table 3 cell
OUTCOME_MARK = {"stick": "S", "bounce": "B", "not_separated": "N"}
QUICK = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]"]
KEEP = ("outcome", "stuck_fraction", "stuck_fraction_of_max", "sticks", "sticks_paper",
        "stuck_nodes_end", "stuck_nodes_max",
        "rebound_velocity", "rebound_velocity_relative", "rebound_vector", "impactor_spin", "max_plastic_strain", "max_temperature", "max_von_mises",
        "rereferences", "error", "steps", "wall_seconds", "compile_seconds", "min_gap_over_spacing",
        "adhesion_energy_consumed", "separated_at", "simulated_time",
        "contact_unconverged_steps", "contact_residual_max", "contact_iterations_max")


@functools.lru_cache(maxsize=None)
def scene_value(key):
    """The sphere scene's own value of `key` (jsph/scenes/sphere.toml)."""
    import jsph
    return jsph.load_scene("sphere", [])[key]


def check_sets(prog: str, sets) -> None:
    """Stop with the scene's message (key, value, allowed range; exit 1) if the sphere scene
    rejects `sets`: before any worker starts or any file is written."""
    import jsph
    try:
        jsph.load_scene("sphere", list(sets))
    except jsph.SceneError as e:
        raise SystemExit(f"{prog}: {e}")


def chunk_for(cfl: float | None) -> int:
    """Steps per chunk of the early stop: 250 at CFL 0.2 (about 19 ns at the paper's grid), the
    same simulated time at another factor (None: the scene's), so that the separation criterion's
    window does not shrink or grow with the step."""
    return max(50, round(250 * 0.2 / (cfl or scene_value("run.cfl"))))


def stuck_steps(n, t) -> list:
    """The summary's stuck_nodes series (one value per record) as its change points [[t, n], ...]:
    the count at any end time t' is the n of the last point with t <= t' (Table 3 read at 35 ns
    or 0.35 µs), at a few hundred bytes per run instead of one line per step."""
    out = []
    for ti, ni in zip(t or (), n or ()):
        if not out or ni != out[-1][1]:
            out.append([ti, ni])
    return out


def _row(s):
    out = {k: s.get(k) for k in KEEP}
    out["stuck_nodes_steps"] = stuck_steps(s.get("stuck_nodes"), s.get("stuck_nodes_t"))
    out["energy"] = s.get("energy")
    return out


def run_one(sets):
    import jsph
    from jsph.runs import driver
    sim = jsph.build(jsph.load_scene("sphere", sets))
    r = driver.run(sim, progress="log", throw=False)
    return r


def _pin(cores):
    """Pool initializer: this worker runs on one core of its own (the parent hands them out), so
    that its XLA thread pool and the native loops use that core alone."""
    os.sched_setaffinity(0, {cores.get()})


def _run(label, sets):
    """One case: (its row for the JSON, the driver's Result)."""
    t0 = time.perf_counter()
    r = run_one(sets)
    return {**label, **_row(r.summary), "runtime_seconds": time.perf_counter() - t0,
            "core": sorted(os.sched_getaffinity(0))}, r


def _cell(task):
    return _run(*task)[0]          # what a worker sends back: the row, not the Result


def run_cells(tasks, jobs, on_row=None):
    """Rows of _cell(task) in task order. jobs > 1: that many worker processes, each pinned to
    one core and running whole cases one after another (on this 2-core machine two one-core runs
    side by side do more per second than one run over two cores: its threads meet at hundreds of
    barriers per step). Largest velocity first, so the long runs do not end up last.
    on_row(rows done so far) after every case: a partial file survives a run cut short."""
    on_row = on_row or (lambda rows: None)
    if jobs <= 1:
        rows = []
        for t in tasks:
            rows.append(_report(_cell(t)))
            on_row(rows)
        return rows
    import multiprocessing as mp
    ctx = mp.get_context("spawn")              # no fork after JAX has started threads
    cores = ctx.Manager().Queue()
    for c in sorted(os.sched_getaffinity(0))[:jobs]:
        cores.put(c)
    order = sorted(range(len(tasks)), key=lambda k: -tasks[k][0].get("velocity", 0))
    rows = [None] * len(tasks)
    with ctx.Pool(jobs, initializer=_pin, initargs=(cores,), maxtasksperchild=None) as pool:
        for k, row in zip(order, pool.imap(_cell, [tasks[k] for k in order])):
            rows[k] = _report(row)
            on_row([r for r in rows if r is not None])
    return rows


def _report(row):
    if "sigma_c" in row:
        print(f"sigma_c={row['sigma_c'] / 1e6:.0f} MPa absorbing={row['absorbing']}: rebound/impact "
              f"{row['rebound_velocity'] / 20.0:.3f} error={row['error']}", flush=True)
    else:
        print(f"v={row['velocity']} G_c={row['G_c']}: {row.get('outcome')}, stuck "
              f"{100 * (row['stuck_fraction'] or 0):.1f}% sticks={row['sticks']} "
              f"sticks_paper={row.get('sticks_paper')} p_max={row['max_plastic_strain']} T_max={row['max_temperature']} "
              f"balance={(row['energy'] or {}).get('balance_error')} error={row['error']} "
              f"{row['runtime_seconds']:.0f} s", flush=True)
    return row


def table3(base, velocities, gcs, use_sweep, t_end, keep_states, jobs=1, on_row=None):
    rows, states = [], {}
    if use_sweep:
        import jsph
        from jsph.runs import sweep as sw
        for gc in gcs:
            flat = jsph.load_scene("sphere", base + [f"adhesion.G_c={gc}", f"run.t_end={t_end}"])
            res = sw.sweep(flat, {"impact.velocity": [float(v) for v in velocities]})
            for run in res.runs:
                rows.append({"velocity": run["impact.velocity"], "G_c": gc, **_row(run)})
        return rows, states
    sets = lambda v, gc: base + [f"impact.velocity={v}", f"adhesion.G_c={gc}", f"run.t_end={t_end}"]
    cells = [(v, gc) for v in velocities for gc in gcs]
    kept = [(v, gc) for v, gc in cells if v in keep_states and gc == 0.02]
    # the cases whose deformed shape is drawn run here, so that their final state is at hand
    pooled = run_cells([({"velocity": v, "G_c": gc}, sets(v, gc)) for v, gc in cells
                        if (v, gc) not in kept], jobs, on_row)
    done = {(r["velocity"], r["G_c"]): r for r in pooled}
    for v, gc in kept:
        row, states[v] = _run({"velocity": v, "G_c": gc}, sets(v, gc))
        done[(v, gc)] = _report(row)
    return [done[c] for c in cells], states


def fig8(base, sigmas, t_end, jobs=1):
    tasks = [({"sigma_c": sc, "absorbing": absorbing},
              base + ["impact.velocity=20", "material.A=148.4e9", "material.B=345.5e9",
                      f"adhesion.sigma_c={sc}", f"run.t_end={t_end}",
                      f"boundary.absorbing={'true' if absorbing else 'false'}",
                      f'boundary.base="{"free" if absorbing else "fixed"}"'])
             for absorbing in (False, True) for sc in sigmas]
    rows = run_cells(tasks, jobs)
    for row in rows:
        row["rebound_over_impact"] = row["rebound_velocity"] / 20.0
    return rows


def _failed(row) -> bool:
    """A run that stopped with an error, or whose energy balance broke (more than 100 %: a run
    from before the driver's energy guard): no outcome to compare."""
    bal = (row.get("energy") or {}).get("balance_error")
    return bool(row.get("error")) or (bal is not None and not abs(bal) <= 1.0)


def agreement(rows3) -> dict:
    """Stick/bounce agreement with the paper's Table 3 over the runs that finished."""
    ok = [r for r in rows3 if r["G_c"] in GC and int(r["velocity"]) in VELOCITIES and not _failed(r)]
    paper = lambda r: PAPER_TABLE3[VELOCITIES.index(int(r["velocity"])), GC.index(r["G_c"])] > 1
    same = sum(bool(r["sticks"]) == paper(r) for r in ok)
    # the other readings, where the rows have them (files written before they existed lack them)
    by = lambda f: int(sum(bool(f(r)) == paper(r) for r in ok)) if all(f(r) is not None for r in ok) else None
    return {"cells": len(ok), "same_stick_or_bounce": int(same),
            "same_sticks_paper": by(lambda r: r.get("sticks_paper")),
            "same_outcome_stick": by(lambda r: None if r.get("outcome") is None
                                     else r["outcome"] == "stick"),
            "failed_cells": [[int(r["velocity"]), r["G_c"]] for r in rows3 if _failed(r)]}


def replot(path):
    """Table 3 heatmap and agreement again from a written paper_sphere*.json (no runs)."""
    import json
    path = pathlib.Path(path)
    d = json.loads(path.read_text())
    rows3 = d["table3"]
    suffix = path.stem[len("paper_sphere"):]
    vel = sorted({int(r["velocity"]) for r in rows3})
    gcs = sorted({r["G_c"] for r in rows3})
    d["agreement_with_paper"] = agreement(rows3)
    d["figures"] = sorted(set(d.get("figures", [])) | set(plots(rows3, vel, gcs, [], {}, suffix)))
    path.write_text(json.dumps(d, indent=2, default=float))
    print(path, d["agreement_with_paper"])


def combine(paths, tag):
    """One Table 3 from the columns of several written paper_sphere*.json (no runs), all at the
    paper's resolution with the same --set keys: each cell from the last file that has it (so a
    rerun listed later replaces the first run), with the file it came from in the row's
    "source". Writes paper_sphere_<tag>.json and its heatmap."""
    import json
    cells, sets, machine = {}, None, None
    for path in map(pathlib.Path, paths):
        d = json.loads(path.read_text())
        if d.get("resolution") != "paper (2.5 µm)" or (sets is not None and d.get("sets") != sets):
            raise SystemExit(f"{path}: resolution {d.get('resolution')!r}, sets {d.get('sets')!r}: "
                             f"not a paper-resolution run with the same sets as the first file "
                             f"({sets!r}); not combined")
        sets, machine = d.get("sets") or [], machine or d.get("machine")
        for r in d["table3"]:
            cells[(int(r["velocity"]), r["G_c"])] = {**r, "source": path.name}
    rows3 = [cells[k] for k in sorted(cells)]
    vel = sorted({v for v, _ in cells})
    gcs = sorted({g for _, g in cells})
    suffix = f"_{tag}"
    out = write(f"paper_sphere{suffix}.json", {
        "machine": machine, "resolution": "paper (2.5 µm)", "sets": sets,
        "combined_from": [pathlib.Path(p).name for p in paths],
        "table3": rows3, "table3_seconds": sum(r.get("runtime_seconds") or 0.0 for r in rows3),
        "fig8": [], "paper_table3": {"velocities": VELOCITIES, "G_c": GC,
                                     "percent": PAPER_TABLE3.tolist()},
        "agreement_with_paper": agreement(rows3), "figures": plots(rows3, vel, gcs, [], {}, suffix)})
    print(out, agreement(rows3))


def _figure(part, suffix):
    """paper_sphere_<part><suffix>.png, or paper_sphere<suffix>.png when the tag already names the
    part (--tag table3 writes paper_sphere_table3.json and paper_sphere_table3.png)."""
    if suffix.lstrip("_").startswith(part):
        return RESULTS / f"paper_sphere{suffix}.png"
    return RESULTS / f"paper_sphere_{part}{suffix}.png"


def plots(rows3, velocities, gcs, rows8, states, suffix):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    paths = []
    if rows3:
        ours = np.full((len(velocities), len(gcs)), np.nan)
        failed = np.zeros(ours.shape, bool)
        outcome = np.full(ours.shape, "", dtype=object)
        for r in rows3:
            i, j = velocities.index(int(r["velocity"])), gcs.index(r["G_c"])
            failed[i, j] = _failed(r)
            ours[i, j] = np.nan if failed[i, j] else 100.0 * (r["stuck_fraction"] or 0.0)
            outcome[i, j] = OUTCOME_MARK.get(r.get("outcome"), "")
        paper = PAPER_TABLE3[[VELOCITIES.index(v) for v in velocities]][:, [GC.index(g) for g in gcs]]
        fig, ax = plt.subplots(1, 2, figsize=(11, 5), constrained_layout=True)
        cmap = plt.get_cmap("viridis").copy()
        cmap.set_bad("lightgray")
        for a, data, title in ((ax[0], ours, "jsph"), (ax[1], paper, "Profizi et al. 2016, Table 3")):
            im = a.imshow(data, origin="lower", cmap=cmap, vmin=0, vmax=60, aspect="auto")
            a.set_xticks(range(len(gcs)), [f"{g:g}" for g in gcs], rotation=45)
            a.set_yticks(range(len(velocities)), [str(v) for v in velocities])
            a.set_xlabel("G_c [J/m²]"); a.set_ylabel("impact velocity [m/s]"); a.set_title(title)
            for i in range(data.shape[0]):
                for j in range(data.shape[1]):
                    if np.isfinite(data[i, j]):
                        mark = outcome[i, j] if data is ours else ""
                        a.text(j, i, f"{data[i, j]:.0f}" + (f" {mark}" if mark else ""),
                               ha="center", va="center",
                               color="w" if data[i, j] < 30 else "k", fontsize=8)
                    elif data is ours and failed[i, j]:
                        a.text(j, i, "failed", ha="center", va="center", color="k", fontsize=8)
        if np.any(outcome != ""):
            ax[0].set_title("jsph (outcome: S stick, B bounce, N not separated)")
        fig.colorbar(im, ax=ax, label="% impactor nodes stuck at the end")
        p = _figure("table3", suffix)
        fig.savefig(p, dpi=120); plt.close(fig); paths.append(str(p))
    if rows8:
        fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
        for absorbing, lab in ((False, "built-in base"), (True, "absorbing boundaries")):
            rr = [r for r in rows8 if r["absorbing"] == absorbing]
            ax.plot([r["sigma_c"] / 1e6 for r in rr], [r["rebound_over_impact"] for r in rr], "o-", label=lab)
        ax.axhline(0.3, color="k", ls=":", label="paper plateau (≈30 %)")
        ax.set_xlabel("σ_c [MPa]"); ax.set_ylabel("rebound / impact velocity"); ax.legend()
        ax.set_title("Fig. 8: elastic 20 m/s, G_c = 0.02 J/m²")
        p = _figure("fig8", suffix)
        fig.savefig(p, dpi=120); plt.close(fig); paths.append(str(p))
    if states:
        from jsph.cli.plot import deformed_shapes
        fig = deformed_shapes(states)
        p = _figure("shapes", suffix)
        fig.savefig(p, dpi=110); plt.close(fig); paths.append(str(p))
    return paths


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="5 µm spacing, 40x40x20 µm block")
    ap.add_argument("--only", choices=("table3", "fig8", "shapes"), nargs="*", default=None)
    ap.add_argument("--velocities", type=int, nargs="*", default=VELOCITIES)
    ap.add_argument("--gc", type=float, nargs="*", default=GC)
    ap.add_argument("--sigma-c", type=float, nargs="*", default=SIGMA_C)
    ap.add_argument("--sweep", action="store_true", help="vmapped sweeps for Table 3 (jsph.runs.sweep)")
    ap.add_argument("--t-end", type=float, default=3.5e-7)
    ap.add_argument("--fig8-t-end", type=float, default=1.5e-7)
    ap.add_argument("--tag", default="", help="appended to the output file names")
    ap.add_argument("--replot", metavar="JSON", help="redraw Table 3 from a written JSON, no runs")
    ap.add_argument("--combine", metavar="JSON", nargs="+",
                    help="one Table 3 from several written JSONs (later files win), named by --tag")
    ap.add_argument("--full-length", action="store_true",
                    help="run every case to --t-end (default: stop once the particle has left the substrate)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="worker processes, one core each (2 on this machine: see run_cells)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="scene key for every run (repeatable), e.g. numerics.hourglass=0.3")
    ap.add_argument("--cfl", type=float, default=None,
                    help="run.cfl of every run (scene default 0.2; benchmarks/time_step.py "
                         "measures what a larger factor changes); the early-stop chunk keeps its "
                         "simulated time")
    a = ap.parse_args(argv)
    if a.replot:
        return replot(a.replot)
    if a.combine:
        return combine(a.combine, a.tag or "combined")
    only = set(a.only or ("table3", "fig8", "shapes"))
    cfl = [] if a.cfl is None else [f"run.cfl={a.cfl}"]
    check_sets("paper_sphere.py", (QUICK if a.quick else []) + cfl + list(a.sets))
    stop = ([] if a.full_length or a.sweep else
            ["run.stop_when_separated=true", f"run.chunk={chunk_for(a.cfl)}"])
    base = (QUICK if a.quick else []) + stop + cfl + list(a.sets)
    suffix = ("_quick" if a.quick else "") + (f"_{a.tag}" if a.tag else "")
    partial = f"paper_sphere{suffix}_partial.json"     # rows so far, removed once the full file is out
    t0 = time.perf_counter()
    rows3, states, rows8 = [], {}, []
    if "table3" in only or "shapes" in only:
        vel = a.velocities if "table3" in only else [300, 600, 700]
        gcs = a.gc if "table3" in only else [0.02]
        rows3, states = table3(base, vel, gcs, a.sweep, a.t_end,
                               keep_states=(300, 600, 700) if "shapes" in only else (), jobs=a.jobs,
                               on_row=lambda rows: write(partial, {"sets": list(a.sets), "table3_partial": rows}))
    t3 = time.perf_counter() - t0
    if "fig8" in only:
        rows8 = fig8(base, a.sigma_c, a.fig8_t_end, a.jobs)
    wall = time.perf_counter() - t0
    agree = agreement(rows3) if "table3" in only and rows3 else None
    paths = plots(rows3 if "table3" in only else [], list(a.velocities), list(a.gc), rows8, states, suffix)
    out = write(f"paper_sphere{suffix}.json", {
        "resolution": "quick (5 µm, 40x40x20 µm block)" if a.quick else "paper (2.5 µm)",
        "sets": list(a.sets), "cfl": a.cfl or scene_value("run.cfl"), "stop_when_separated": bool(stop), "jobs": a.jobs,
        "table3": rows3, "table3_seconds": t3, "fig8": rows8, "wall_seconds": wall,
        "paper_table3": {"velocities": VELOCITIES, "G_c": GC, "percent": PAPER_TABLE3.tolist()},
        "agreement_with_paper": agree, "figures": paths})
    (RESULTS / partial).unlink(missing_ok=True)
    print(out, paths)


if __name__ == "__main__":
    main()
