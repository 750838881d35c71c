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
    import jax
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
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
