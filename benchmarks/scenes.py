"""Each built-in scene run once at its defaults, as a user runs it -> benchmarks/results/scenes.json

    python benchmarks/scenes.py                          # cylinder, sphere, two-mass, disc2d
    python benchmarks/scenes.py --scenes cylinder disc2d # only these; other entries are kept

Every scene runs as `jsph run SCENE --quiet --summary FILE` in a fresh process, so the wall time
includes start-up, the build and compilation, as a user sees it. Recorded per scene: particles,
steps, the process's wall time, the driver's compile and stepping seconds, the load average before
and after, and whether the CPU has AVX-512 (jsph's packed float32 loops need it). This is the
README's scene table (benchmarks/report.py, table 'scenes').
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from _common import RESULTS, machine

SCENES = ("cylinder", "sphere", "two-mass", "disc2d")


def run(scene: str) -> dict:
    jsph = pathlib.Path(sys.executable).with_name("jsph")
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "s.json"
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        subprocess.run([str(jsph), "run", scene, "--quiet", "--summary", str(out)], check=True,
                       stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        s = json.loads(out.read_text())
    return {"command": f"jsph run {scene} --quiet --summary s.json", "particles": s["particles"],
            "steps": s["steps"], "process_seconds": wall, "compile_seconds": s["compile_seconds"],
            "wall_seconds": s["wall_seconds"], "status": s.get("status"),
            "load_average_before": list(load0), "load_average_after": list(os.getloadavg())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="*", default=list(SCENES), choices=SCENES)
    a = ap.parse_args(argv)
    path = RESULTS / "scenes.json"
    doc = json.loads(path.read_text()) if path.exists() else {"scenes": {}}
    m = machine()
    for scene in a.scenes:
        doc["scenes"][scene] = {**run(scene), "machine": m}
        print(scene, doc["scenes"][scene]["process_seconds"], flush=True)
        RESULTS.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=2) + "\n")
    print(path)


if __name__ == "__main__":
    main()
