"""Writes notebooks/sticking_window.ipynb (run from the repository root)."""
import nbformat as nbf

nb = nbf.v4.new_notebook()
cells = []
md = lambda t: cells.append(nbf.v4.new_markdown_cell(t))
code = lambda t: cells.append(nbf.v4.new_code_cell(t))
md("""# Fitting a bond law to a sticking window

What this shows, in three parts:

1. **The bond law.** `adhesion.law = "exponential"`: a link holds its pair shut until the pull
   reaches S·t(δ_max), t = σ_c exp(−δ_max/δ_c), G_c = σ_c δ_c, and softens as it opens. Unlike the
   paper's rigid link, the energy it takes to break is G_c·S whatever the time step (checked here on
   the two-mass problem of §3.1, against G_c·S).
2. **The fits at full size**, read from `benchmarks/results/calibrate_window*.json`
   (`python benchmarks/calibrate_window.py [--quick]`): the aluminium window (sticks from 650 m/s
   up, no upper bound) and the paper's claim (400–700 m/s), with the hard check at the fitted
   parameters: per velocity the outcome, the signed sticking margin and whether it agrees.
3. **A fit you can rerun here**: `jsph.runs.calibrate.calibrate` on the plane-strain disc
   (`disc2d`), logistic loss on the margin, forward-mode gradients, Adam on log-parameters within
   bounds.

How long: with `QUICK = True` (what the test suite sets through `JSPH_NOTEBOOK_QUICK=1`) about a
minute on two cores; the full settings of part 3 (the sphere at 5 µm, eight velocities) take about
an hour there.""")
code("""import json, math, os, pathlib, time
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import jax
jax.config.update("jax_enable_x64", True)
import jsph
from jsph.runs import calibrate, driver

QUICK = os.environ.get("JSPH_NOTEBOOK_QUICK", "0") == "1"
RESULTS = pathlib.Path(jsph.__file__).resolve().parents[1] / "benchmarks" / "results"
print("quick" if QUICK else "full", "settings; JAX", jax.__version__)""")
md("## 1. The bond law and its pull-off energy")
code("""sigma_c, G_c = 0.5, 0.2            # the two-mass problem's units: force cap F_c, link energy (S = 1)
d_c = G_c / sigma_c
delta = np.linspace(0, 8 * d_c, 200)
lost = {}
for dt in (1e-3, 2.5e-4):
    flat = jsph.load_scene("two-mass", [("run.t_end", 12.0), ("run.dt", dt), ("adhesion.law", "exponential"),
                                        ("adhesion.sigma_c", sigma_c), ("adhesion.G_c", G_c)])
    r = driver.run(jsph.build(flat), progress=False)
    v = np.asarray(r.state.v)[:, 2]
    V1, v1 = 1 / 3, -2 / 3                 # Eq. (14): M = 1, m = 2, V0 = -1
    lost[dt] = 0.5 * V1**2 + 0.5 * 2 * v1**2 - (0.5 * v[0] ** 2 + 0.5 * 2 * v[1] ** 2)
fig, ax = plt.subplots(figsize=(5, 3.2))
ax.plot(delta / d_c, sigma_c * np.exp(-delta / d_c), label="t(δ) = σ_c exp(−δ/δ_c)")
ax.axvline(math.log(1e3), color="k", ls=":", lw=0.8, label="break (t = 1e-3 σ_c)")
ax.set_xlabel("opening δ / δ_c"); ax.set_ylabel("traction"); ax.legend(); fig.tight_layout(); plt.show()
for dt, e in lost.items():
    print(f"dt = {dt:g}: kinetic energy taken by the link {e:.5f}, G_c S (1 - 1e-3) = {G_c * (1 - 1e-3):.5f}")
    assert abs(e / (G_c * (1 - 1e-3)) - 1) < 0.02""")
md("## 2. The full-size fits (from the benchmark's JSON)")
code("""files = [RESULTS / "calibrate_window.json", RESULTS / "calibrate_window_quick.json"]
files = [f for f in files if f.exists()]
if not files:
    print("no results yet: run python benchmarks/calibrate_window.py --quick")
else:
    data = json.loads(files[0].read_text())
    print(files[0].name, "-", data["resolution"], "- fitted", data["fit"])
    fig, axes = plt.subplots(1, len(data["windows"]), figsize=(5.5 * len(data["windows"]), 3.6), squeeze=False)
    for ax, (name, w) in zip(axes[0], data["windows"].items()):
        rows = sorted(w["hard_check"], key=lambda r: r["impact.velocity"])
        v = [r["impact.velocity"] for r in rows]
        mg = [r["sticking_margin"] for r in rows]
        ax.plot(v, mg, "k-", lw=0.8)
        for r in rows:
            ax.plot(r["impact.velocity"], r["sticking_margin"], "o" if r["outcome"] == "stick" else "x",
                    color="g" if r["agrees"] else "r", ms=8)
        lo, hi = w["window"]
        ax.axvspan(lo, min(hi, max(v) + 50), color="g", alpha=0.1)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{name}: window {lo:g}-{hi:g} m/s; agree {w['agree'][0]}/{w['agree'][1]}", fontsize=9)
        ax.set_xlabel("impact velocity [m/s]"); ax.set_ylabel("sticking margin (o stick, x not)")
        print(name, "fitted", {k: f"{x:.4g}" for k, x in w["fitted"].items()},
              f"loss {w['loss_start']:.3g} -> {w['loss_fitted']:.3g},",
              f"{w['seconds_per_iteration']:.0f} s per iteration")
    fig.tight_layout(); plt.show()""")
md("## 3. A fit you can rerun here")
code("""if QUICK:
    base = ["discretization.spacing=5e-6", "run.t_end=1.2e-7"]
    scene, velocities, check, iterations = "disc2d", [300.0, 800.0], [650.0], 2
else:
    base = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]", "run.t_end=2e-7"]
    scene, velocities, check, iterations = "sphere", [300.0, 400.0, 500.0, 600.0, 700.0, 800.0, 900.0, 1000.0], [650.0, 750.0], 10
flat = jsph.load_scene(scene, base + ["adhesion.law='exponential'", "adhesion.sigma_c=3e8", "adhesion.G_c=20"])
t0 = time.time()
fit = calibrate.calibrate(flat, velocities, window=(650.0, math.inf), fit=["adhesion.G_c", "adhesion.sigma_c"],
                          iterations=iterations, learning_rate=0.3, check_velocities=check, log=print)
print(f"{time.time() - t0:.0f} s; fitted", fit["params"])
for r in fit["hard_check"]:
    print(f"{r['impact.velocity']:6.0f} m/s  {r['outcome']:14s} margin {r['sticking_margin']:+7.3f}  "
          f"{'in' if r['in_window'] else 'out of'} window, agrees: {r['agrees']}")
hist = fit["history"]
assert all(np.isfinite(h["loss"]) for h in hist)
assert all(np.isfinite(list(h["gradients"].values())).all() for h in hist[:-1])
assert any(abs(g) > 0 for g in hist[0]["gradients"].values())   # the margin carries a gradient
fig, ax = plt.subplots(figsize=(5, 3.2))
ax.plot([h["iteration"] for h in hist], [h["loss"] for h in hist], "o-")
ax.set_xlabel("iteration"); ax.set_ylabel("logistic loss on the margin"); fig.tight_layout(); plt.show()""")
nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
nbf.write(nb, "notebooks/sticking_window.ipynb")
