"""The `jsph` command line: run, scenes, show (later: sweep, grad, calibrate, plot).

    jsph run SCENE [--set KEY=VALUE ...] [--summary PATH.json]
    jsph scenes
    jsph show SCENE [--set ...]            # the fully resolved scene as TOML

Errors in the input print one line naming the key, the value and the allowed range, and exit with
status 2; a run that fails (instability, overflow) exits with status 3. `--debug` shows tracebacks.
"""
from __future__ import annotations

import argparse
import json
import sys

from . import scene as scene_mod


def _parser():
    p = argparse.ArgumentParser(prog="jsph", description="Differentiable SPH for impact and Cold Spray")
    p.add_argument("--debug", action="store_true", help="show Python tracebacks")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a scene")
    r.add_argument("scene", help="built-in scene name or path to a TOML scene file")
    r.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    r.add_argument("--summary", metavar="PATH.json", help="write the summary JSON here")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    sub.add_parser("scenes", help="list the built-in scenes")
    s = sub.add_parser("show", help="print the resolved scene as TOML")
    s.add_argument("scene")
    s.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    return p


def cmd_run(args):
    from . import build, driver
    flat = scene_mod.load(args.scene, args.sets)
    sim = build.build(flat)
    result = driver.run(sim, progress=not args.quiet and sys.stderr.isatty())
    text = json.dumps(result.summary, indent=2, default=float)
    if args.summary:
        write_atomic(args.summary, text)
    print(text)
    return 0


def write_atomic(path, text):
    """Write text to path through a temporary file, so a failure never leaves half a file."""
    import os
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def cmd_scenes(args):
    for name in scene_mod.builtin_names():
        flat = scene_mod.load(name)
        print(f"{name:12s} {flat.get('scene.description', '')}")
    return 0


def cmd_show(args):
    print(scene_mod.dumps(scene_mod.load(args.scene, args.sets)), end="")
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from .driver import SimulationError
    from .neighbors import NeighborOverflowError
    try:
        return {"run": cmd_run, "scenes": cmd_scenes, "show": cmd_show}[args.cmd](args)
    except (scene_mod.SceneError, NeighborOverflowError, ValueError) as e:
        if args.debug:
            raise
        print(f"jsph: error: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:
        if args.debug:
            raise
        print(f"jsph: run stopped: {e}", file=sys.stderr)
        return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
