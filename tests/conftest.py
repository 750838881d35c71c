"""Test configuration: float64 available (tests choose their dtype explicitly); CPU only; one
persistent XLA compilation cache for the whole session.

The suite is bound by XLA compile time: on a 2-core CPU, three quarters of a short impact test is
compiling, and the first `jsph run` of a process compiles its programs and about a hundred small
op-by-op kernels anew. The session's cache (JAX_COMPILATION_CACHE_DIR, a fresh temporary
directory made by the first process that imports this file and inherited by the pytest-xdist
workers, the scripts of `run_script`, the CLI's subprocesses and the notebooks' kernels) lets a
program that one process compiled load in another. A cached executable is the compiled program
itself (jax keys it on the program, the compile options and the jax version), so no test sees
other numbers; a user's own JAX_COMPILATION_CACHE_DIR is kept.

The pure-JAX slot loops run without unrolling here (JSPH_SLOT_UNROLL=1, inherited the same way;
a user's own setting is kept): their programs, and the derivatives that the native ops take from
them, compile faster, and the results are the same to the bit
(test_sph.py::test_slot_loop_unroll_changes_no_bit checks it against the default)."""
import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JSPH_SLOT_UNROLL", "1")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jsph-test-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)     # the process that made it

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
