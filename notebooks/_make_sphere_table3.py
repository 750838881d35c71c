"""Writes sphere_table3.ipynb (run: python notebooks/_make_sphere_table3.py)."""
import pathlib

import nbformat as nbf

nb = nbf.v4.new_notebook()
cells = []
md = lambda t: cells.append(nbf.v4.new_markdown_cell(t))
code = lambda t: cells.append(nbf.v4.new_code_cell(t))

md("""# The Cold Spray sphere: Table 3 and Figs. 9–11 (Profizi et al. 2016, §4.4)

An aluminium sphere (R 12.5 µm, Johnson–Cook with adiabatic heating) hits an aluminium block at
100–1000 m/s with G_C = 0.002–0.05 J/m². The paper's Table 3 gives the share of the impactor's
nodes still stuck at the end (0.35 µs); its Figs. 9–11 show the deformed particle coloured by
plastic strain, von Mises stress and temperature. This notebook

1. draws **Table 3** from the committed result of the whole table at the paper's resolution
   (`benchmarks/results/paper_sphere_table3.json`, 80 runs), beside the paper's, and counts the
   cells where stick/bounce agrees;
2. plots the peak plastic strain, temperature and rebound velocity against the impact velocity
   from the same file;
3. reruns three impacts (300, 600, 700 m/s at G_C = 0.02 J/m²) and draws **Figs. 9–11**, the
   deformed shapes in the slice |y| < one spacing.

**How long it takes.** Parts 1–2 read a JSON (a second). Part 3 with `JSPH_NOTEBOOK_QUICK=1`
(what the test suite sets) runs at 5 µm spacing on a 40 × 40 × 20 µm block: the whole notebook
takes 28 s of CPU time, measured on a 2-core AMD EPYC (100 s of wall time there with the machine
shared at load 15). The default is the paper's resolution (2.5 µm, 17,007 particles): each impact
took about 2 minutes on a 2-core Intel Xeon with AVX-512. The whole table is `python benchmarks/paper_sphere.py --only table3 --jobs 2 --cfl 0.4
--set 'numerics.hourglass_form="energy"' --tag table3` (20 minutes on a 2-core Intel Xeon with
AVX-512).""")

code("""import json, os, pathlib, time
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import jsph
from jsph.runs import driver
from jsph.cli.plot import deformed_shapes

QUICK = os.environ.get("JSPH_NOTEBOOK_QUICK", "0") == "1"
RESULTS = pathlib.Path(jsph.__file__).resolve().parents[1] / "benchmarks" / "results"
d = json.loads((RESULTS / "paper_sphere_table3.json").read_text())
print(d["machine"]["cpu"], "|", ", ".join(d["sets"]), "| run.cfl", d["cfl"],
      f"| {d['table3_seconds'] / 60:.1f} min for {len(d['table3'])} runs")""")

md("""## 1. Table 3

"Sticks" means more than 1 % of the impactor's nodes still linked at the end (the paper's rule,
§4.4). Gray cells: the run stopped with an error.""")

code("""pt = d["paper_table3"]
V, G = pt["velocities"], pt["G_c"]
paper = np.array(pt["percent"])
ours = np.full(paper.shape, np.nan)
for r in d["table3"]:
    i, j = V.index(int(r["velocity"])), G.index(r["G_c"])
    if not r.get("error"):
        ours[i, j] = 100 * (r["stuck_fraction"] or 0.0)
finished = np.isfinite(ours)
agree = finished & ((ours > 1) == (paper > 1))
print(f"{finished.sum()} of {ours.size} runs finished; stick/bounce agrees in {agree.sum()}; "
      f"jsph sticks in {(ours > 1).sum()} cells, the paper in {(paper > 1).sum()}")

fig, ax = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
for a, data, title in ((ax[0], ours, "jsph"), (ax[1], paper, "Profizi et al. 2016, Table 3")):
    im = a.imshow(data, origin="lower", vmin=0, vmax=60, aspect="auto")
    a.set_xticks(range(len(G)), [f"{g:g}" for g in G], rotation=45)
    a.set_yticks(range(len(V)), [str(v) for v in V])
    a.set(xlabel="G_c [J/m²]", ylabel="impact velocity [m/s]", title=title)
    for i in range(len(V)):
        for j in range(len(G)):
            if np.isfinite(data[i, j]):
                a.text(j, i, f"{data[i, j]:.0f}", ha="center", va="center", fontsize=7,
                       color="w" if data[i, j] < 30 else "k")
fig.colorbar(im, ax=ax, label="% of impactor nodes stuck at the end")""")

code("""# the file's own count of the agreement must be the one recomputed here from its cells
assert agree.sum() == d["agreement_with_paper"]["same_stick_or_bounce"], d["agreement_with_paper"]""")

md("""## 2. Peak plastic strain, temperature and rebound against the impact velocity

The paper reads ≈1.47 and ≈500 K off its Figs. 9–11 at 700 m/s (the peak sits at the jetting
rim, a few particles). Each point is the range over the eight G_C columns.""")

code("""rows = [r for r in d["table3"] if not r.get("error")]
fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
for a, key, label in ((ax[0], "max_plastic_strain", "peak plastic strain"),
                      (ax[1], "max_temperature", "peak temperature [K]"),
                      (ax[2], "rebound_velocity", "rebound velocity [m/s]")):
    for v in V:
        vals = [r[key] for r in rows if int(r["velocity"]) == v]
        a.plot([v] * len(vals), vals, "k.", ms=4)
    a.set(xlabel="impact velocity [m/s]", ylabel=label)
ax[0].plot([700], [1.47], "r*", ms=12, label="paper, 700 m/s"); ax[0].legend()
ax[1].plot([700], [500], "r*", ms=12)
fig.tight_layout()""")

md("""## 3. Figs. 9–11: deformed shapes, rerun here

Quick mode runs the same protocol (Johnson–Cook with heating, reference updates, the run stops
once the particle has left the substrate) on a coarse grid: the shapes are coarse, the trends
(more strain and heat at higher velocity, a jetting rim from 600 m/s on) are the same.""")

code("""SETS = (["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]"] if QUICK else [])
SETS += ["run.stop_when_separated=true", "run.chunk=250", "adhesion.G_c=0.02", "run.t_end=3.5e-7"]
states, summaries = {}, {}
t0 = time.perf_counter()
for v in (300, 600, 700):
    res = driver.run(jsph.build(jsph.load_scene("sphere", SETS + [f"impact.velocity={v}"])), progress=False)
    states[v], summaries[v] = res, res.summary
    s = res.summary
    print(f"{v} m/s: {s['particles']} particles, {s['steps']} steps, rebound {s['rebound_velocity']:.2f} m/s, "
          f"p_max {s['max_plastic_strain']:.2f}, T_max {s['max_temperature']:.0f} K, "
          f"stuck {100 * s['stuck_fraction']:.1f} %, balance {100 * s['energy']['balance_error']:+.3f} %")
print(f"{time.perf_counter() - t0:.1f} s")""")

code("""fig = deformed_shapes(states)
plt.show()""")

md("""**Checks.** Every run closes its energy balance (the work of every term is booked), and a
faster impact deforms and heats the particle more: peak plastic strain and temperature grow with
the velocity, and the temperature rise follows the plastic work (Johnson–Cook heating,
ΔT = β W_p / (ρ c_p) with β = 0.9, so no heating without plastic strain).""")

code("""p = [summaries[v]["max_plastic_strain"] for v in (300, 600, 700)]
T = [summaries[v]["max_temperature"] for v in (300, 600, 700)]
for v, s in summaries.items():
    assert abs(s["energy"]["balance_error"]) < 1e-2, (v, s["energy"])
assert p[0] < p[1] < p[2], p
assert T[0] < T[1] < T[2], T
assert T[0] > 300.0, T""")

nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
nbf.write(nb, pathlib.Path(__file__).with_name("sphere_table3.ipynb"))
