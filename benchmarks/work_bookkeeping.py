"""Booked hourglass work against the stored hourglass energy (issue 4) -> results/work_bookkeeping.json

The energy-form hourglass force (numerics.hourglass_form = "energy") is minus the gradient of
E_hg (sph.hourglass_energy), and the 100 m/s sphere at the paper's resolution has no reference
update, so the exact work of that term over the run is -E_hg(end). The script runs that case at
the scene's time step and at half of it (run.cfl = 0.1) and records E_hg(end), the booked work
state.work["hourglass"], their gap, the balance error and the rebound: the gap of a second-order
bookkeeping falls ~4x with dt/2, a first-order one's ~2x.

The JSON also carries the same two runs made on 14 Dec 2026 (01:46-01:55 UTC, this machine) with
the first-order rule jsph used up to commit 5a75618, from an ad-hoc copy of this script (that rule
is gone from the code, so they cannot be rerun from this checkout).

    python benchmarks/work_bookkeeping.py          # about 8 min on 2 cores
"""
from __future__ import annotations

import time

from _common import write

KEYS = ["impact.velocity=100.0", "adhesion.G_c=0.02", 'numerics.hourglass_form="energy"']
OLD_RULE = [  # commit 5a75618, ad-hoc script, same machine, 14 Dec 2026 01:46-01:55 UTC
    {"case": "dt", "E_hg_end": 3.5303024947808126e-09, "booked_hourglass_work": 9.806927492306272e-10,
     "balance_error": 0.04539823532104492, "rebound_velocity": 31.400781631469727},
    {"case": "dt/2", "E_hg_end": 3.522583336135199e-09, "booked_hourglass_work": -1.2619260081336847e-09,
     "balance_error": 0.021982979029417038, "rebound_velocity": 31.343875885009766},
]


def run(extra):
    import jsph
    from jsph.runs import driver
    from jsph.physics import sph
    sim = jsph.build(jsph.load_scene("sphere", KEYS + extra))
    t0 = time.perf_counter()
    r = driver.run(sim, progress="log", throw=False)
    p = r.sim.params
    ehg = float(sph.hourglass_energy(r.sim.model, r.state.x, p["material.E"], p["numerics.hourglass"]))
    w = float(r.state.work["hourglass"])
    return {"E_hg_end": ehg, "booked_hourglass_work": w, "gap": w + ehg,
            "balance_error": r.summary["energy"]["balance_error"],
            "rebound_velocity": r.summary["rebound_velocity"], "error": r.summary["error"],
            "rereferences": r.sim.info.get("rereferences", 0), "dt": r.summary["dt"],
            "runtime_seconds": time.perf_counter() - t0}


def main():
    rows = []
    for case, extra in (("dt", []), ("dt/2", ["run.cfl=0.1"])):
        rows.append({"case": case, **run(extra)})
        print(rows[-1], flush=True)
    for o in OLD_RULE:
        o["gap"] = o["booked_hourglass_work"] + o["E_hg_end"]
    path = write("work_bookkeeping.json", {
        "case": "sphere, 2.5 um, 100 m/s, G_C 0.02, energy-form hourglass alpha 0.1, to 0.35 us",
        "keys": KEYS, "current_rule": rows, "first_order_rule_5a75618": OLD_RULE,
        "gap_ratio_current": rows[0]["gap"] / rows[1]["gap"] if rows[1]["gap"] else None,
        "gap_ratio_first_order": OLD_RULE[0]["gap"] / OLD_RULE[1]["gap"]})
    print(path)


if __name__ == "__main__":
    main()
