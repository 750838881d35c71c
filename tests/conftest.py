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
    """run_script(source, *args, devices=N) runs `source` as a fresh Python process on CPU in
    float64 (as this test process), with N forced host devices if given (tests that need their
    own XLA device count or jax.distributed), and returns the JSON it printed after 'RESULT'; a
    failing script fails the test with its stderr."""
    def run(source: str, *args: str, devices: int | None = None):
        script = tmp_path / "script.py"
        script.write_text(source)
        env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_ENABLE_X64": "1"}
        if devices:
            env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
        p = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True,
                           timeout=600, env=env)
        assert p.returncode == 0, p.stderr[-3000:]
        return json.loads(p.stdout.split("RESULT", 1)[1])
    return run
