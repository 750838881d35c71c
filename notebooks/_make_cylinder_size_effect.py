"""Writes cylinder_size_effect.ipynb (run: python notebooks/_make_cylinder_size_effect.py)."""
import pathlib

import nbformat as nbf

nb = nbf.v4.new_notebook()
cells = []
md = lambda t: cells.append(nbf.v4.new_markdown_cell(t))
code = lambda t: cells.append(nbf.v4.new_code_cell(t))

md("""# The cylinder size effect (Profizi et al. 2016, §3.3, Figs. 4–6)

An elastic aluminium cylinder (R 12.5 µm, H 16.67 µm) hits a larger cylinder at 20 m/s, at three
sizes (×1, ×10, ×100: every length, the spacing and the time step scaled together), without
adhesion and with a rigid cohesive link of G_C = 0.02 J/m² (no σ_c cap). The notebook plots

- **Fig. 4**: the adhesion energy still available in the links, over the energy ever formed;
- **Fig. 5**: the mean gap over the linked pairs, in spacings;
- **Fig. 6**: kinetic and internal energy of each body (×10 and ×100);

and prints the rebound velocities beside the paper's (12 m/s for every size without adhesion;
×1 and ×10 stay stuck with adhesion, ×100 leaves at 1.64 m/s).

Without adhesion the problem has no length scale, so the three sizes must give the same rebound:
the notebook asserts it. The cohesive zone brings one (G_C / E), which is where the size effect
comes from.

**How long it takes.** `JSPH_NOTEBOOK_QUICK=1` (what the test suite sets) runs the six cases at
5 µm spacing (314 particles) to 40 ns × size: 73 s of CPU time in all, measured on a 2-core AMD
EPYC (4 minutes of wall time there with the machine shared at load 16). The default is the
paper's resolution (2.5 µm, 3,090 particles, 0.14 µs × size, 1,660 steps per case): 20 minutes on
a 2-core Intel Xeon with AVX-512.
`python benchmarks/paper_cylinder.py --auto-dt` is the same study as a script; its committed result
is `benchmarks/results/paper_cylinder_autodt.json`.""")

code("""import os, time
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import jsph
from jsph.runs import driver

QUICK = os.environ.get("JSPH_NOTEBOOK_QUICK", "0") == "1"
SCALES = [1.0, 10.0, 100.0]
SPACING = 5e-6 if QUICK else 2.5e-6
T_END = 4e-8 if QUICK else 20000 * 7e-12      # x scale; the paper's 20,000 steps of 7e-12 s
PAPER = {"rebound_no_adhesion": 12.0, "sticks": {1.0: True, 10.0: True, 100.0: False},
         "rebound_x100_adhesion": 1.64}""")

code("""def run_case(scale, adhesion):
    flat = jsph.load_scene("cylinder", [
        ("geometry.scale", scale), ("adhesion.enabled", adhesion),
        ("numerics.precision", "float64"), ("discretization.spacing", SPACING),
        ("geometry.gap", 0.01 if QUICK else 0.02), ("run.t_end", T_END * scale),
        ("run.record_every", 2)])
    res = driver.run(jsph.build(flat), progress=False)
    s, ser = res.summary, res.series
    return {"scale": scale, "adhesion": adhesion, "summary": s,
            "step": np.asarray(ser["step"]),
            "available": np.asarray(ser["adhesion_available"]),
            "formed": np.asarray(ser["adhesion_formed"]),
            "mean_gap": np.asarray(ser["mean_gap"]),
            "kinetic": np.asarray(ser["kinetic"]), "internal": np.asarray(ser["internal"])}

t0 = time.perf_counter()
runs = [run_case(sc, adh) for sc in SCALES for adh in (False, True)]
print(f"{len(runs)} runs in {time.perf_counter() - t0:.1f} s, "
      f"{runs[0]['summary']['particles']} particles each")""")

code("""print(f"{'case':<16} {'rebound [m/s]':>14} {'stuck':>7} {'consumed':>9}   paper")
for r in runs:
    s = r["summary"]
    if r["adhesion"]:
        paper = "stuck" if PAPER["sticks"][r["scale"]] else f"leaves at {PAPER['rebound_x100_adhesion']} m/s"
    else:
        paper = f"{PAPER['rebound_no_adhesion']} m/s"
    print(f"x{r['scale']:<4g} {'adhesion' if r['adhesion'] else 'free':<10} "
          f"{s['rebound_velocity']:14.3f} {100 * s['stuck_fraction']:6.1f}% "
          f"{100 * s['adhesion_energy_consumed_fraction']:8.1f}%   {paper}")""")

code("""adh = [r for r in runs if r["adhesion"]]
fig, ax = plt.subplots(1, 2, figsize=(11, 4))
for r in adh:
    ax[0].plot(r["step"], r["available"] / max(r["formed"].max(), 1e-300), label=f"x{r['scale']:g}")
    ax[1].plot(r["step"], r["mean_gap"] / (r["scale"] * SPACING), label=f"x{r['scale']:g}")
ax[0].set(xlabel="step", ylabel="available / formed adhesion energy", title="Fig. 4: adhesion energy available")
ax[1].set(xlabel="step", ylabel="mean gap over linked pairs / spacing", title="Fig. 5: mean gap")
for a in ax: a.legend()
fig.tight_layout()""")

code("""sel = [r for r in runs if r["scale"] in (10.0, 100.0)]
fig, axes = plt.subplots(1, len(sel), figsize=(4 * len(sel), 3.6), squeeze=False)
for a, r in zip(axes[0], sel):
    e0 = r["kinetic"][0].sum()
    for b, name in ((0, "impactor"), (1, "target")):
        a.plot(r["step"], r["kinetic"][:, b] / e0, label=f"kinetic {name}")
        a.plot(r["step"], r["internal"][:, b] / e0, "--", label=f"internal {name}")
    a.set_title(f"x{r['scale']:g} {'with' if r['adhesion'] else 'without'} adhesion", fontsize=9)
    a.set_xlabel("step")
axes[0][0].set_ylabel("energy / initial kinetic"); axes[0][0].legend(fontsize=7)
fig.suptitle("Fig. 6: energies per body"); fig.tight_layout()""")

md("""**Checks.** Without adhesion the three sizes are the same problem in other units (elasticity
and the artificial viscosity have no length scale when the spacing and the step scale with the
body), so their rebounds must agree to round-off; with adhesion the larger bodies must lose less
(the links' energy G_C·S grows as size² in 3-D, the kinetic energy as size³). Every run must close
its energy balance.""")

code("""free = np.array([r["summary"]["rebound_velocity"] for r in runs if not r["adhesion"]])
with_adh = np.array([r["summary"]["rebound_velocity"] for r in adh])
assert np.ptp(free) <= 1e-6 * abs(free).max(), free            # scale-free without adhesion
assert np.all(np.diff(with_adh) > 0), with_adh                  # smaller cylinders lose more
assert np.all(with_adh < free.max()), (with_adh, free)
for r in runs:
    assert abs(r["summary"]["energy"]["balance_error"]) < 1e-2, r["summary"]["energy"]
print("rebound without adhesion:", free, "\\nwith adhesion:", with_adh)""")

nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
nbf.write(nb, pathlib.Path(__file__).with_name("cylinder_size_effect.ipynb"))
