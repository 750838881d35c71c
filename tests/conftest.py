"""Test configuration: float64 available (tests choose their dtype explicitly); CPU only."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)


import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture
def run_script(tmp_path):
    """run_script(source, *args) runs `source` as a fresh Python process on CPU (tests that need
    their own XLA device count or jax.distributed) and returns the JSON it printed after
    'RESULT'; a failing script fails the test with its stderr."""
    def run(source: str, *args: str):
        script = tmp_path / "script.py"
        script.write_text(source)
        p = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True,
                           timeout=600, env={**os.environ, "JAX_PLATFORMS": "cpu"})
        assert p.returncode == 0, p.stderr[-3000:]
        return json.loads(p.stdout.split("RESULT", 1)[1])
    return run
