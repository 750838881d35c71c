"""Fit the bond law to a sticking window by gradients (`jsph calibrate`), then check it by hard runs.

    python benchmarks/calibrate_window.py                    # paper resolution (2.5 µm): hours here
    python benchmarks/calibrate_window.py --quick            # 5 µm sphere, 40x40x20 µm block

Two windows, the same bond law (adhesion.law = "exponential" with a plastic-strain activation;
G_c and the activation threshold fitted by default):
- "aluminium": sticks from 650 m/s up with no upper bound (single-particle and deposition data for
  ~20-25 µm Al on Al: critical velocity 600-800 m/s; /work/shared/NOTES.md);
- "paper": the paper's own claim, sticks in 400-700 m/s and bounces outside.

Each fit runs `jsph.runs.calibrate.calibrate` (logistic loss on the signed sticking margin,
forward-mode gradients, Adam on log-parameters within physical bounds) and ends with the hard
check: single runs at the fitted parameters at every fitted velocity and at velocities between them
that were not in the fit, each reporting its outcome, margin and agreement with the window.

Writes benchmarks/results/calibrate_window.json (per window: the command line that reproduces it,
the start and fitted parameters, the loss history, wall time per iteration and the hard check).
"""
from __future__ import annotations

import argparse
import math
import time

from _common import write

QUICK = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]"]
# The bond law and its start: exponential law, sigma_c 300 MPa, G_c 8 J/m^2, bonding activated by
# the interface's plastic strain (threshold 0.8, width 0.1: at the start nothing sticks).
LAW = ["adhesion.law='exponential'", "adhesion.sigma_c=3e8", "adhesion.G_c=8.0",
       "adhesion.activation='plastic_strain'", "adhesion.activation_threshold=0.8",
       "adhesion.activation_width=0.1"]
WINDOWS = {"aluminium": (650.0, math.inf), "paper": (400.0, 700.0)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="5 µm sphere on a 40x40x20 µm block")
    ap.add_argument("--windows", nargs="*", default=list(WINDOWS), choices=list(WINDOWS))
    ap.add_argument("--velocities", type=float, nargs="*", default=[300, 400, 500, 600, 700, 800, 900, 1000])
    ap.add_argument("--check", type=float, nargs="*", default=[350, 650, 750, 950])
    ap.add_argument("--iterations", type=int, default=15)
    ap.add_argument("--lr", type=float, default=0.3)
    ap.add_argument("--t-end", type=float, default=2e-7)
    ap.add_argument("--param", action="append", default=None,
                    help="fitted keys (default adhesion.G_c and adhesion.activation_threshold)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    import jsph
    from jsph.runs import calibrate
    fit = args.param or ["adhesion.G_c", "adhesion.activation_threshold"]
    sets = (QUICK if args.quick else []) + LAW + [f"run.t_end={args.t_end}"] + args.sets
    out = {"resolution": "5 µm (quick)" if args.quick else "2.5 µm (paper)", "sets": sets,
           "fit": fit, "windows": {}}
    name = "calibrate_window_quick.json" if args.quick else "calibrate_window.json"
    for w in args.windows:
        lo, hi = WINDOWS[w]
        flat = jsph.load_scene("sphere", sets)
        t0 = time.perf_counter()
        res = calibrate.calibrate(flat, args.velocities, window=(lo, hi), fit=fit,
                                  iterations=args.iterations, learning_rate=args.lr,
                                  check_velocities=args.check, log=print)
        wall = time.perf_counter() - t0
        hist = res["history"]
        cli = (f"jsph calibrate sphere --window {lo:g}:{hi:g} --velocities "
               f"{','.join(f'{v:g}' for v in args.velocities)} "
               + " ".join(f"--param {k}" for k in fit)
               + f" --check-velocities {','.join(f'{v:g}' for v in args.check)}"
               + f" --iterations {args.iterations} --lr {args.lr} "
               + " ".join(f'--set "{s}"' for s in sets))
        out["windows"][w] = {
            "window": [lo, hi], "command": cli, "start": hist[0]["params"], "fitted": res["params"],
            "loss_start": hist[0]["loss"], "loss_fitted": res["loss"],
            "best_iteration": res["best_iteration"], "history": hist,
            "seconds_total": wall,
            "seconds_per_iteration": hist[-1]["seconds"] / max(len(hist) - 1, 1),
            "hard_check": res.get("hard_check"),
            "agree": (sum(bool(r.get("agrees")) for r in res["hard_check"]), len(res["hard_check"]))
            if res.get("hard_check") else None}
        path = write(name, out)
        print(f"{w}: fitted {res['params']}, loss {hist[0]['loss']:.3g} -> {res['loss']:.3g}, "
              f"hard check agrees {out['windows'][w]['agree']}; {path}", flush=True)


if __name__ == "__main__":
    main()
