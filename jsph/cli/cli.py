"""The `jsph` command line.

    jsph run SCENE [--set KEY=VALUE ...] [--summary PATH.json]
             [--out RUN.h5 [--every N] [--checkpoint-every N]] [--quiet | --log] [--debug]
    jsph run --resume RUN.h5 [--summary PATH.json] [--quiet | --log]
    jsph scenes                             # the built-in scenes
    jsph show SCENE [--set ...]             # the fully resolved scene as TOML (edit, then run it)
    jsph show --help-keys                   # every key: type, unit, allowed range, meaning
    jsph plot RUN.h5 | SWEEP.json [--out-dir DIR]
    (and, when present, the batch commands of jsph.cli.cli_batch: sweep, grad, calibrate)

SCENE is a built-in scene name or a path to a TOML scene file. Exit status: 0 done; 2 bad input
(one line naming the key, the value and the allowed range); 3 the run failed (one line naming
the step and the particle; the output file is kept, marked status = "failed"); 130 interrupted
(Ctrl-C: the output file is valid, marked status = "interrupted", and `--resume` continues it);
1 an internal error. `--debug` shows Python tracebacks instead of the one-line messages.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import tomllib

from . import cli_batch, plot
from ..runs import driver
from .. import io
from ..scenes import scene as scene_mod
from ..scenes.build import build as build_simulation
from ..runs.driver import SimulationError
from ..io import write_atomic  # noqa: F401 (cli.write_atomic)
from ..core.keys import KEYS, help_text, value
from ..core.neighbors import NeighborOverflowError


def _positive_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _batch_module():
    """The module of the batch commands (sweep, grad, calibrate): `add_parsers`, `COMMANDS`."""
    return cli_batch


def _parser():
    p = argparse.ArgumentParser(prog="jsph", description="Differentiable SPH for impact and Cold Spray")
    p.add_argument("--debug", action="store_true", help="show Python tracebacks")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show Python tracebacks")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", parents=[common], help="run a scene",
                       description="Run a scene; with --out, write snapshots, time series and "
                                   "restart points to an HDF5 file (and an XDMF file beside it).")
    r.add_argument("scene", nargs="?", help="built-in scene name or path to a TOML scene file")
    r.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key (dotted name), e.g. impact.velocity=600")
    r.add_argument("--summary", metavar="PATH.json", help="write the summary JSON here (atomically)")
    r.add_argument("--out", metavar="RUN.h5", help="write the run to this HDF5 file (+ RUN.xmf)")
    r.add_argument("--every", type=_positive_int, metavar="N",
                   help="snapshot every N steps (default: about 100 snapshots per run)")
    r.add_argument("--checkpoint-every", type=_positive_int, metavar="N", default=0,
                   help="write a restart point into the file every N steps (always at the end "
                        "and on Ctrl-C)")
    r.add_argument("--resume", metavar="RUN.h5",
                   help="continue an interrupted run from its restart point")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--quiet", action="store_true", help="no progress output")
    g.add_argument("--log", action="store_true",
                   help="plain progress lines on stderr (for batch logs; the bar needs a TTY)")
    sub.add_parser("scenes", parents=[common], help="list the built-in scenes")
    s = sub.add_parser("show", parents=[common], help="print the resolved scene as TOML")
    s.add_argument("scene", nargs="?")
    s.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--help-keys", action="store_true",
                   help="list every scene key with its type, unit, allowed range and meaning")
    pl = sub.add_parser("plot", parents=[common], help="PNG plots of a run file or a sweep JSON")
    pl.add_argument("path", help="RUN.h5 written by `jsph run --out`, or SWEEP.json of `jsph sweep`")
    pl.add_argument("--out-dir", metavar="DIR", help="where to write the PNGs (default: beside the input)")
    batch = _batch_module()
    if batch is not None:
        batch.add_parsers(sub)
    return p


# ---------------------------------------------------------------------------------------------
# run
# ---------------------------------------------------------------------------------------------
def _build(flat):
    return build_simulation(flat)


def plan_output(n_steps: int, every: int | None, chunk: int, record_every: int):
    """(snapshot interval, driver chunk): snapshots are taken at chunk ends, so the chunk must
    divide the snapshot interval; it is the largest divisor of it that is a multiple of
    run.record_every and not longer than run.chunk (the interval itself when that divisor is
    under a quarter of run.chunk)."""
    if every is None:      # about 100 snapshots, on the record_every grid
        every = max(1, math.ceil(n_steps / 100))
        every = math.ceil(every / record_every) * record_every
    if every % record_every:
        raise scene_mod.SceneError(f"--every {every} must be a multiple of run.record_every = "
                                   f"{record_every}")
    if every <= chunk:
        return every, every
    for d in range(chunk - chunk % record_every, 0, -record_every):
        if every % d == 0:
            # a tiny divisor (every = 503 -> 1) would make the host loop the bottleneck: then
            # one chunk per snapshot interval, longer than run.chunk
            return (every, d) if 4 * d >= chunk else (every, every)
    return every, every


def _progress_mode(args):
    if args.quiet:
        return False
    if args.log:
        return "log"
    return sys.stderr.isatty()


def cmd_run(args):
    if args.summary and not pathlib.Path(args.summary).resolve().parent.is_dir():
        # found now, not after a long run
        raise scene_mod.SceneError(f"--summary {args.summary}: folder "
                                   f"{str(pathlib.Path(args.summary).parent)!r} does not exist")
    if args.resume:
        return _resume(args)
    if not args.scene:
        raise scene_mod.SceneError("jsph run needs a SCENE (a built-in name or a TOML file), or "
                                   "--resume RUN.h5")
    if args.out is None and (args.every or args.checkpoint_every):
        raise scene_mod.SceneError("--every and --checkpoint-every need --out RUN.h5")
    flat = scene_mod.load(args.scene, args.sets)
    sim = _build(flat)
    record_every = value(sim.scene, "run.record_every")
    chunk = value(sim.scene, "run.chunk")
    writer = None
    if args.out:
        every, chunk = plan_output(sim.n_steps, args.every, chunk, record_every)
        out = pathlib.Path(args.out)
        if not out.resolve().parent.is_dir():
            raise scene_mod.SceneError(f"--out {args.out}: folder {str(out.parent)!r} does not exist")
        writer = io.RunWriter.create(out, sim, sim.params, every=every, chunk=chunk,
                                     record_every=record_every,
                                     checkpoint_every=args.checkpoint_every,
                                     scene_toml=scene_mod.dumps(flat),
                                     command=" ".join(["jsph"] + sys.argv[1:]))
    return _execute(args, sim, sim.params, writer, None, chunk, record_every)


def _resume(args):
    import jax
    import jax.numpy as jnp
    import h5py

    if args.scene or args.sets or args.out or args.every or args.checkpoint_every:
        raise scene_mod.SceneError("--resume RUN.h5 takes no SCENE, --set, --out, --every or "
                                   "--checkpoint-every: the run continues with the settings "
                                   "stored in the file")
    path = pathlib.Path(args.resume)
    if not path.is_file():
        raise scene_mod.SceneError(f"--resume {args.resume}: no such file")
    try:
        with h5py.File(path, "r") as f:
            attrs = {k: io.hdf5._attr(v) for k, v in f.attrs.items()}
    except OSError as e:
        raise scene_mod.SceneError(f"--resume {args.resume}: not a readable HDF5 file ({e})") from None
    if attrs.get("format") != io.FORMAT:
        raise scene_mod.SceneError(f"--resume {args.resume}: not a jsph run file")
    if attrs.get("status") == "complete":
        print(f"jsph: {path} is already complete (step {attrs['steps_done']} of "
              f"{attrs['n_steps']}); nothing to do", file=sys.stderr)
        if attrs.get("summary"):
            print(attrs["summary"])
        return 0
    flat = scene_mod.validate(scene_mod.flatten(tomllib.loads(attrs["scene_toml"])))
    sim = _build(flat)
    ck = io.read_checkpoint(path)
    state, params = None, sim.params
    if ck is not None:
        ck_attrs, arrays, p, model_arrays = ck
        if model_arrays is not None:    # the run had updated its reference configuration
            info = dict(sim.info, rereferences=int(ck_attrs.get("rereferences", 0)))
            if "min_reference_pair_over_spacing" in ck_attrs:
                info["min_reference_pair_over_spacing"] = float(ck_attrs["min_reference_pair_over_spacing"])
            sim = dataclasses.replace(sim, model=io.restore_model(sim.model, model_arrays), info=info)
        params = {k: jnp.asarray(v) for k, v in p.items()}
        if set(params) != set(sim.params):
            raise scene_mod.SceneError(f"--resume {path}: the checkpoint's parameters "
                                       f"{sorted(params)} do not match the scene's {sorted(sim.params)}")
        state = io.restore_state(jax.eval_shape(sim.init, params), arrays)
        if not args.quiet:
            print(f"jsph: resuming {path} at step {int(ck_attrs['step'])} of {sim.n_steps}",
                  file=sys.stderr)
    elif not args.quiet:
        print(f"jsph: {path} has no restart point; starting it again from step 0", file=sys.stderr)
    writer = io.RunWriter.reopen(path, sim, params)
    return _execute(args, sim, params, writer, state, int(attrs["chunk"]),
                    int(attrs["record_every"]), resumed=ck is not None)


def _execute(args, sim, params, writer, state, chunk, record_every, resumed=False):
    on_chunk = writer.on_chunk if writer is not None else None
    on_model = writer.set_sim if writer is not None else None
    try:
        result = driver.run(sim, params, progress=_progress_mode(args), chunk=chunk,
                            every=record_every, on_chunk=on_chunk, state=state, on_model=on_model)
    except driver.SimulationError as e:
        summary = dict(e.result.summary) if e.result is not None else {"error": str(e)}
        summary["status"] = "failed"
        if writer is not None:
            writer.finish(e.result.state if e.result is not None else None, "failed",
                          summary=summary, error=str(e),
                          wall_seconds=summary.get("wall_seconds", 0.0))
        if args.summary:
            write_atomic(args.summary, summary_json(summary))
        raise
    except BaseException as e:      # Ctrl-C while compiling, a second Ctrl-C, or a bug
        if writer is not None:
            status = "interrupted" if isinstance(e, KeyboardInterrupt) else "failed"
            writer.finish(None, status, error="" if status == "interrupted" else
                          f"{type(e).__name__}: {e}", checkpoint=status == "interrupted")
        raise
    summary = result.summary
    if writer is not None and resumed:
        # The driver saw only this session's steps: recompute the run-wide fields (energy
        # balance, impact history) from the whole recorded series.
        full = driver.make_summary(result.sim, params, result.state, writer.raw_series(),
                                   summary["wall_seconds"], summary["compile_seconds"],
                                   max(int(result.state.step) - int(state.step), 0))
        full["interrupted"] = result.interrupted
        full["resumed_from_step"] = int(state.step)
        summary = full
    status = "interrupted" if result.interrupted else "complete"
    summary["status"] = status
    if writer is not None:
        summary["output"] = str(writer.path)
        writer.finish(result.state, status, summary=summary, wall_seconds=summary["wall_seconds"])
    text = summary_json(summary)
    if args.summary:
        write_atomic(args.summary, text)
    print(text)
    if result.interrupted:
        where = f"; continue it with: jsph run --resume {writer.path}" if writer is not None else ""
        print(f"jsph: interrupted at step {int(result.state.step)} of {sim.n_steps}{where}",
              file=sys.stderr)
        return 130
    return 0


def summary_json(summary: dict) -> str:
    """The summary as indented JSON with each list of numbers on one line (a per-record series
    such as stuck_nodes would otherwise take a line per record)."""
    packed = {}

    def pack(o):
        if isinstance(o, dict):
            return {k: pack(v) for k, v in o.items()}
        if isinstance(o, list) and o and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                             for x in o):
            key = f"@@list{len(packed)}@@"
            packed[key] = json.dumps(o, default=float)
            return key
        return o
    text = json.dumps(pack(summary), indent=2, default=float)
    for key, value in packed.items():
        text = text.replace(f'"{key}"', value, 1)
    return text


# ---------------------------------------------------------------------------------------------
# scenes, show, plot
# ---------------------------------------------------------------------------------------------
def cmd_scenes(args):
    for name in scene_mod.builtin_names():
        flat = scene_mod.load(name)
        print(f"{name:12s} {value(flat, 'scene.description')}")
    return 0


def cmd_show(args):
    if args.help_keys:
        print(help_text())
        return 0
    if not args.scene:
        raise scene_mod.SceneError("jsph show needs a SCENE (one of "
                                   f"{', '.join(scene_mod.builtin_names())}, or a TOML file), "
                                   "or --help-keys")
    print(scene_mod.dumps(scene_mod.load(args.scene, args.sets)), end="")
    return 0


def cmd_plot(args):
    paths = plot.plot(args.path, args.out_dir)
    for p in paths:
        print(p)
    return 0


COMMANDS = {"run": cmd_run, "scenes": cmd_scenes, "show": cmd_show, "plot": cmd_plot}


def _missing_key(e: KeyError):
    key = e.args[0] if e.args else None
    if isinstance(key, str) and key in KEYS:
        spec = KEYS[key]
        return (f"the scene has no {key!r}, which this scene kind needs ({spec.doc}; "
                f"{spec.unit or 'no unit'}, allowed {spec.range_text()})")
    return None


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    debug = getattr(args, "debug", False)
    commands = dict(COMMANDS)
    batch = _batch_module()
    if batch is not None:
        commands.update(getattr(batch, "COMMANDS", {}))
    try:
        return commands[args.cmd](args)
    except Exception as e:  # noqa: BLE001 - one line for the user, the traceback with --debug
        if debug:
            raise
        message, code = _explain(e, SimulationError, NeighborOverflowError)
        print(f"jsph: {message}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        if debug:
            raise
        print("jsph: interrupted", file=sys.stderr)
        return 130


def _explain(e: Exception, SimulationError, NeighborOverflowError):
    """(one-line message, exit code) for an exception reaching the command line: 2 bad input,
    3 a run that failed, 1 a bug (with a pointer to --debug)."""
    if isinstance(e, (scene_mod.SceneError, NeighborOverflowError, ValueError, OSError)):
        return f"error: {e}", 2
    if isinstance(e, SimulationError):
        return f"run failed: {e}", 3
    if isinstance(e, KeyError) and _missing_key(e) is not None:
        return f"error: {_missing_key(e)}", 2
    what = f"KeyError {e}" if isinstance(e, KeyError) else f"{type(e).__name__}: {e}"
    return f"internal error: {what} (rerun with --debug for the traceback)", 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
