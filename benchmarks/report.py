"""Markdown tables from the benchmark JSONs (for docs/benchmarks.md and the README).

    python benchmarks/report.py                       # all results found in benchmarks/results
    python benchmarks/report.py results/vs_lammps.json
"""
from __future__ import annotations

import json
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
RESULTS = HERE / "results"


def _g(v, fmt="{:.3g}"):
    if v is None:
        return "—"
    if isinstance(v, str):
        return v
    return fmt.format(v)


def machine_line(m: dict) -> str:
    shared = f"; **shared** while timing: {m.get('shared_note')}" if m.get("shared") else ""
    load = m.get("load_average_at_start"), m.get("load_average_at_end")
    ld = ""
    if load[0]:
        ld = f"; load average {load[0][0]:.1f} at start" + (f", {load[1][0]:.1f} at end" if load[1] else "")
    return (f"Machine: {m.get('cpu_model')}, {m.get('logical_cores')} cores, {m.get('memory_gib')} GiB, "
            f"jax {m.get('jax')}, jsph {m.get('jsph_commit')}, {m.get('date_utc')}{ld}{shared}.")


def vs_lammps(doc: dict) -> str:
    out = [machine_line(doc["machine"]), ""]
    inst = doc.get("lammps_install", {})
    if inst.get("lammps_version"):
        out.append(f"LAMMPS {inst['lammps_version']} (wheel {inst['lammps_wheel']}), mpich {inst['mpich_wheel']}.")
        out.append("")
    out += ["| case | particles | steps | dt [s] | code | particle-steps/s | run [s] | jsph / this | "
            "rebound [m/s] | crater [um] | max plastic strain |",
            "| --- | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, c in doc.get("cases", {}).items():
        if c.get("skipped"):
            out.append(f"| {name} | | | | failed: {c.get('reason')} | | | | | | |")
            continue
        head = f"| {name} | {c['particles']} | {c['steps']} | {c['dt']:.3g} "
        j = c.get("jsph", {})
        if j.get("skipped"):
            out.append(head + f"| jsph | skipped: {j.get('reason')} | | | | | |")
        else:
            out.append(head + f"| jsph ({j.get('precision')}) | {_g(j.get('particle_steps_per_second'))} | "
                       f"{_g(j.get('wall_seconds'))} | 1 | {_g(j.get('rebound_velocity'))} | "
                       f"{_g(None if j.get('crater_depth') is None else 1e6 * j['crater_depth'])} | "
                       f"{_g(j.get('max_plastic_strain'))} |")
        for r, lm in c.get("lammps", {}).items():
            if lm.get("skipped"):
                out.append(f"| | | | | LAMMPS {r} rank | failed: {lm.get('reason', '')[:80]} | | | | | |")
                continue
            ratio = c.get("throughput_ratio", {}).get(f"jsph_over_lammps_{r}rank")
            out.append(f"| | | | | LAMMPS SMD, {r} rank{'s' if r != '1' else ''} | "
                       f"{_g(lm.get('particle_steps_per_second'))} | {_g(lm.get('loop_seconds'))} | "
                       f"{_g(ratio, '{:.2f}')} | {_g(lm.get('rebound_velocity'))} | "
                       f"{_g(None if lm.get('crater_depth') is None else 1e6 * lm['crater_depth'])} | "
                       f"{_g(lm.get('max_plastic_strain'))} |")
        nc = c.get("jsph_step_without_contact")
        if nc and not nc.get("skipped"):
            out.append(f"| | | {nc['steps']} | | jsph, contact off (cost reference) | "
                       f"{_g(nc.get('particle_steps_per_second'))} | {_g(nc.get('wall_seconds'))} | | | | |")
    return "\n".join(out)


def accuracy(doc: dict) -> str:
    out = [machine_line(doc["machine"]), ""]
    for name, c in doc.get("cases", {}).items():
        out.append(f"**{name}**" + (f" — ![{name}](../benchmarks/results/{c['png']})" if c.get("png") else ""))
        out.append("")
        if name == "two_mass":
            for k, r in c.get("reference", {}).items():
                out.append(f"- reference {k}: {_g(r.get('rebound_velocity'), '{:.5f}')} ({r.get('method', r.get('reason'))})")
            out.append("")
        pts = c.get("points", []) + c.get("lammps_points", [])
        cols = ["code", "precision", "config", "spacing", "cfl", "dt", "particles", "steps", "value",
                "frequency", "rebound_velocity", "max_plastic_strain", "error", "wall_seconds",
                "rebound_vs_lammps_same_resolution"]
        cols = [k for k in cols if any(k in p for p in pts)]
        if pts:
            out.append("| " + " | ".join(cols) + " | status |")
            out.append("|" + " --- |" * (len(cols) + 1))
            for p in pts:
                cells = []
                for k in cols:
                    v = p.get(k)
                    cells.append(_g(v, "{:.4g}") if not isinstance(v, str) else v)
                st = "ok" if p.get("ok") else f"failed: {str(p.get('reason', p.get('run_error')))[:70]}"
                out.append("| " + " | ".join(cells) + f" | {st} |")
        for f in c.get("failures", []):
            out.append(f"- failure ({f.get('precision')}): {f.get('reason')}")
        out.append("")
    return "\n".join(out)


def scaling(doc: dict) -> str:
    out = [machine_line(doc["machine"]), "",
           "| precision | particles | steps | us/step | ns/particle-step | particle-steps/s |",
           "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for prec, pts in doc.get("series", {}).items():
        for p in pts:
            if p.get("ok"):
                out.append(f"| {prec} | {p['particles']} | {p['steps']} | {p['us_per_step']:.4g} | "
                           f"{p['ns_per_particle_step']:.3g} | {p['particle_steps_per_second']:.3g} |")
            else:
                out.append(f"| {prec} | {p.get('requested_particles')} | | failed: {p.get('reason')} | | |")
    out.append("")
    out.append("Fitted exponent p (cost ~ N^p): " + ", ".join(
        f"{k} {v:.2f}" for k, v in doc.get("exponent", {}).items() if v is not None))
    return "\n".join(out)


def main(argv=None):
    paths = [pathlib.Path(a) for a in (argv or sys.argv[1:])] or sorted(RESULTS.glob("*.json"))
    for p in paths:
        doc = json.loads(p.read_text())
        kind = doc.get("benchmark", "")
        print(f"### {p.name}\n")
        if "LAMMPS" in kind:
            print(vs_lammps(doc))
        elif "error against wall time" in kind:
            print(accuracy(doc))
        elif "cost per step" in kind:
            print(scaling(doc))
        print()


if __name__ == "__main__":
    main()
