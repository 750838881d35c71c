"""The tables of README.md and docs/*.md, rebuilt from the JSONs in benchmarks/results/.

    python benchmarks/report.py             # rewrite every marked table in README.md and docs/
    python benchmarks/report.py --check     # exit 1, naming each table that differs from its JSON
    python benchmarks/report.py --list      # the table names and the JSON each one reads
    python benchmarks/report.py --raw results/vs_lammps.json   # every field of one result file

A table lives between two marker lines in a Markdown file,

    <!-- report:NAME -->
    ... generated ...
    <!-- /report -->

and NAME is a key of TABLES below. Everything between the markers is generated: edit the function,
not the Markdown, and run this script. A marker whose JSON is missing is reported, not emptied, so
a checkout without a results file fails the check instead of silently dropping the table.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from paper_sphere import OUTCOME_MARK  # noqa: E402  (the Table 3 benchmark's outcome letters)

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
MARKER = re.compile(r"(<!-- report:([a-z0-9_]+) -->\n)(.*?)(<!-- /report -->)", re.S)


def load(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def cpu(m: dict) -> str:
    """'2-core Intel Xeon (AVX-512)' from either machine record the benchmarks write."""
    model = m.get("cpu_model") or m.get("cpu") or "unknown CPU"
    cores = m.get("logical_cores") or m.get("cores")
    model = re.sub(r"\((R|TM)\)", "", model).replace(" Processor", "").replace(" CPU", "")
    model = re.sub(r"\s+[0-9]+-Core", "", model)
    model = re.sub(r"\s+", " ", model).strip()
    avx512 = m.get("avx512")
    if avx512 is None:              # older records: the Xeon these ran on has AVX-512
        avx512 = "Xeon" in model
    return f"{cores}-core {model}" + (" (AVX-512)" if avx512 else " (no AVX-512)")


def f(v, fmt="{:.3g}"):
    if v is None:
        return "—"
    return fmt.format(v)


# ---------------------------------------------------------------------------------------------
# Table 3 (paper §4.4): stuck % jsph / paper per cell
PAPER_GC = [0.002, 0.01, 0.015, 0.017, 0.018, 0.019, 0.02, 0.05]


def _cells(d):
    return {(int(r["velocity"]), r["G_c"]): r for r in d["table3"]}


def _failed(r):
    return bool(r.get("error"))


def _table3_grid(d, extra_columns, gc_label="", outcomes=False):
    """Table 3 rows: per cell "jsph % / paper %", with the run's outcome letter (OUTCOME_MARK)
    when `outcomes`, ✗ where stick/bounce differs; then `extra_columns` [(name, fn(finished
    rows of the velocity))]."""
    pt = d["paper_table3"]
    cells = _cells(d)
    vel = sorted({v for v, _ in cells})
    gcs = sorted({g for _, g in cells})
    head = ("| v [m/s] | " + " | ".join(f"{gc_label}{g:g}" for g in gcs)
            + "".join(f" | {c}" for c, _ in extra_columns) + " |")
    out = [head, "|---" * (1 + len(gcs) + len(extra_columns)) + "|"]
    for v in vel:
        row = [str(v)]
        for g in gcs:
            r = cells[(v, g)]
            paper = pt["percent"][pt["velocities"].index(v)][pt["G_c"].index(g)]
            if _failed(r):
                row.append(f"**stopped** / {paper:g}")
                continue
            ours = 100.0 * (r["stuck_fraction"] or 0.0)
            mark = "" if bool(r["sticks"]) == (paper > 1) else " ✗"
            if outcomes:
                mark = f" {OUTCOME_MARK.get(r.get('outcome'), '?')}{mark}"
            row.append(f"{ours:.1f} / {paper:g}{mark}".replace(".0 /", " /"))
        ok = [cells[(v, g)] for g in gcs if not _failed(cells[(v, g)])]
        for _, fn in extra_columns:
            row.append(fn(ok))
        out.append("| " + " | ".join(row) + " |")
    return out


def _range(vals, fmt):
    lo, hi = fmt.format(min(vals)), fmt.format(max(vals))
    return lo if lo == hi else f"{lo} … {hi}"


def _span(key, fmt):
    def fn(rows):
        vals = [r[key] for r in rows if r.get(key) is not None]
        if not vals:
            return "—"
        lo, hi = fmt.format(min(vals)), fmt.format(max(vals))
        return lo if lo == hi else f"{lo} … {hi}"
    return fn


def table3() -> str:
    d = load("paper_sphere_table3.json")
    a = d["agreement_with_paper"]
    bal = [r["energy"]["balance_error"] for r in d["table3"] if not _failed(r) and r.get("energy")]
    out = _table3_grid(d, [("rebound [m/s]", _span("rebound_velocity", "{:.1f}")),
                           ("p_max", _span("max_plastic_strain", "{:.2f}")),
                           ("T_max [K]", _span("max_temperature", "{:.0f}"))])
    fin = [r for r in d["table3"] if not _failed(r)]
    solve = ""
    if all("contact_unconverged_steps" in r for r in fin):
        solve = (f" Contact solve: {sum(r['contact_unconverged_steps'] for r in fin)} steps above "
                 f"contact.tolerance in all {len(fin)} runs, at most "
                 f"{max(r['contact_iterations_max'] for r in fin)} sweeps in a step, largest final "
                 f"residual {max(r['contact_residual_max'] for r in fin):.2g}.")
    sets = ", ".join(d["sets"]) or "none"
    workers = f"{d['jobs']} one-core worker{'s' if d['jobs'] > 1 else ''}"
    out += ["", f"% of the impactor's nodes still linked at the end, jsph / paper; ✗: stick/bounce "
            f"differs (\"sticks\" = more than 1 %). {a['cells']} of "
            f"{a['cells'] + len(a['failed_cells'])} runs finish, stick/bounce agrees in {a['same_stick_or_bounce']}; energy "
            f"balance {100 * min(bal):+.3f} … {100 * max(bal):+.3f} %.{solve} The last three columns "
            f"span the eight G_C. Settings: the scene's defaults (run.cfl = {d['cfl']}), changed "
            f"keys: {sets}; {workers}; {d['table3_seconds'] / 60:.1f} min for the 80 runs on a "
            f"{cpu(d['machine'])}."]
    return "\n".join(out)


def table3_work_gap() -> str:
    """Table 3 with Eq. (13) booked on the gap change (adhesion.work = "gap")."""
    return _table3_variant("paper_sphere_table3_work_gap.json")


def table3_work_predicted() -> str:
    """Table 3 with the literal trapezoid on the predicted opening (adhesion.work = "predicted")."""
    return _table3_variant("paper_sphere_table3_work_predicted.json")


def table3_relink() -> str:
    """Table 3 with re-linking on re-contact (adhesion.relink = true, impulse booking)."""
    return _table3_variant("paper_sphere_table3_relink.json")


def _table3_variant(name: str) -> str:
    """Table 3 of a run with changed adhesion keys: the percentages beside the paper's, the
    outcome per cell, and the agreement by each reading of the 1 % rule."""
    d = load(name)
    cells = d["table3"]
    out = _table3_grid(d, [("rebound (relative) [m/s]", _span("rebound_velocity_relative", "{:+.1f}"))],
                       gc_label="G_C ", outcomes=True)
    fin = [r for r in cells if not _failed(r)]
    paper_sticks = lambda r: _paper_cell(d, r) > 1
    agree = lambda rule: sum(rule(r) == paper_sticks(r) for r in fin)
    rules = [("more than 1 % of the impactor's nodes stuck at the end (`sticks`)", lambda r: bool(r["sticks"])),
             ("more than 1 % of the most nodes ever stuck (`sticks_paper`)", lambda r: bool(r["sticks_paper"])),
             ("`outcome` = stick", lambda r: r.get("outcome") == "stick")]
    out += ["", f"% of the impactor's nodes linked at the end, jsph / paper, and the outcome (S stick, "
            f"B bounce, N not separated); ✗: `sticks` differs from the paper's > 1 %. {len(fin)} of "
            f"{len(cells)} runs finish; the paper sticks in {sum(paper_sticks(r) for r in fin)} of them. "
            "Agreement with the paper's stick/bounce by each reading of §4.4's rule: "
            + "; ".join(f"{name}: {agree(rule)} of {len(fin)}" for name, rule in rules) + ". "
            f"Settings: the scene's defaults, {', '.join(d['sets'])}; "
            f"{d['table3_seconds'] / 60:.0f} min for {len(cells)} runs on one core of a {cpu(d['machine'])}."]
    return "\n".join(out)


def table3_default() -> str:
    d = load("paper_sphere_table3_default_hourglass.json")
    out = _table3_grid(d, [("rebound [m/s]", _span("rebound_velocity", "{:.1f}"))])
    a = d["agreement_with_paper"]
    out += ["", f"Ganzenmüller hourglass control (α = 0.1), run.cfl = 0.2, sphere centred, plain "
            f"cold-started Jacobi sweeps: "
            f"{a['cells']} of {a['cells'] + len(a['failed_cells'])} runs finish, stick/bounce agrees "
            f"in {a['same_stick_or_bounce']} of the finished ones; the stopped runs end with a message "
            f"naming the step, the particle and the quantity."]
    return "\n".join(out)


def cylinder() -> str:
    d = load("paper_cylinder_autodt.json")
    paper = d["paper"]
    c = d["cases"]
    out = ["| size | jsph, no adhesion | paper | jsph, G_C = 0.02 | stuck | paper, G_C = 0.02 |",
           "|---|---|---|---|---|---|"]
    for s in ("1", "10", "100"):
        free, adh = c[f"x{s}_free"], c[f"x{s}_adhesion"]
        if paper["sticks"][s]:
            p = f"stuck, {100 * paper['consumed_fraction'][s]:g} % of G_C·S consumed"
        else:
            p = f"leaves at {paper['rebound_x100_adhesion']:g} m/s"
        out.append(f"| ×{s} | {free['rebound_velocity']:.2f} m/s | {paper['rebound_no_adhesion']:g} m/s | "
                   f"{adh['rebound_velocity']:.2f} m/s | {100 * adh['stuck_fraction']:.0f} % | {p} |")
    x = c["x1_free"]
    out += ["", f"{x['particles']} particles, float64, dt = {x['dt']:.3g} s × size "
            f"(run.cfl 0.2), {x['steps']} steps; {x['wall_seconds']:.0f}–"
            f"{max(v['wall_seconds'] for v in c.values()):.0f} s per run on a 2-core Intel Xeon (AVX-512)."]
    return "\n".join(out)


def fig8() -> str:
    d = load("paper_sphere_fig8.json")
    rows = d["fig8"]
    sig = sorted({r["sigma_c"] for r in rows})
    by = {(r["sigma_c"], r["absorbing"]): r for r in rows}
    base = [by[(s, False)]["rebound_over_impact"] for s in sig]
    absb = [by[(s, True)]["rebound_over_impact"] for s in sig]
    cons = [r["adhesion_energy_consumed"] for r in rows]
    return "\n".join([
        "| σ_c [MPa] | rebound / impact, built-in base | absorbing boundaries | paper |",
        "|---|---|---|---|",
        f"| {sig[0] / 1e6:g} … {sig[-1] / 1e6:g} ({len(sig)} values) | {_range(base, '{:.3f}')} | "
        f"{_range(absb, '{:.3f}')} | falls to a plateau near 0.30 |",
        "", f"Elastic sphere, 20 m/s, G_C = 0.02 J/m², paper resolution; the links consume "
        f"{_range(cons, '{:.2g}')} J in every run, so the cap never binds. {len(rows)} runs, "
        f"{d['wall_seconds'] / 60:.0f} min on a {cpu(d['machine'])}."])


def stability() -> str:
    d = load("stability.json")
    names = {"jc_1000_f32": "1000 m/s, float32", "jc_1000_f64": "1000 m/s, float64",
             "sigma_c_1600": "σ_c = 1600 MPa, 600 m/s", "G_c_0.05": "G_C = 0.05, 600 m/s",
             "yield_x1000_20": "yield ×1000 (elastic limit), 20 m/s", "E_x10": "E ×10, 600 m/s",
             "mie_gruneisen_1000": "1000 m/s, Mie–Grüneisen EOS",
             "no_rereference_1000": "1000 m/s, no reference update"}
    out = ["| case | finished | balance error | interpenetration [spacing] | p_max | T_max [K] | "
           "reference updates | closest reference pair [spacing] | run [s] |",
           "|---|---|---|---|---|---|---|---|---|"]
    for c in d["cases"]:
        out.append(f"| {names.get(c['case'], c['case'])} | {'yes' if c['finished'] else 'no: ' + str(c['error'])[:60]} | "
                   f"{100 * c['balance_error']:+.3f} % | {f(c['largest_interpenetration_over_spacing'], '{:.2g}')} | "
                   f"{c['max_plastic_strain']:.2f} | {c['max_temperature']:.0f} | {c['rereferences'] or 0} | "
                   f"{f(c.get('min_reference_pair_over_spacing'), '{:.2f}')} | {c['runtime_seconds']:.0f} |")
    sets = ", ".join(d["sets"]) or "the scene's defaults"
    out += ["", f"Paper resolution (17,007 particles), to {d['t_end']:.3g} s, {sets}; "
            f"{cpu(d['machine'])}, one core."]
    return "\n".join(out)


def contact_solve() -> str:
    d = load("contact_solve.json")
    out = ["| v [m/s] | solver | warm start | sweeps per step, mean / max | largest residual | "
           "steps above tolerance | rebound (relative) [m/s] | run [s] |",
           "|---|---|---|---|---|---|---|---|"]
    for c in d["cases"]:
        out.append(f"| {c['velocity']:.0f} | {c['solver']} | {'yes' if c['warm_start'] else 'no'} | "
                   f"{c['contact_iterations_mean']:.1f} / {c['contact_iterations_max']} | "
                   f"{c['contact_residual_max']:.1e} | {c['contact_unconverged_steps']} of {c['steps']} | "
                   f"{c['rebound_velocity_relative']:.3f} | {c['wall_seconds']:.0f} |")
    out += ["", f"The sphere scene at paper resolution to {d['sets'][0].split('=')[1]} s, tolerance "
            f"{d['tolerance']:g}, at most 100 sweeps (`{d['command']}`); {cpu(d['machine'])}."]
    return "\n".join(out)


def _conv_label(r) -> str:
    extra = ", ".join(e.split("=")[0].split(".")[-1] + " " + e.split("=")[1].strip('"')
                      for e in r["extra"])
    block = "" if r["block"] else ", scene's block"
    return f"{r['spacing'] * 1e6:g} µm, CFL {r['cfl']:g}" + (f", {extra}" if extra else "") + block


def convergence() -> str:
    """Error against run time (benchmarks/convergence.py): per setting the worst error over the
    velocities against the 1.25 µm reference, the mean run time, the cheapest setting for 1, 5
    and 10 %, and the observed orders."""
    d = load("convergence.json")
    q = ("rebound", "p_max", "T_rise", "crater_depth")
    out = ["| setting | run [s] | rebound / v0 | p_max | T_max − T0 | crater depth |",
           "|---|---|---|---|---|---|"]
    for t in sorted(d["settings"], key=lambda t: t["seconds_mean"]):
        w = t["worst_error"]
        out.append(f"| {t['spacing'] * 1e6:g} µm, CFL {t['cfl']:g} | {t['seconds_mean']:.0f} | "
                   + " | ".join(f(w[k], "{:.1%}") for k in q) + " |")
    refs = [r for r in d["runs"] if r["group"] == "reference"]
    ref = [r for r in refs if not r.get("error")]
    if ref:
        out.append(f"| reference: 1.25 µm, CFL 0.4 | {np.mean([r['wall_seconds'] for r in ref]):.0f} | — | — | — | — |")
    stopped = sorted(r["velocity"] for r in refs if r.get("error"))
    out += ["", "Worst error over " + ", ".join(f"{v} m/s" for v in sorted({r['velocity'] for r in ref}))
            + " against the 1.25 µm run at the same velocity (rebound: |Δu| / v0); run time: mean "
            "stepping time per run, compile excluded."
            + (f" The reference at {', '.join(f'{v} m/s' for v in stopped)} stopped (next section), so "
               "that velocity has no errors." if stopped else "")]
    cheap = d["cheapest"]
    lines = []
    for lev in ("1%", "5%", "10%"):
        c = cheap[lev]
        parts = []
        for k, name in (("rebound", "rebound"), ("p_max", "p_max"), ("T_rise", "T_max"),
                        ("crater_depth", "crater"), ("all", "all four")):
            parts.append(f"{name}: " + ("none" if c.get(k) is None else
                                        f"{c[k]['spacing'] * 1e6:g} µm / CFL {c[k]['cfl']:g} "
                                        f"({c[k]['seconds_mean']:.0f} s)"))
        lines.append(f"- **{lev}**: " + "; ".join(parts))
    out += ["", "Cheapest setting within each error level (worst over the velocities):", ""] + lines
    o = d["orders"]
    fo = lambda dd: ", ".join(f"{k} {v:.1f}" for k, v in dd.items()) or "—"
    out += ["", f"Observed order in space (slope of log error against log spacing): {fo(o['space'])}; "
            f"in time (successive CFL differences at 2.5 µm): {fo(o['time'])}. "
            f"`{d['command']}`; {cpu(d['machine'])}, one core per run."]
    return "\n".join(out)


def collapse() -> str:
    """Is the rebound collapse between 500 and 600 m/s a property of one setting? The relative
    rebound at 500, 600 and 700 m/s across resolution, step, viscosity and hourglass form."""
    d = load("convergence.json")
    runs = [r for r in d["runs"] if r["velocity"] in (500, 600, 700)]
    rows = {}
    for r in runs:
        rows.setdefault(_conv_label(r), {})[r["velocity"]] = r
    order = sorted(rows, key=lambda k: (-min(r["spacing"] for r in rows[k].values()), k))
    out = ["| setting | 500 m/s | 600 m/s | 700 m/s |", "|---|---|---|---|"]
    for k in order:
        def cell(r):
            if r is None:
                return "—"
            if r.get("error"):
                why = ("a particle left its body: too few neighbours for the reference update"
                       if "too few neighbours" in r["error"] else _stop(r["error"]))
                return f"**stopped** at {r['simulated_time'] * 1e9:.0f} ns ({why})"
            return f"{r['rebound']:+.1f} ({r['outcome']})"
        out.append(f"| {k} | " + " | ".join(cell(rows[k].get(v)) for v in (500, 600, 700)) + " |")
    out += ["", "Rebound relative to the substrate patch [m/s] (positive: leaving) and the outcome; "
            "Johnson–Cook, no adhesion, energy-form hourglass unless stated, 50 × 50 × 25 µm block "
            f"unless stated (`{d['command']}`); {cpu(d['machine'])}."]
    return "\n".join(out)


def time_step() -> str:
    d = load("time_step.json")
    rows = d["rows"]
    out = ["| velocity | run.cfl | steps | run [s] | rebound [m/s] | p_max | T_max [K] | Δrebound / v | Δp_max |",
           "|---|---|---|---|---|---|---|---|---|"]
    for v in sorted({r["velocity"] for r in rows}):
        rr = sorted((r for r in rows if r["velocity"] == v), key=lambda r: r["cfl"])
        ref = rr[0]
        for r in rr:
            if r["cfl"] not in (0.1, 0.2, 0.4, 0.5):
                continue
            dr = "—" if r is ref else f"{abs(r['rebound_velocity'] - ref['rebound_velocity']) / v:.1e}"
            dp = "—" if r is ref else f"{100 * abs(r['max_plastic_strain'] / ref['max_plastic_strain'] - 1):.2f} %"
            out.append(f"| {v} m/s | {r['cfl']} | {r['steps']} | {r['runtime_seconds']:.0f} | "
                       f"{r['rebound_velocity']:.2f} | {r['max_plastic_strain']:.3f} | {r['max_temperature']:.1f} | {dr} | {dp} |")
    out += ["", f"G_C = 0.02, {', '.join(d['sets'])}, differences against run.cfl = 0.1 (0.3 and 0.6 are in "
            f"the JSON); two one-core workers on a {cpu(d['machine'])}."]
    return "\n".join(out)


def _stop(err: str) -> str:
    """'stops at step 524: det F <= 0 (inverted particle), contact solver did not converge' from
    the driver's message."""
    where, what = err.split(":", 1)
    what = what.split(" at particle")[0].strip()
    what = what.replace(" and reference update failed:", ", reference update failed:")
    return f"stops at {where.split(' (')[0]}: " + ", ".join(w.strip() for w in what.split(" and "))


def hourglass() -> str:
    d = load("hourglass.json")
    out = ["| case | velocity | G_C | settings | outcome | balance error | rebound [m/s] | p_max | "
           "closest reference pair [spacing] | largest hourglass weight / initial |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    # the closest pair is over the references that were built (the last one before a stop)
    for c in d["cases"]:
        sets = ", ".join(s for s in c["sets"] if not s.startswith(("run.stop", "run.chunk"))) or "defaults"
        err = c.get("error")
        outcome = "finishes" if not err else _stop(err)
        bal = c.get("balance_error")
        ups = c.get("reference_updates") or []
        closest = min((u["min_pair_over_spacing"] for u in ups), default=None)
        weight = max((u["max_hourglass_weight_over_initial"] for u in ups), default=None)
        out.append(f"| {c['case']} | {c['velocity']} | {c['G_c']} | {sets} | {outcome} | "
                   f"{'—' if err or bal is None else f'{100 * bal:+.3f} %'} | "
                   f"{'—' if err else f(c.get('rebound_velocity'), '{:.2f}')} | "
                   f"{'—' if err else f(c.get('max_plastic_strain'), '{:.2f}')} | "
                   f"{f(closest, '{:.2g}')} | {f(weight, '{:.2g}')} |")
    cpus = sorted({cpu(c["machine"]) for c in d["cases"]})
    out += ["", f"Paper resolution (2.5 µm) unless the settings name a spacing; to {d['t_end']:.3g} s; "
            f"{'; '.join(cpus)}."]
    return "\n".join(out)


def vs_lammps() -> str:
    names = {"elastic": "elastic, 20 m/s", "jc": "Johnson–Cook, 500 m/s"}
    out = ["| CPU (packed loops) | sphere-on-block, 17,007 particles | steps | jsph float32 | SMD 1 rank | "
           "SMD 2 ranks | jsph / SMD 1 rank | jsph / SMD 2 ranks |", "|---|---|---|---|---|---|---|---|"]
    notes = []
    for name in ("vs_lammps_recompute.json", "vs_lammps_avx2.json"):
        d = load(name)
        m = d["machine"]
        for n, c in d["cases"].items():
            r = c["throughput_ratio"]
            out.append(f"| {cpu(m)} | {names.get(n, n)} | {c['steps']} | "
                       f"{c['jsph']['particle_steps_per_second']:.3g} | "
                       f"{c['lammps']['1']['particle_steps_per_second']:.3g} | "
                       f"{c['lammps']['2']['particle_steps_per_second']:.3g} | "
                       f"{r['jsph_over_lammps_1rank']:.1f}× | {r['jsph_over_lammps_2rank']:.1f}× |")
        notes.append(f"{cpu(m)}: load average {m['load_average_at_start'][0]:.1f} at the start"
                     + (" (shared machine)" if m.get("shared") else ""))
    out += ["", "Particle-steps per second, same particles, time step and steps in both codes, one "
            "invocation per CPU (`results/" + "`, `results/".join(("vs_lammps_recompute.json", "vs_lammps_avx2.json"))
            + "`); " + "; ".join(notes) + "."]
    return "\n".join(out)


def scaling() -> str:
    d = load("scaling.json")
    pts = [p for p in d["series"]["float32"] if p.get("ok")]
    out = ["| particles | " + " | ".join(f"{p['particles']:,}" for p in pts) + " |",
           "|---" * (len(pts) + 1) + "|",
           "| particle-steps/s | " + " | ".join(f"{p['particle_steps_per_second']:.3g}" for p in pts) + " |",
           "", f"Elastic step, float32, native loops; cost ∝ N^{d['exponent']['float32']:.2f}; "
               f"{cpu(d['machine'])}."]
    return "\n".join(out)


LOOPS = {"internal_force": "internal force", "hourglass": "hourglass (Ganzenmüller)",
         "hourglass_energy": "hourglass (energy form)", "viscosity": "viscosity",
         "deformation_gradient": "deformation gradient",
         "grad_viscosity": "deformation gradient + viscosity, one pass"}


def pair_loops() -> str:
    d = load("pair_loops_recompute.json")
    by = {}
    for v in d["variants"]:
        by.setdefault(v["term"], {})[v["impl"]] = v
    out = ["| loop | portable (stored weights) [ms] | packed (recomputed weights) [ms] | speed-up |",
           "|---|---|---|---|"]
    for term, s in d["speedup_median"].items():
        impls = by.get(term, {})
        port = impls.get("portable", {}).get("median_ms")
        other = [v["median_ms"] for k, v in impls.items() if k != "portable"]
        out.append(f"| {LOOPS.get(term, term)} | {f(port, '{:.2f}')} | {f(min(other) if other else None, '{:.2f}')} | {s:.2f}× |")
    out += ["", f"{d['case']}; {d['threads']} thread, medians of {d['reps']} interleaved calls; "
            f"{cpu(d['machine'])}."]
    return "\n".join(out)


def slot_unroll() -> str:
    d = load("slot_unroll.json")
    us = [str(u) for u in d["unrolls"]]
    out = ["| particles | unrolling | compile, step [s] | compile, its forward-mode derivative [s] | "
           "run [ms/step] | same bits |", "|---|---|---|---|---|---|"]
    for r in d["results"]:
        for u in us:
            out.append(f"| {r['particles']:,} | {u} | {r['compile_seconds'][u]:.2f} | "
                       f"{r['jvp_compile_seconds'][u]:.2f} | {r['ms_per_step_best'][u]:.1f} | "
                       f"{'yes' if r['identical_positions'] else 'no'} |")
    r0 = d["results"][0]
    out += ["", f"Pure-JAX elastic step of the sphere-on-block set, float32, a {r0['steps_per_round']}-step "
            f"program; run time the best of {r0['rounds']} rounds that time the variants one after "
            f"the other; {cpu(d['machine'])}, load average {d['load_average_before'][0]:.1f} at the "
            f"start."]
    return "\n".join(out)


def gradients() -> str:
    return _gradients("gradients.json")


def gradients_plastic() -> str:
    return _gradients("gradients_plastic.json")


def gradients_plastic_quick() -> str:
    return _gradients("gradients_plastic_quick.json")


def gradients_plastic_reverse() -> str:
    return _gradients("gradients_plastic_reverse.json")


def tangents_reference() -> str:
    d = load("tangents_reference.json")
    names = {"F": "F", "force": "internal force", "hourglass_energy": "hourglass (energy form)",
             "F_and_viscosity": "F + viscosity (fused)"}
    out = ["| op | forward [ms] | 1 direction native [ms] | pure-JAX [ms] | 3 directions native [ms] | pure-JAX [ms] |",
           "|---|---|---|---|---|---|"]
    for k, r in d["ops"].items():
        m = r["median_seconds"]
        out.append(f"| {names.get(k, k)} | {1e3 * m['forward']:.2f} | {1e3 * m['jvp1_native']:.2f} | "
                   f"{1e3 * m['jvp1_pure']:.2f} | {1e3 * m['jvp3_native']:.2f} | {1e3 * m['jvp3_pure']:.2f} |")
    out += ["", f"Tangents in the run's inputs and in the reference data (X, V, L, pair weights), as "
            f"after a traced reference update; {d['particles']:,} particles, {d['neighbour_slots']} "
            f"neighbour slots, float32; medians of interleaved rounds; {cpu(d['machine'])}."]
    return "\n".join(out)


def calibrate_iteration() -> str:
    """One row pair per pair-loop variant timed: calibrate_iteration.json (the CPU's own) and,
    where present, calibrate_iteration_avx2.json (the AVX2 loops by JSPH_SIMD on the same CPU)."""
    out = ["| pair loops | program | seconds | per step [s] | × forward sweep | goal |",
           "|---|---|---|---|---|---|"]
    notes = []
    for name in ("calibrate_iteration.json", "calibrate_iteration_avx2.json"):
        if not (RESULTS / name).exists():
            continue
        d = load(name)
        simd = d["machine"].get("jsph_simd_path", "packed")
        fw, it = d["forward_sweep"]["seconds"], d["iteration"]["seconds"]
        out += [f"| {simd} | forward sweep (loss only) | {fw:.1f} | {fw / d['steps']:.2f} | 1 | |",
                f"| {simd} | calibration iteration (loss and d loss / d {', '.join(d['fit'])}) | "
                f"{it:.1f} | {it / d['steps']:.2f} | {it / fw:.1f}× | ≤ {d['goal']:g}× |"]
        note = (f"{simd}: `{d['command']}`; {cpu(d['machine'])}, shared: load average "
                f"{d['load_average_start'][0]:.0f} at the start, {d['load_average_end'][0]:.0f} at "
                f"the end.")
        rounds = d.get("iteration_over_forward_sweep_per_round")
        if rounds:
            note += (f" Fastest call of each over {len(rounds)} interleaved rounds; the ratio "
                     f"round by round {min(rounds):.1f}–{max(rounds):.1f}×.")
        notes.append(note)
    out += ["", f"{len(d['velocities'])} velocities ({d['velocities'][0]:g}–{d['velocities'][-1]:g} "
            f"m/s) in one vmapped batch, {d['particles']:,} particles, the first {d['steps']} steps. "
            + " ".join(notes)]
    return "\n".join(out)


def _gradients(name: str) -> str:
    d = load(name)
    fw = d["forward_run"]
    out = ["| | native tangents [s] | × forward | pure-JAX tangents [s] | × forward | goal |",
           "|---|---|---|---|---|---|",
           f"| forward run | {fw['seconds']:.2f} | 1 | {fw['seconds']:.2f} | 1 | |"]
    for key, label, base in (("jvp_1", f"forward mode, 1 direction ({', '.join(d['one_direction'])})", fw),
                             ("jvp_3", f"forward mode, {len(d['three_directions'])} directions in one pass", fw),
                             ("reverse", "reverse mode, checkpointed", fw)):
        if key not in d:
            continue
        r = d[key]
        goal = d["goals"][{"jvp_1": "jvp_1_over_forward", "jvp_3": "jvp_3_over_forward",
                           "reverse": "reverse_over_forward"}[key]]
        n = r["native_tangents"]["seconds"]
        rounds = d.get("ratios_per_round", {})       # interleaved runs: the range within rounds
        spread = lambda rule: (
            f" ({min(v):.1f}–{max(v):.1f}× by round)"
            if len(v := rounds.get(rule, {}).get(f"{key}_over_forward", [])) > 1 else "")
        pure = (f"{r['pure_tangents']['seconds']:.2f} | "
                f"{r['pure_tangents']['seconds'] / base['seconds']:.1f}×{spread('pure_tangents')}"
                if "pure_tangents" in r else "not run | ")
        out.append(f"| {label} | {n:.2f} | {n / base['seconds']:.1f}×{spread('native_tangents')} | "
                   f"{pure} | ≤ {goal:g}× |")
    la, lb = d["load_average_start"], d["load_average_end"]
    kind = "elastic" if "material.plastic=false" in d["overrides"] else "Johnson–Cook"
    both = any("pure_tangents" in d[k] for k in ("jvp_1", "jvp_3", "reverse")
               if k in d)
    out += ["", f"d {d['of']} / d the parameters, {kind} {d['scene']} ({d['particles']} particles), "
            f"{d['steps']} steps; "
            + ({0: "each program's first call timed; ", 1: "one timed run each; "}.get(
                d.get("repeats", 1),
                f"median of {d['repeats']} rounds, each calling every program once, the forward "
                f"run included (the ranges: the ratio within a round); " if "ratios_per_round" in d
                else f"median of {d['repeats']} timed runs each"
                + (", native and pure interleaved; " if both else "; ")))
            + f"{cpu(d['machine'])}, shared: load average {la[0]:.0f} at the start, {lb[0]:.0f} at the end."]
    rev = d.get("reverse", {}).get("native_tangents", {})
    if rev.get("temp_bytes"):
        out[-1] += (f" Reverse mode on {rev['checkpoint_levels']} checkpoint levels (scans of up to "
                    f"{' × '.join(map(str, rev['checkpoint_lengths']))} steps): compiled temporary "
                    f"memory {rev['temp_bytes'] / 2**20:,.0f} MiB (estimated "
                    f"{rev['estimated_bytes'] / 2**20:,.0f} MiB by `gradients.estimated_memory`).")
    mem = d.get("reverse_memory_vs_steps")
    if mem and "levels_3_temp_bytes" in mem[0]:
        out += ["", "| steps | plain scan [MiB] | 2 levels (√n) [MiB] | 3 levels [MiB] |",
                "|---|---|---|---|"]
        for r in mem:
            cells = [f"{r[k + '_temp_bytes'] / 2**20:,.0f} (est. {r[k + '_estimated_bytes'] / 2**20:,.0f})"
                     for k in ("plain", "sqrt_checkpoint", "levels_3")]
            out.append(f"| {r['steps']} | " + " | ".join(cells) + " |")
        out += ["", "Compiled temporary memory of reverse mode (XLA's memory analysis) and, in "
                "brackets, `gradients.estimated_memory`."]
    return "\n".join(out)


def sweep() -> str:
    d = load("sweep.json")
    out = ["| members | vmapped wall [s] | one by one [s] | wall speed-up | particle-steps/s, vmapped / single |",
           "|---|---|---|---|---|"]
    for b in d["batches"]:
        out.append(f"| {b['batch']} | {b['vmapped']['wall_seconds']:.1f} | {b['one_by_one']['wall_seconds']:.1f} | "
                   f"{b['speedup_wall']:.2f}× | {b['speedup_particle_steps']:.2f} |")
    out += ["", f"{d['scene']}, {', '.join(d['overrides'])}; {cpu(d['machine'])}."]
    return "\n".join(out)


def accuracy() -> str:
    d = load("accuracy.json")
    out = []
    for case, key in (("sphere_elastic", "rebound_velocity"), ("sphere_jc", "max_plastic_strain")):
        pts = [q for q in d["cases"][case]["points"] + d["cases"][case].get("lammps_points", [])
               if q.get("ok") and q.get("cfl") == 0.2 and q.get("precision") in ("float32", None)
               or (q.get("ok") and q.get("code") == "lammps" and q.get("cfl") == 0.2)]
        out += [f"**{case}** ({key.replace('_', ' ')}; error against each code's own finest run)", "",
                "| code | spacing [µm] | particles | " + key.replace("_", " ") + " | error | wall [s] |",
                "|---|---|---|---|---|---|"]
        for q in sorted(pts, key=lambda q: (q["code"], -q["spacing"])):
            out.append(f"| {q['code']} | {1e6 * q['spacing']:.3g} | {int(q['particles']):,} | {q[key]:.4g} | "
                       f"{f(q.get('error'), '{:.2g}')} | {q['wall_seconds']:.3g} |")
        out.append("")
    out.append(f"run.cfl 0.2, jsph in float32 with the native loops, LAMMPS SMD on 2 ranks; "
               f"{cpu(d['machine'])}.")
    return "\n".join(out)


SCENE_TEXT = {
    "cylinder": "elastic Al cylinder (R 12.5 µm) at 20 m/s onto a larger cylinder, G_C = 0.02 J/m² (§3.3)",
    "sphere": "Johnson–Cook Al sphere (R 12.5 µm) at 600 m/s onto a 75 × 75 × 33.4 µm block, absorbing sides (§4)",
    "two-mass": "two point masses on a spring with one cohesive link (§3.1, Table 1)",
    "disc2d": "plane-strain Al disc onto a block: a fast 2-D scene for calibration",
}


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 300 else f"{seconds / 60:.0f} min"


def scenes() -> str:
    d = load("scenes.json")["scenes"]
    out = ["| scene | what it models | particles | `jsph run` here |", "|---|---|---|---|"]
    for name in SCENE_TEXT:
        if name not in d:
            continue
        c = d[name]
        out.append(f"| `{name}` | {SCENE_TEXT[name]} | {c['particles']:,} | "
                   f"{_duration(c['process_seconds'])} ({c['compile_seconds']:.0f} s compiling) |")
    ms = {cpu({**c["machine"], "avx512": c["machine"].get("avx512", False)}) for c in d.values()}
    loads = [x for c in d.values() for x in (c["load_average_before"][0], c["load_average_after"][0])]
    out += ["", f"One run each with the scene's defaults, `jsph run SCENE --quiet --summary s.json` in a "
            f"fresh process (`python benchmarks/scenes.py`), on a {'; '.join(sorted(ms))} shared with "
            f"other jobs (load average {min(loads):.0f}–{max(loads):.0f})."]
    return "\n".join(out)


def _table3_gap_case():
    """The README's row for Table 3 under adhesion.work = "gap"."""
    d = load("paper_sphere_table3_work_gap.json")
    fin = [r for r in d["table3"] if not _failed(r)]
    cols = sorted({r["G_c"] for r in d["table3"]})
    gcs = ": G_C " + "/".join(f"{g:g}" for g in cols) if len(cols) < len(d["paper_table3"]["G_c"]) else ""
    paper = sum(_paper_cell(d, r) > 1 for r in fin)
    ours = sum(bool(r["sticks"]) for r in fin)
    agree = sum(bool(r["sticks"]) == (_paper_cell(d, r) > 1) for r in fin)
    return (f"Sphere, Table 3, `adhesion.work = \"gap\"` ({len(d['table3'])} cells{gcs})",
            f"sticks in {paper} of them", f"{len(fin)} of {len(d['table3'])} finish, {ours} stick",
            f"{agree} of {len(fin)} cells", "validation.md#table-3-with-the-gap-booking-at-the-papers-resolution")


def _fig8_gap_case():
    """The README's row for Fig. 8 under adhesion.work = "gap" (the full sigma_c sweep)."""
    f8 = load("paper_sphere_fig8_work_gap.json")["fig8"]

    def ends(absorbing):
        by = [r["rebound_over_impact"] for _, r in sorted((r["sigma_c"], r) for r in f8
                                                            if r["absorbing"] == absorbing)]
        return f"{by[0]:.3f} → {by[-1]:.3f}"
    sig = sorted({r["sigma_c"] for r in f8})
    return (f"Sphere, Fig. 8, `adhesion.work = \"gap\"` ({len(sig)} σ_c, "
            f"{sig[0] / 1e6:g}–{sig[-1] / 1e6:g} MPa)", "falls to ≈0.30 of the impact velocity",
            f"falls with σ_c: {ends(False)} (built-in base), {ends(True)} (absorbing)",
            "trend: yes; level: no", "validation.md#readings-of-eq-13")


def paper_cases() -> str:
    """The README's one-line-per-case summary."""
    cyl = load("paper_cylinder_autodt.json")["cases"]
    gapc = load("paper_cylinder_autodt_work_gap.json")["cases"]
    t3 = load("paper_sphere_table3.json")
    f8 = load("paper_sphere_fig8.json")["fig8"]
    a = t3["agreement_with_paper"]
    stuck = [r for r in t3["table3"] if not _failed(r) and r["sticks"]]
    n_stick, v_stick = len(stuck), sorted({r["velocity"] for r in stuck})
    c700 = [r for r in t3["table3"] if int(r["velocity"]) == 700 and not _failed(r)]
    base = [r["rebound_over_impact"] for r in f8 if not r["absorbing"]]
    p700 = min(r["max_plastic_strain"] for r in c700)
    free = [cyl[f"x{s}_free"]["rebound_velocity"] for s in ("1", "10", "100")]
    adh = [cyl[f"x{s}_adhesion"]["rebound_velocity"] for s in ("1", "10", "100")]
    stuck = sum(bool(cyl[f"x{s}_adhesion"]["sticks"]) for s in ("1", "10", "100"))
    rows = [
        ("Two-mass, G_C = 0.2, k = 0 (§3.1, Table 1)", "0.0898 m/s", "0.0883037 (closed form: 0.0883037)",
         "jsph matches the closed form; the paper is 1.7 % off it", "validation.md#two-mass"),
        ("Cylinder, no adhesion, ×1 / ×10 / ×100 (§3.3)", "12 m/s, all sizes",
         f"{free[0]:.2f} m/s, all sizes", "size-independent: yes; value: no (resolution)", "validation.md#cylinder"),
        ("Cylinder, G_C = 0.02 (Figs. 4–6)", "×1, ×10 stick; ×100 leaves at 1.64 m/s",
         f"{' / '.join(f'{v:.2f}' for v in adh)} m/s, {stuck} of 3 stick", "size trend: yes; sticking: no",
         "validation.md#cylinder"),
        ("Cylinder, G_C = 0.02, `adhesion.work = \"gap\"`", "×1, ×10 stick with 5.5 / 55 % consumed; ×100 leaves at 1.64 m/s",
         f"×1, ×10 stick with {100 * gapc['x1_adhesion']['adhesion_energy_consumed_fraction']:.1f} / "
         f"{100 * gapc['x10_adhesion']['adhesion_energy_consumed_fraction']:.0f} % consumed; ×100 leaves at "
         f"{gapc['x100_adhesion']['rebound_velocity']:.2f} m/s", "yes", "validation.md#readings-of-eq-13"),
        ("Sphere, Table 3 (80 cells, §4.4)", "sticks in 36 cells",
         f"{a['cells']} of {a['cells'] + len(a['failed_cells'])} finish, "
         + (f"{n_stick} stick ({', '.join(f'{v:g}' for v in v_stick)} m/s)" if n_stick else "none sticks"),
         f"{a['same_stick_or_bounce']} of {a['cells'] + len(a['failed_cells'])} cells", "validation.md#sphere-table-3"),
        _table3_gap_case(),
        ("Sphere, 700 m/s: p_max, T_max (Figs. 9–11)", "≈1.47, ≈500 K",
         f"{p700:.2f}, {min(r['max_temperature'] for r in c700):.0f} K",
         f"same order; strain {100 * (p700 / 1.47 - 1):.0f} % higher", "validation.md#sphere-figs-9-11"),
        ("Sphere, Fig. 8 (elastic, 20 m/s, σ_c 100–1600 MPa)", "falls to ≈0.30 of the impact velocity",
         f"{_range(base, '{:.3f}')}, flat in σ_c", "no", "validation.md#sphere-fig-8"),
        _fig8_gap_case(),
    ]
    out = ["| case | paper | jsph | agree? | details |", "|---|---|---|---|---|"]
    out += [f"| {c} | {p} | {j} | {ag} | [{l.split('#')[1]}](docs/{l}) |" for c, p, j, ag, l in rows]
    return "\n".join(out)


def work_rules() -> str:
    """The readings of Eq. (13) (adhesion.work) and re-linking on the paper's cylinder, Fig. 8 and
    a Table 3 subset."""
    imp = load("paper_cylinder_autodt.json")["cases"]
    gap = load("paper_cylinder_autodt_work_gap.json")["cases"]
    rel = load("paper_cylinder_autodt_relink.json")["cases"]
    pred = load("paper_cylinder_autodt_work_predicted.json")["cases"]
    paper = load("paper_cylinder_autodt.json")["paper"]

    def cyl(r):
        if r["sticks"]:
            return f"stuck ({100 * r['stuck_fraction']:.0f} %), {100 * r['adhesion_energy_consumed_fraction']:.1f} % consumed"
        return f"leaves at {r['rebound_velocity']:.2f} m/s"
    out = ["| case | paper | `impulse` (default) | `impulse` + `relink` | `gap` | `predicted` |",
           "|---|---|---|---|---|---|"]
    for s_ in ("1", "10", "100"):
        p = (f"stuck, {100 * paper['consumed_fraction'][s_]:g} % consumed" if paper["sticks"][s_]
             else f"leaves at {paper['rebound_x100_adhesion']:g} m/s")
        k = f"x{s_}_adhesion"
        out.append(f"| cylinder ×{s_}, G_C 0.02, 2.5 µm | {p} | {cyl(imp[k])} | {cyl(rel[k])} | "
                   f"{cyl(gap[k])} | {cyl(pred[k])} |")
    qi = load("paper_sphere_quick_work_impulse.json")
    qg = load("paper_sphere_quick_work_gap.json")
    f8g = load("paper_sphere_quick_fig8_work_gap.json")["fig8"]

    def f8(rows, absorbing):
        by = sorted((r["sigma_c"], r) for r in rows if r["absorbing"] == absorbing)
        return ", ".join("stuck" if r["sticks"] else f"{r['rebound_over_impact']:.3f}" for _, r in by)
    sig = ", ".join(f"{sc / 1e6:g}" for sc in sorted({r["sigma_c"] for r in f8g}))
    for absorbing, name in ((False, "built-in base"), (True, "absorbing")):
        out.append(f"| Fig. 8, 5 µm, {name}, σ_c = {sig} MPa: rebound / 20 m/s | falls to ≈0.30 | "
                   f"{f8(qi['fig8'], absorbing)} | — | {f8(f8g, absorbing)} | — |")
    # three sigma_c (100, 400, 1600 MPa), picked from each rule's sweep
    sig_p = [1e8, 4e8, 1.6e9]
    f8pp = [r for r in load("paper_sphere_fig8_work_predicted.json")["fig8"] if r["sigma_c"] in sig_p]
    f8pg = [r for r in load("paper_sphere_fig8_work_gap.json")["fig8"] if r["sigma_c"] in sig_p]
    f8pi = [r for r in load("paper_sphere_fig8.json")["fig8"] if r["sigma_c"] in sig_p]
    f8pr = [r for r in load("paper_sphere_fig8_relink.json")["fig8"] if r["sigma_c"] in sig_p]
    for absorbing, name in ((False, "built-in base"), (True, "absorbing")):
        out.append(f"| Fig. 8, 2.5 µm, {name}, σ_c = {', '.join(f'{x / 1e6:g}' for x in sig_p)} MPa: "
                   f"rebound / 20 m/s | falls to ≈0.30 | {f8(f8pi, absorbing)} | "
                   f"{f8(f8pr, absorbing)} | {f8(f8pg, absorbing)} | {f8(f8pp, absorbing)} |")

    def t3(d):
        cells = d["table3"]
        a = d["agreement_with_paper"]
        paper_rule = sum(r["stuck_fraction_of_max"] > 0.01 for r in cells)
        return (f"sticks in {sum(bool(r['sticks']) for r in cells)} of {len(cells)} "
                f"(paper's reading of the 1 % rule: {paper_rule}); agrees with the paper in "
                f"{a['same_stick_or_bounce']} of {a['cells']}")
    vel = sorted({int(r["velocity"]) for r in qg["table3"]})
    gcs = sorted({r["G_c"] for r in qg["table3"]})
    out.append(f"| Table 3, 5 µm, {'/'.join(map(str, vel))} m/s × G_C {'/'.join(f'{g:g}' for g in gcs)} | "
               f"sticks in {sum(1 for r in qg['table3'] if _paper_cell(qg, r) > 1)} of {len(qg['table3'])} | "
               f"{t3(qi)} | — | {t3(qg)} | — |")
    # Table 3 at the paper's resolution: the columns of the predicted run, from all three bookings
    tp = load("paper_sphere_table3_work_predicted.json")
    keys = {(int(r["velocity"]), r["G_c"]) for r in tp["table3"]}

    def subset(d):
        cells = [r for r in d["table3"] if (int(r["velocity"]), r["G_c"]) in keys]
        return {"table3": cells, "agreement_with_paper": {
            "cells": len(cells), "same_stick_or_bounce": sum(
                bool(r["sticks"]) == (_paper_cell(d, r) > 1) for r in cells)}}
    t3i, t3g = subset(load("paper_sphere_table3.json")), subset(load("paper_sphere_table3_work_gap.json"))
    vel = sorted({v for v, _ in keys})
    gcs = sorted({g for _, g in keys})
    out.append(f"| Table 3, 2.5 µm, {vel[0]}–{vel[-1]} m/s × G_C {'/'.join(f'{g:g}' for g in gcs)} | "
               f"sticks in {sum(1 for r in tp['table3'] if _paper_cell(tp, r) > 1)} of {len(keys)} | "
               f"{t3(t3i)} | {t3(subset(load('paper_sphere_table3_relink.json')))} | {t3(t3g)} | "
               f"{t3(subset(tp))} |")
    walls = [r["wall_seconds"] for d in (gap, rel) for r in d.values()]
    out += ["", "Cylinder: float64, run.cfl 0.2 for the paper's 0.14 µs × size, "
            f"{min(walls):.0f}–{max(walls):.0f} s per run; sphere at 5 µm: `--quick` (81 + 338 "
            "particles), `geometry.placement = \"centred\"`; sphere at 2.5 µm: the paper's "
            "resolution, Fig. 8's impulse runs centred with plain contact sweeps, all other runs "
            "with the scene's defaults."]
    return "\n".join(out)


def _paper_cell(d, r):
    pt = d["paper_table3"]
    return pt["percent"][pt["velocities"].index(int(r["velocity"]))][pt["G_c"].index(r["G_c"])]


TABLES = {
    "work_rules": (work_rules, ["paper_cylinder_autodt.json", "paper_cylinder_autodt_work_gap.json",
                                "paper_cylinder_autodt_relink.json", "paper_sphere_quick_work_impulse.json",
                                "paper_sphere_quick_work_gap.json", "paper_sphere_quick_fig8_work_gap.json",
                                "paper_sphere_fig8.json", "paper_sphere_fig8_work_gap.json",
                                "paper_cylinder_autodt_work_predicted.json",
                                "paper_sphere_fig8_work_predicted.json",
                                "paper_sphere_table3_work_predicted.json",
                                "paper_sphere_table3.json", "paper_sphere_table3_work_gap.json",
                                "paper_sphere_fig8_relink.json", "paper_sphere_table3_relink.json"]),
    "paper_cases": (paper_cases, ["paper_cylinder_autodt.json", "paper_cylinder_autodt_work_gap.json",
                                  "paper_sphere_table3.json", "paper_sphere_fig8.json",
                                  "paper_sphere_table3_work_gap.json", "paper_sphere_fig8_work_gap.json"]),
    "table3": (table3, ["paper_sphere_table3.json"]),
    "table3_default": (table3_default, ["paper_sphere_table3_default_hourglass.json"]),
    "cylinder": (cylinder, ["paper_cylinder_autodt.json"]),
    "fig8": (fig8, ["paper_sphere_fig8.json"]),
    "stability": (stability, ["stability.json"]),
    "time_step": (time_step, ["time_step.json"]),
    "hourglass": (hourglass, ["hourglass.json"]),
    "vs_lammps": (vs_lammps, ["vs_lammps_recompute.json", "vs_lammps_avx2.json"]),
    "scaling": (scaling, ["scaling.json"]),
    "pair_loops": (pair_loops, ["pair_loops_recompute.json"]),
    "slot_unroll": (slot_unroll, ["slot_unroll.json"]),
    "gradients": (gradients, ["gradients.json"]),
    "gradients_plastic": (gradients_plastic, ["gradients_plastic.json"]),
    "gradients_plastic_quick": (gradients_plastic_quick, ["gradients_plastic_quick.json"]),
    "gradients_plastic_reverse": (gradients_plastic_reverse, ["gradients_plastic_reverse.json"]),
    "tangents_reference": (tangents_reference, ["tangents_reference.json"]),
    "calibrate_iteration": (calibrate_iteration, ["calibrate_iteration.json"]),  # + _avx2
    "sweep": (sweep, ["sweep.json"]),
    "accuracy": (accuracy, ["accuracy.json"]),
    "scenes": (scenes, ["scenes.json"]),
    "contact_solve": (contact_solve, ["contact_solve.json"]),
    "convergence": (convergence, ["convergence.json"]),
    "table3_work_gap": (table3_work_gap, ["paper_sphere_table3_work_gap.json"]),
    "table3_work_predicted": (table3_work_predicted, ["paper_sphere_table3_work_predicted.json"]),
    "table3_relink": (table3_relink, ["paper_sphere_table3_relink.json"]),
    "collapse": (collapse, ["convergence.json"]),
}


def render(text: str, problems: list, path: pathlib.Path) -> str:
    def sub(m):
        name = m.group(2)
        if name not in TABLES:
            problems.append(f"{path.name}: unknown table {name!r} (known: {', '.join(TABLES)})")
            return m.group(0)
        fn, files = TABLES[name]
        missing = [p for p in files if not (RESULTS / p).exists()]
        if missing:
            problems.append(f"{path.name}: table {name!r} needs benchmarks/results/{missing[0]}, which is missing")
            return m.group(0)
        return m.group(1) + fn().rstrip("\n") + "\n" + m.group(4)
    return MARKER.sub(sub, text)


def update(check: bool) -> int:
    problems, stale = [], []
    for path in DOCS:
        if not path.exists():
            continue
        old = path.read_text()
        new = render(old, problems, path)
        if new != old:
            stale += [f"{path.relative_to(ROOT)}: table {m.group(2)!r}"
                      for m, n in zip(MARKER.finditer(old), MARKER.finditer(new)) if m.group(0) != n.group(0)]
            if not check:
                path.write_text(new)
    for p in problems:
        print(p, file=sys.stderr)
    if check:
        for s in stale:
            print(f"{s} differs from its JSON; run python benchmarks/report.py", file=sys.stderr)
        return 1 if stale or problems else 0
    for s in stale:
        print(f"rewrote {s}")
    return 1 if problems else 0


def raw(path: pathlib.Path) -> None:
    def walk(x, prefix=""):
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{prefix}.{k}" if prefix else str(k))
        elif isinstance(x, list) and x and isinstance(x[0], (dict, list)):
            for i, v in enumerate(x):
                walk(v, f"{prefix}[{i}]")
        else:
            print(f"{prefix} = {x}")
    walk(json.loads(path.read_text()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table is stale")
    ap.add_argument("--list", action="store_true", help="the table names and their JSON files")
    ap.add_argument("--raw", type=pathlib.Path, help="print every field of one result JSON")
    a = ap.parse_args(argv)
    if a.list:
        for name, (_, files) in TABLES.items():
            print(f"{name}: {', '.join(files)}")
        return 0
    if a.raw:
        raw(a.raw)
        return 0
    return update(a.check)


if __name__ == "__main__":
    sys.exit(main())
