"""Which model a calibration fits: the margins of the fit's differentiable rollout against hard
runs with and without reference-configuration updates, on the quick sphere. The fit's rollout
makes the updates inside the scan (`jsph.physics.traced_reference`), so with
numerics.rereference true its margins should equal the hard runs' with the host's updates.

    python benchmarks/calibrate_model.py        # results/calibrate_model.json

The quick sphere (5 µm, 40 x 40 x 20 µm block), exponential law (sigma_c 300 MPa, G_c
15.7 J/m^2), plastic-strain activation (threshold 0.4, width 0.1), 0.2 µs, at 300, 500, 700 and
900 m/s. For numerics.rereference true and false: the margins of `calibrate.loss_function` (the
rollout the fit differentiates) and of `calibrate.hard_sweep` (ordinary driver runs), the
largest difference between the two, and the seconds of one fit evaluation (value and
derivative, compiled; the first call's compile reported apart).
"""
from __future__ import annotations

import math
import time

import numpy as np

from _common import write

SETS = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]",
        "adhesion.law='exponential'", "adhesion.sigma_c=3e8", "adhesion.G_c=15.7",
        "adhesion.activation='plastic_strain'", "adhesion.activation_threshold=0.4",
        "adhesion.activation_width=0.1", "run.t_end=2e-07"]
VELOCITIES = [300.0, 500.0, 700.0, 900.0]


def main():
    import jsph
    from jsph.runs import calibrate
    out = {"command": "python benchmarks/calibrate_model.py", "sets": SETS,
           "velocities": VELOCITIES}
    for rr in ("true", "false"):
        flat = jsph.load_scene("sphere", SETS + [f"numerics.rereference={rr}"])
        t0 = time.time()
        vj, th0, _ = calibrate.loss_function(flat, VELOCITIES, window=(650.0, math.inf),
                                             fit=["adhesion.G_c"])
        (_, s), _ = vj(th0)
        first = time.time() - t0
        t0 = time.time()
        (_, s), g = vj(th0)
        np.asarray(g)
        out[f"fit_seconds_{rr}"] = time.time() - t0
        out[f"fit_first_call_seconds_{rr}"] = first
        out[f"fit_rereference_{rr}"] = [float(x) for x in np.asarray(s)]
        print("fit rollout, rereference", rr, out[f"fit_rereference_{rr}"],
              f"{out[f'fit_seconds_{rr}']:.0f} s", flush=True)
        rows = calibrate.hard_sweep(flat, VELOCITIES, (650.0, math.inf))
        out[f"hard_rereference_{rr}"] = [(r["outcome"], r["sticking_margin"]) for r in rows]
        out[f"max_fit_minus_hard_{rr}"] = max(
            abs(a - r["sticking_margin"]) for a, r in zip(out[f"fit_rereference_{rr}"], rows))
        print("hard, rereference", rr, out[f"hard_rereference_{rr}"], flush=True)
    print(write("calibrate_model.json", out))


if __name__ == "__main__":
    main()
