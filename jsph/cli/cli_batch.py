"""CLI commands for many runs at once: `jsph sweep`, `jsph grad`, `jsph calibrate`.

    jsph sweep SCENE --vary impact.velocity=100:1000:100 [--vary adhesion.G_c=0.002,0.01]
               [--set K=V ...] [--batch B] [--devices N] [--summary sweep.json]
    jsph grad SCENE --wrt adhesion.G_c [--wrt adhesion.sigma_c ...] --of rebound_velocity
              [--mode forward|reverse] [--checkpoint-levels L] [--set ...] [--summary g.json]
    jsph calibrate SCENE --window 650:inf --velocities 300:1000:100 --param adhesion.G_c
               [--param adhesion.sigma_c] [--check-velocities 350:950:100] [--iterations N]
               [--lr 0.1] [--width 1] [--devices N] [--summary calib.json]

Several processes or hosts (sweep, calibrate): start the same command in every process with
`--coordinator HOST:PORT --num-processes N --process-id I` (or `--distributed` alone where JAX
detects the cluster: SLURM, Open MPI, cloud TPU); the batch is sharded over the devices of all
processes, results are gathered into every process, and process 0 alone prints the JSON and
writes `--summary` (see jsph.runs.sharding).
"""
from __future__ import annotations

import json
import math
import sys

from ..scenes import scene as scene_mod
from ..runs import sharding
from ..scenes.build import build
from ..runs.calibrate import calibrate
from ..runs.gradients import check
from ..io import write_atomic
from ..runs.sweep import parse_vary, sweep


def add_parsers(sub):
    s = sub.add_parser("sweep", help="run a Cartesian product of parameter values as one vmapped program")
    s.add_argument("scene")
    s.add_argument("--vary", action="append", default=[], metavar="KEY=START:STOP:STEP|A,B,C",
                   required=True)
    s.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--batch", type=int, default=None, help="members per compiled batch (memory)")
    s.add_argument("--devices", type=int, default=None, help="shard members over N devices (default: all)")
    s.add_argument("--summary", metavar="PATH.json")
    s.add_argument("--quiet", action="store_true")
    _distributed_args(s)

    g = sub.add_parser("grad", help="derivative of a run outcome: AD against central finite differences")
    g.add_argument("scene")
    g.add_argument("--wrt", required=True, action="append",
                   help="a differentiable parameter, e.g. adhesion.G_c; repeat for several "
                        "(forward mode pushes them all in one batched pass)")
    g.add_argument("--of", required=True, help="a scalar outcome, e.g. rebound_velocity")
    g.add_argument("--mode", choices=("forward", "reverse"), default="forward")
    g.add_argument("--checkpoint-levels", type=int, default=None, metavar="L",
                   help="reverse mode: nested checkpoint levels (1: no checkpoints; default: the "
                        "fewest whose estimated memory fits 4 GiB, see gradients.checkpoint_levels)")
    g.add_argument("--fd-step", type=float, default=1e-4, help="relative finite-difference step")
    g.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    g.add_argument("--summary", metavar="PATH.json")

    c = sub.add_parser("calibrate", help="fit adhesion parameters to a sticking window by gradients")
    c.add_argument("scene")
    c.add_argument("--window", required=True, metavar="LO:HI",
                   help="velocities [m/s] that stick; HI may be inf (no upper bound)")
    c.add_argument("--velocities", required=True, metavar="START:STOP:STEP|A,B,C")
    c.add_argument("--check-velocities", default=None, metavar="START:STOP:STEP|A,B,C",
                   help="more velocities for the hard check at the fitted parameters (not fitted)")
    c.add_argument("--param", action="append", default=[], metavar="KEY",
                   help="adhesion.G_c (default), adhesion.sigma_c, adhesion.activation_threshold "
                        "or a material constant; repeat for several")
    c.add_argument("--iterations", type=int, default=20)
    c.add_argument("--lr", type=float, default=0.1, help="Adam learning rate on log-parameters")
    c.add_argument("--width", type=float, default=1.0,
                   help="temperature of the logistic loss on the sticking margin (log units)")
    c.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    c.add_argument("--devices", type=int, default=None,
                   help="shard the velocities over N devices (default: all)")
    c.add_argument("--summary", metavar="PATH.json")
    c.add_argument("--quiet", action="store_true")
    _distributed_args(c)


def _distributed_args(p):
    p.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() with cluster auto-detection")
    p.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address (implies --distributed)")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)


def _maybe_initialize(args):
    """Join the jax.distributed job before any JAX computation; returns whether this process
    writes the results (process 0, or the only process)."""
    if args.distributed or args.coordinator or args.num_processes:
        sharding.initialize(args.coordinator, args.num_processes, args.process_id)
    return sharding.is_main_process()


def _write(path, obj):
    text = json.dumps(obj, indent=2, default=float)
    if path:
        write_atomic(path, text)
    return text


def cmd_sweep(args):
    main = _maybe_initialize(args)
    flat = scene_mod.load(args.scene, args.sets)
    vary = dict(parse_vary(v) for v in args.vary)
    res = sweep(flat, vary, batch=args.batch, devices=args.devices,
                progress=main and not args.quiet and sys.stderr.isatty())
    if main:
        print(_write(args.summary, res.to_json()))
    return 0


def cmd_grad(args):
    flat = scene_mod.load(args.scene, list(args.sets))
    wrt = args.wrt[0] if len(args.wrt) == 1 else args.wrt
    levels = args.checkpoint_levels
    if levels is not None and args.mode != "reverse":
        raise scene_mod.SceneError(f"--checkpoint-levels {levels}: applies to --mode reverse only")
    if levels is not None and not 1 <= levels <= 8:
        raise scene_mod.SceneError(f"--checkpoint-levels {levels}: allowed 1 to 8")
    out = check(build(flat), args.of, wrt, mode=args.mode, rel_step=args.fd_step, levels=levels)
    print(_write(args.summary, out))
    return 0


def cmd_calibrate(args):
    main = _maybe_initialize(args)
    flat = scene_mod.load(args.scene, args.sets)
    try:
        lo, hi = (float(x) for x in args.window.split(":"))
    except ValueError:
        raise scene_mod.SceneError(f"--window {args.window!r}: expected LO:HI in m/s "
                                   f"(HI may be inf)") from None
    if not (math.isfinite(lo) and lo >= 0 and lo < hi):
        raise scene_mod.SceneError(f"--window {args.window!r}: needs 0 <= LO < HI, LO finite "
                                   f"(HI may be inf)")
    if not args.width > 0:
        raise scene_mod.SceneError(f"--width {args.width!r}: must be > 0")
    _, vels = parse_vary(f"impact.velocity={args.velocities}")
    check = parse_vary(f"impact.velocity={args.check_velocities}")[1] if args.check_velocities else ()
    out = calibrate(flat, vels, window=(lo, hi), fit=args.param or ["adhesion.G_c"],
                    iterations=args.iterations, learning_rate=args.lr, width=args.width,
                    devices=args.devices, check_velocities=check,
                    log=None if args.quiet else (lambda m: print(m, file=sys.stderr)))
    if main:
        print(_write(args.summary, out))
    return 0


COMMANDS = {"sweep": cmd_sweep, "grad": cmd_grad, "calibrate": cmd_calibrate}
