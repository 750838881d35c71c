"""Sweep throughput: a batch of 1, 2, 4, 8 velocities as one vmapped program against the same
velocities run one by one (particle-steps per second of both), and a 10-velocity sweep on 1 and
2 host devices (issues 5 and 8).

    python benchmarks/sweep.py [--scene cylinder] [--quick] [--batches 1,2,4,8] [--devices-only]
                               [--out sweep.json]

Writes benchmarks/results/sweep.json (or --out). XLA's host device count is fixed at start-up,
so each device figure runs in its own child process (JAX_PLATFORMS=cpu,
XLA_FLAGS=--xla_force_host_platform_device_count=N, N = 1 and 2: the same environment apart from
the count). When the parent's default backend is an accelerator (GPU), the 10-velocity sweep is
also timed there, on one device and on all of them, next to the same 10 velocities run one by one
("ten_velocities_accelerator").
--quick: 5 um spacing (the cylinder has ~1/8 of the particles) for a smoke run.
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
    from jsph.runs import sweep
    t = time.perf_counter()
    res = sweep.sweep(flat, {"impact.velocity": vels}, devices=devices)
    wall = time.perf_counter() - t
    steps = sum(r["steps"] for r in res.runs)
    n = res.runs[0]["particles"]
    # run_seconds: the stepping loops alone, as a single run's summary wall_seconds (build and
    # compilation excluded on both sides of every comparison)
    return {"members": len(vels), "devices": devices, "wall_seconds": wall,
            "compile_seconds": res.compile_seconds, "run_seconds": res.run_seconds,
            "particle_steps_per_second": n * steps / res.run_seconds,
            "rebound_velocity": [r["rebound_velocity"] for r in res.runs]}


def one_by_one(scene, sets, vels):
    import jsph
    t = time.perf_counter()
    run_s, psteps = 0.0, 0
    for v in vels:
        r = jsph.run(jsph.build(jsph.load_scene(scene, sets + [f"impact.velocity={v}"])))
        run_s += r.summary["wall_seconds"]
        psteps += r.summary["particles"] * r.summary["steps"]
    wall = time.perf_counter() - t
    return {"wall_seconds": wall, "run_seconds": run_s, "particle_steps_per_second": psteps / run_s}


def device_child(args, ndev):
    """The 10-velocity sweep on ndev forced host devices, in a fresh process."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": f"--xla_force_host_platform_device_count={ndev}"}
    p = subprocess.run([sys.executable, __file__, "--scene", args.scene, "--devices-child", str(ndev)]
                       + (["--quick"] if args.quick else []), capture_output=True, text=True, env=env)
    if "RESULT" not in p.stdout:
        return {"error": p.stderr[-2000:]}
    return json.loads(p.stdout.split("RESULT", 1)[1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="cylinder")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--batches", default="1,2,4,8", help="batch sizes compared with one-by-one runs")
    ap.add_argument("--devices-only", action="store_true",
                    help="only the 10-velocity sweep on 1 and 2 host devices")
    ap.add_argument("--out", default="sweep.json", help="file name under benchmarks/results (or a path)")
    ap.add_argument("--devices-child", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    import jax
    import jsph
    sets = ["run.t_end=2e-8"] + (["discretization.spacing=5e-6"] if args.quick else [])
    flat = jsph.load_scene(args.scene, sets)
    vel10 = [100.0 * k for k in range(1, 11)]
    if args.devices_child:
        print("RESULT" + json.dumps(timed_sweep(flat, vel10, args.devices_child)))
        return
    out = {"scene": args.scene, "overrides": sets, "batches": []}
    for b in (() if args.devices_only else [int(x) for x in args.batches.split(",")]):
        vels = vel10[:b]
        batched = timed_sweep(flat, vels, 1)
        singles = one_by_one(args.scene, sets, vels)
        out["batches"].append({
            "batch": b, "vmapped": batched, "one_by_one": singles,
            "speedup_wall": singles["wall_seconds"] / batched["wall_seconds"],
            "speedup_particle_steps": batched["particle_steps_per_second"]
            / singles["particle_steps_per_second"]})
        print(json.dumps(out["batches"][-1]), flush=True)
    one, two = device_child(args, 1), device_child(args, 2)
    out["ten_velocities"] = {"platform": "cpu (forced host devices)", "one_device": one,
                             "two_devices": two,
                             "speedup": one.get("run_seconds", float("nan"))
                             / two.get("run_seconds", float("nan"))}
    if jax.default_backend() != "cpu":
        n = len(jax.devices())
        acc = {"device": jax.devices()[0].device_kind, "count": n,
               "one_device": timed_sweep(flat, vel10, 1)}
        if n > 1:
            acc["all_devices"] = timed_sweep(flat, vel10, n)
        if not args.devices_only:
            acc["one_by_one"] = one_by_one(args.scene, sets, vel10)
        out["ten_velocities_accelerator"] = acc
    from _common import write
    print(write(args.out, out))


if __name__ == "__main__":
    main()
