"""Shared helpers of the benchmark scripts: machine description and JSON output."""
from __future__ import annotations

import json
import os
import pathlib
import platform
import re
import time

RESULTS = pathlib.Path(__file__).parent / "results"


def machine() -> dict:
    """The CPU model, its cores, whether it has AVX-512 (the model name does not say: "AMD EPYC"
    is Zen 3 without it on one host and Zen 4 with it on another), the pair-loop variant jsph
    runs there, and the software."""
    import jax
    cpu, flags = "unknown", []
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name") and cpu == "unknown":
                cpu = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = line.split(":", 1)[1].split()
                break
    except OSError:
        pass
    try:
        from jsph import native
        simd = native.simd_path()
    except Exception as e:          # no native library: say why, and still record the rest
        simd = f"unavailable ({e})"
    return {"cpu": cpu, "cores": os.cpu_count(), "avx512": "avx512f" in flags,
            "avx2": "avx2" in flags, "jsph_simd_path": simd, "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__,
            "devices": [d.device_kind for d in jax.devices()],
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def dumps(payload) -> str:
    """JSON indented by 2, except that a list of plain values (a time series, a vector) stays on
    one line: a per-step series of a 2,000-step run is then one line, not 2,000."""
    inline = {}

    def walk(o):
        if isinstance(o, dict):
            return {k: walk(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            if all(not isinstance(x, (dict, list, tuple)) for x in o):
                token = f"@@inline{len(inline)}@@"
                inline[token] = json.dumps(list(o), default=float)
                return token
            return [walk(x) for x in o]
        return o

    text = json.dumps(walk(payload), indent=2, default=float)
    return re.sub(r'"(@@inline\d+@@)"', lambda m: inline[m.group(1)], text)


def write(name: str, payload: dict) -> pathlib.Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / name
    payload = {"machine": machine(), **payload}
    path.write_text(dumps(payload))
    return path
