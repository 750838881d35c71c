"""PNG plots of a run file (`jsph run --out`) or of a sweep JSON (`jsph sweep --summary`).

Run file RUN.h5 -> beside it (or in out_dir):
- ``RUN_velocity.png``  impactor centre-of-mass velocity along the impact axis over time, in the
                        lab frame and relative to the substrate beneath it, titled with the
                        run's outcome (bounce / stick / not_separated, `jsph.physics.outcome`);
- ``RUN_energy.png``    energy partition over time: kinetic and internal energy per body, the
                        stored energies the terms report (``stored_*``: contact, adhesion), minus
                        the work of each non-conservative term, and the total (its drift is the
                        integration error);
- ``RUN_contact.png``   stuck-particle count and mean gap over time (when the run recorded them).

Sweep JSON {"runs": [{"impact.velocity": ..., "adhesion.G_c": ..., "stuck_fraction": ...,
"sticks": ...}, ...]} -> ``SWEEP_stuck.png``: the stuck fraction over impact velocity x G_C as a
heatmap annotated in percent and with each run's outcome (the layout of Table 3 of Profizi et
al. 2016), and
``SWEEP_window.png``: the sticking window (the velocities that stick) for each G_C.

Matplotlib with the Agg backend: no display needed.
"""
from __future__ import annotations

import json
import pathlib

import numpy as np

from ..physics import contact, plasticity
from ..io import load

BODY_NAMES = {0: "impactor", 1: "target"}
# a run's outcome (jsph.physics.outcome) as written in a heatmap cell
OUTCOME_LABELS = {"bounce": "bounce", "stick": "stick", "not_separated": "not sep."}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot(path, out_dir=None) -> list[str]:
    """Plots for a run file (.h5/.hdf5) or a sweep (.json); returns the PNG paths written."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"plot: no such file {str(path)!r}")
    if path.suffix.lower() == ".json":
        return plot_sweep(path, out_dir)
    if path.suffix.lower() in (".h5", ".hdf5", ".hdf"):
        return plot_run(path, out_dir)
    raise ValueError(f"plot: {str(path)!r}: expected a run file (.h5) or a sweep summary (.json)")


def _out(path: pathlib.Path, out_dir, suffix: str) -> pathlib.Path:
    d = pathlib.Path(out_dir) if out_dir else path.parent
    d.mkdir(parents=True, exist_ok=True)
    return d / f"{path.stem}_{suffix}.png"


def _find(series: dict, *words):
    """The first series key containing all `words` (diagnostics named by other modules)."""
    for k in sorted(series):
        if all(w in k.lower() for w in words) and isinstance(series[k], np.ndarray):
            return k
    return None


def plot_run(path, out_dir=None) -> list[str]:
    path = pathlib.Path(path)
    run = load(path)
    s = run["series"]
    if "t" not in s or len(s["t"]) == 0:
        raise ValueError(f"plot: {path} has no recorded steps (status {run['status']!r})")
    plt = _plt()
    t_us = np.asarray(s["t"], float) * 1e6
    status = run["status"]
    name = run["attrs"].get("scene_name", path.stem)
    title = name if status == "complete" else f"{name} ({status} at step {run['attrs'].get('steps_done')})"
    written = []

    # 1. impactor velocity
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    if "impactor_velocity" in s:
        ax.plot(t_us, s["impactor_velocity"], color="C0", label="lab frame")
        if "substrate_velocity" in s:
            rel = np.asarray(s["impactor_velocity"]) - np.asarray(s["substrate_velocity"])[:, -1]
            ax.plot(t_us, rel, color="C1", ls="--", label="relative to the substrate beneath")
            ax.legend(fontsize=8)
    ax.axhline(0.0, color="0.6", lw=0.8)
    outcome = (run.get("summary") or {}).get("outcome")
    ax.set(xlabel="time [µs]", ylabel="impactor velocity [m/s]  (+: away from the target)",
           title=f"{title}: {outcome}" if outcome else title)
    p = _out(path, out_dir, "velocity")
    fig.savefig(p, dpi=120)
    plt.close(fig)
    written.append(str(p))

    # 2. energy partition
    fig, ax = plt.subplots(figsize=(6.4, 4.8), layout="constrained")
    ke, ie = np.asarray(s["kinetic"]), np.asarray(s["internal"])
    for b in range(ke.shape[1]):
        bn = BODY_NAMES.get(b, f"body {b}")
        ax.plot(t_us, ke[:, b], label=f"kinetic, {bn}")
        ax.plot(t_us, ie[:, b], label=f"internal, {bn}", ls="--")
    for k in sorted(s):
        if k.startswith("stored_") and np.ndim(s[k]) == 1:
            ax.plot(t_us, s[k], label=k.replace("stored_", "stored, "), ls="-.")
    for k, v in sorted(s.get("work", {}).items()):
        ax.plot(t_us, -np.asarray(v), label=f"dissipated by {k}", ls=":")
    if "total_energy" in s:         # dashed on top: it often coincides with the kinetic energy
        ax.plot(t_us, s["total_energy"], color="k", lw=1.0, ls=(0, (6, 3)), label="total")
    ax.set(xlabel="time [µs]", ylabel="energy [J]", title=f"energy partition: {title}")
    fig.legend(fontsize=7, ncol=3, loc="outside lower center")   # below: never over the curves
    p = _out(path, out_dir, "energy")
    fig.savefig(p, dpi=120)
    plt.close(fig)
    written.append(str(p))

    # 3. contact: stuck count and mean gap
    stuck = _find(s, "stuck")
    gap = _find(s, "mean_gap")      # the linked pairs' gap (substrate_gap is an impact scene's, always there)
    if stuck or gap:
        fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
        if stuck:
            ax.plot(t_us, s[stuck], color="C3", label=stuck.replace("_", " "))
            ax.set_ylabel("stuck particles")
        if gap:
            ax2 = ax.twinx() if stuck else ax
            ax2.plot(t_us, np.asarray(s[gap]), color="C0", label=gap.replace("_", " "))
            ax2.set_ylabel(f"{gap.replace('_', ' ')} [m]")
        ax.set(xlabel="time [µs]", title=f"contact: {title}")
        handles = ax.get_legend_handles_labels()
        if gap and stuck:
            h2 = ax2.get_legend_handles_labels()
            handles = (handles[0] + h2[0], handles[1] + h2[1])
        ax.legend(*handles, fontsize=8, loc="center right")
        p = _out(path, out_dir, "contact")
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(str(p))
    return written


def plot_sweep(path, out_dir=None) -> list[str]:
    path = pathlib.Path(path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"plot: {path}: not valid JSON ({e})") from None
    runs = doc.get("runs") if isinstance(doc, dict) else None
    if not runs:
        raise ValueError(f"plot: {path}: no 'runs' list (expected the JSON of `jsph sweep`)")
    vkey, gkey = "impact.velocity", "adhesion.G_c"
    if not all(vkey in r for r in runs):
        raise ValueError(f"plot: {path}: the runs do not vary {vkey!r}")
    if all(r.get("stuck_fraction") is None for r in runs):
        raise ValueError(f"plot: {path}: no run has a 'stuck_fraction' (a sweep without adhesion?)")
    plt = _plt()
    vels = sorted({float(r[vkey]) for r in runs})
    gcs = sorted({float(r.get(gkey, np.nan)) for r in runs}, key=lambda x: (np.isnan(x), x))
    grid = np.full((len(vels), len(gcs)), np.nan)
    sticks = np.zeros_like(grid, dtype=bool)
    outcomes = np.full(grid.shape, "", dtype=object)
    for r in runs:
        i = vels.index(float(r[vkey]))
        g = float(r.get(gkey, np.nan))
        j = next(k for k, x in enumerate(gcs) if (np.isnan(x) and np.isnan(g)) or x == g)
        if r.get("stuck_fraction") is None:       # a member that failed (its "error" says why)
            continue
        grid[i, j] = float(r["stuck_fraction"])
        sticks[i, j] = bool(r.get("sticks", contact.sticks(r["stuck_fraction"])))
        outcomes[i, j] = OUTCOME_LABELS.get(r.get("outcome"), "")
    written = []

    # Heatmap: rows velocity (as Table 3), columns G_C, cells in percent.
    fig, ax = plt.subplots(figsize=(max(4.8, 1.6 + 0.75 * len(gcs)), max(3.2, 1.2 + 0.4 * len(vels))),
                           layout="constrained")
    im = ax.imshow(100.0 * grid, origin="upper", aspect="auto", cmap="viridis", vmin=0.0,
                   vmax=max(1.0, float(np.nanmax(100.0 * grid))))
    for i in range(len(vels)):
        for j in range(len(gcs)):
            if np.isfinite(grid[i, j]):
                text = f"{100.0 * grid[i, j]:.0f}%" + (f"\n{outcomes[i, j]}" if outcomes[i, j] else "")
                ax.text(j, i, text, ha="center", va="center", fontsize=7 if outcomes[i, j] else 8,
                        color="w" if grid[i, j] < 0.5 * np.nanmax(grid) else "k",
                        fontweight="bold" if sticks[i, j] else "normal")
            else:
                ax.text(j, i, "failed", ha="center", va="center", fontsize=7, color="C3")
    glabels = ["scene's" if np.isnan(g) else f"{g:g}" for g in gcs]   # a sweep over velocity only
    ax.set_xticks(range(len(gcs)), glabels)
    ax.set_yticks(range(len(vels)), [f"{v:g}" for v in vels])
    ax.set(xlabel="G_C [J/m²]", ylabel="impact velocity [m/s]",
           title="stuck particles at the end (bold: sticks)"
           + ("; outcome below" if np.any(outcomes != "") else ""))
    fig.colorbar(im, ax=ax, label="stuck fraction [%]")
    p = _out(path, out_dir, "stuck")
    fig.savefig(p, dpi=120)
    plt.close(fig)
    written.append(str(p))

    # Sticking window: for each G_C, the velocities that stick (markers) and their span.
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    for j, g in enumerate(gcs):
        v_stick = [v for i, v in enumerate(vels) if sticks[i, j]]
        v_bounce = [v for i, v in enumerate(vels) if not sticks[i, j] and np.isfinite(grid[i, j])]
        ax.scatter(v_bounce, [j] * len(v_bounce), marker="o", facecolors="none", edgecolors="0.5",
                   label="rebounds" if j == 0 else None)
        ax.scatter(v_stick, [j] * len(v_stick), marker="o", color="C3",
                   label="sticks" if j == 0 else None)
        if v_stick:
            ax.plot([min(v_stick), max(v_stick)], [j, j], color="C3", lw=4, alpha=0.3)
    ax.set_yticks(range(len(gcs)), glabels)
    ax.set(xlabel="impact velocity [m/s]", ylabel="G_C [J/m²]",
           title="sticking window (stuck fraction > 1 % at the end)")
    ax.legend(fontsize=8)
    p = _out(path, out_dir, "window")
    fig.savefig(p, dpi=120)
    plt.close(fig)
    written.append(str(p))
    return written


def deformed_shapes(runs: dict):
    """Figs. 9–11 style figure: for each run of `runs` ({impact velocity [m/s]: driver result}),
    the slice |y| < spacing of its final state coloured by accumulated plastic strain, von Mises
    stress [MPa] and temperature [K], one column per velocity. Returns the matplotlib figure."""
    plt = _plt()
    vs = sorted(runs)
    fig, ax = plt.subplots(3, len(vs), figsize=(4 * len(vs), 9), constrained_layout=True, squeeze=False)
    for j, v in enumerate(vs):
        r = runs[v]
        x = np.asarray(r.state.x) * 1e6
        sub = r.state.terms["sph"]
        fields = {"plastic strain p": np.asarray(sub["p"]),
                  "von Mises [MPa]": np.asarray(plasticity.von_mises(plasticity._dev(sub["sigma"]))) / 1e6,
                  "temperature [K]": np.asarray(sub["T"])}
        sl = np.abs(x[:, 1]) < r.sim.model.spacing * 1e6
        for i, (name, f) in enumerate(fields.items()):
            sc = ax[i, j].scatter(x[sl, 0], x[sl, 2], c=f[sl], s=6, cmap="jet")
            ax[i, j].set_aspect("equal")
            ax[i, j].set_title(f"{v:g} m/s: {name}, max {f.max():.3g}", fontsize=9)
            fig.colorbar(sc, ax=ax[i, j], shrink=0.8)
    return fig
