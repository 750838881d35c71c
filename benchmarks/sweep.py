"""Sweep throughput: a batch of 1, 2, 4, 8 velocities as one vmapped program against the same
velocities run one by one, and a 10-velocity sweep on 1 and 2 host devices (issues 5 and 8).

    python benchmarks/sweep.py [--scene cylinder] [--quick]

Writes benchmarks/results/sweep.json. The two-device figure needs its own process (XLA's host
device count is fixed at start-up), so the script re-executes itself with
XLA_FLAGS=--xla_force_host_platform_device_count=2 for that part.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def timed_sweep(flat, vels, devices):
    from jsph import sweep
    t = time.perf_counter()
    res = sweep.sweep(flat, {"impact.velocity": vels}, devices=devices)
    wall = time.perf_counter() - t
    steps = sum(r["steps"] for r in res.runs)
    n = res.runs[0]["particles"]
    return {"members": len(vels), "devices": devices, "wall_seconds": wall,
            "compile_seconds": res.compile_seconds, "run_seconds": wall - res.compile_seconds,
            "particle_steps_per_second": n * steps / (wall - res.compile_seconds),
            "rebound_velocity": [r["rebound_velocity"] for r in res.runs]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="cylinder")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--devices-only", action="store_true",
                    help="only the 10-velocity sweep on 1 and 2 host devices")
    ap.add_argument("--devices-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    import jsph
    sets = ["run.t_end=2e-8"] + (["discretization.spacing=5e-6"] if args.quick else [])
    flat = jsph.load_scene(args.scene, sets)
    vel10 = [100.0 * k for k in range(1, 11)]
    if args.devices_child:
        print("RESULT" + json.dumps(timed_sweep(flat, vel10, 2)))
        return
    out = {"scene": args.scene, "overrides": sets, "batches": []}
    for b in (() if args.devices_only else (1, 2, 4, 8)):
        vels = vel10[:b]
        batched = timed_sweep(flat, vels, 1)
        t = time.perf_counter()
        singles_run = 0.0
        for v in vels:
            sim = jsph.build(jsph.load_scene(args.scene, sets + [f"impact.velocity={v}"]))
            r = jsph.run(sim)
            singles_run += r.summary["wall_seconds"]
        singles_wall = time.perf_counter() - t
        out["batches"].append({"batch": b, "vmapped": batched, "one_by_one_wall_seconds": singles_wall,
                               "one_by_one_run_seconds": singles_run,
                               "speedup_wall": singles_wall / batched["wall_seconds"]})
        print(json.dumps(out["batches"][-1]), flush=True)
    one = timed_sweep(flat, vel10, 1)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    p = subprocess.run([sys.executable, __file__, "--scene", args.scene, "--devices-child"]
                       + (["--quick"] if args.quick else []), capture_output=True, text=True, env=env)
    two = json.loads(p.stdout.split("RESULT", 1)[1]) if "RESULT" in p.stdout else {"error": p.stderr[-2000:]}
    out["ten_velocities"] = {"one_device": one, "two_devices": two,
                             "speedup": one["run_seconds"] / two.get("run_seconds", float("nan"))}
    from _common import write
    print(write("sweep.json", out))


if __name__ == "__main__":
    main()
