import nbformat as nbf
nb = nbf.v4.new_notebook()
cells = []
md = lambda t: cells.append(nbf.v4.new_markdown_cell(t))
code = lambda t: cells.append(nbf.v4.new_code_cell(t))
md("""# Calibrating the adhesion energy G_c by gradients

jsph differentiates a whole impact simulation (contact, cohesive links, plasticity) with respect to
its parameters. This notebook

1. checks a gradient against central finite differences (what `jsph grad` does),
2. generates 'observations' with a known G_c* on the plane-strain disc scene (`disc2d`),
3. recovers G_c* with optax from a start three times too high (`jsph.runs.calibrate.calibrate`),
4. shows the loss history and the observable before and after the fit, and
5. sweeps the hard model over velocities to show the sticking window before and after.

Everything runs on a laptop CPU. `QUICK = True` (what the test suite sets through the
`JSPH_NOTEBOOK_QUICK` environment variable) uses a coarser particle spacing and fewer velocities.

**How long it takes.** Quick: 146 s of CPU time and 90 s of wall time, measured on a 2-core AMD
EPYC at load 1.6; the default settings: 186 s of CPU time and 116 s of wall time.""")
code("""import os, time
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import jax
jax.config.update("jax_enable_x64", True)
import jsph
from jsph.runs import calibrate, gradients, sweep

QUICK = os.environ.get("JSPH_NOTEBOOK_QUICK", "0") == "1"
SPACING = 5e-6 if QUICK else 4e-6
ITERATIONS = 40
G_TRUE, G_START = 1.0, 3.0
VELOCITIES = [60.0, 90.0]
BASE = [f"discretization.spacing={SPACING}", "run.t_end=1.0e-7", "numerics.precision=float64",
        "material.plastic=false", "boundary.absorbing=false"]
print("quick" if QUICK else "full", "settings; JAX", jax.__version__, jax.devices())""")
md("## 1. A gradient against finite differences")
code("""sim = jsph.build(jsph.load_scene("disc2d", BASE + ["impact.velocity=60", f"adhesion.G_c={G_START}"]))
check = gradients.check(sim, "rebound_velocity", "adhesion.G_c", mode="forward", rel_step=1e-5)
print({k: check[k] for k in ("value", "ad", "fd", "fd_step", "relative_error")})
assert check["relative_error"] < 1e-3""")
md("## 2. Observations generated with G_c* and 3. the fit")
code("""flat = jsph.load_scene("disc2d", BASE + [f"adhesion.G_c={G_TRUE}"])
truth = calibrate.calibrate(flat, VELOCITIES, targets=[0.0] * len(VELOCITIES), iterations=0,
                            observable="rebound_velocity", hard_check=False, log=None)
observed = truth["final_rebound_velocity"]
print("observed rebound velocities [m/s]:", np.round(observed, 3))
t0 = time.time()
fit = calibrate.calibrate({**flat, "adhesion.G_c": G_START}, VELOCITIES, targets=observed,
                          iterations=ITERATIONS, learning_rate=0.1, observable="rebound_velocity",
                          hard_check=False, log=None)
print(f"fitted G_c = {fit['params']['adhesion.G_c']:.4f} J/m^2 (true {G_TRUE}) in {time.time() - t0:.1f} s")""")
md("## 4. Loss history, observable before and after")
code("""hist = fit["history"]
fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
ax[0].semilogy([h["iteration"] for h in hist], [h["loss"] for h in hist], "o-")
ax[0].set_xlabel("iteration"); ax[0].set_ylabel("loss"); ax[0].set_title("loss history")
ax2 = ax[0].twinx(); ax2.plot([h["iteration"] for h in hist], [h["params"]["adhesion.G_c"] for h in hist], "r.-")
ax2.set_ylabel("G_c [J/m^2]", color="r")
ax[1].plot(VELOCITIES, observed, "ks", label="observed (G_c*)")
ax[1].plot(VELOCITIES, hist[0]["rebound_velocity"], "b^--", label=f"start G_c = {G_START}")
ax[1].plot(VELOCITIES, fit["final_rebound_velocity"], "ro-", label="fitted")
ax[1].set_xlabel("impact velocity [m/s]"); ax[1].set_ylabel("rebound velocity [m/s]"); ax[1].legend()
fig.tight_layout(); plt.show()
assert abs(fit["params"]["adhesion.G_c"] / G_TRUE - 1) < 0.05""")
md("## 5. The sticking window of the hard model, before and after")
code("""vels = [20.0, 40.0, 60.0] if QUICK else [20.0, 30.0, 40.0, 60.0, 90.0]
rows = {}
for label, g in (("start", G_START), ("fitted", fit["params"]["adhesion.G_c"])):
    res = sweep.sweep(jsph.load_scene("disc2d", BASE + [f"adhesion.G_c={g}"]), {"impact.velocity": vels})
    rows[label] = [(r["impact.velocity"], r["stuck_fraction"], r["sticks"], r["rebound_velocity"]) for r in res.runs]
    print(label, [(v, round(s, 3), st) for v, s, st, _ in rows[label]])
fig, ax = plt.subplots(figsize=(5, 3.4))
for label, r in rows.items():
    ax.plot([x[0] for x in r], [x[1] for x in r], "o-", label=label)
ax.axhline(0.01, color="k", lw=0.8, ls=":"); ax.set_xlabel("impact velocity [m/s]")
ax.set_ylabel("stuck fraction"); ax.legend(); fig.tight_layout(); plt.show()""")
nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
nbf.write(nb, "notebooks/calibrate_gc.ipynb")
