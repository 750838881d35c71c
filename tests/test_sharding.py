"""Scale-out (issue 8): the calibration loss and gradient do not depend on the device count (two
forced host devices against one, three velocities padded to four with a zero-weight copy), and a
sweep under `jax.distributed` with two local processes (one CPU device each, gloo collectives)
gathers the same results in every process as a single-process sweep.

Small scene: the plane-strain disc of tests/test_gradients.py (5 um spacing, elastic, float64)."""
import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import jsph
from jsph.runs import sharding, sweep

CAL = ["discretization.spacing=5e-6", "run.t_end=6.0e-8", "numerics.precision=float64",
       "material.plastic=false", "boundary.absorbing=false", "impact.velocity=60",
       "adhesion.G_c=40.0", "adhesion.sigma_c=300e6", "adhesion.relaxation=1.0"]
SWEEP = ["discretization.spacing=5e-6", "run.t_end=2e-8", "numerics.precision=float64",
         "material.plastic=false", "boundary.absorbing=false", "adhesion.enabled=false"]
VELOCITIES = [20.0, 80.0, 160.0]       # 160 m/s reaches the target within t_end; 3 = not a multiple of 2


def test_padding_helpers():
    assert sharding.padded_batch(3, 2) == 4
    assert sharding.padded_batch(3, 1) == 3
    assert sharding.padded_batch(10, 4, batch=5) == 8
    assert sharding.padded_batch(1, 4) == 4
    assert sharding.pad_indices([3, 4, 5], 4) == [3, 4, 5, 5]
    with pytest.raises(jsph.SceneError, match="allowed 1.."):
        sharding.device_count(len(__import__("jax").devices()) + 1)


CALIBRATE = textwrap.dedent("""
    import json, sys
    import numpy as np
    import jsph
    from jsph.runs import calibrate
    flat = jsph.load_scene("disc2d", json.loads(sys.argv[1]))
    out = {}
    for d in (1, 2):
        vj, theta0, info = calibrate.loss_function(
            flat, [50.0, 60.0, 70.0], window=(55.0, 65.0), width=0.2,
            fit=["adhesion.G_c", "adhesion.sigma_c"], devices=d)
        (loss, s), g = vj(theta0)
        out[d] = {"loss": float(loss), "s": np.asarray(s).tolist(), "grad": np.asarray(g).tolist(),
                  "batch": info["batch"]}
    print("RESULT" + json.dumps(out))
""")


def test_calibration_loss_and_gradient_match_between_1_and_2_devices(run_script):
    out = run_script(CALIBRATE, json.dumps(CAL), devices=2)
    one, two = out["1"], out["2"]
    assert (one["batch"], two["batch"]) == (3, 4)      # three velocities padded to four on 2 devices
    s = np.array(one["s"])                             # signed sticking margins
    assert np.all(np.isfinite(s)), s
    assert np.all(np.abs(one["grad"]) > 1e-4), one["grad"]
    # The loss is the documented logistic mean over the three real velocities (the padding copy
    # weighs 0): softplus(-y s / width), y = +1 inside the window, -1 outside.
    y = np.array([-1.0, 1.0, -1.0])
    assert one["loss"] == pytest.approx(np.mean(np.logaddexp(0.0, -y * s / 0.2)), rel=1e-12)
    np.testing.assert_allclose(two["s"], one["s"], rtol=1e-10)
    assert two["loss"] == pytest.approx(one["loss"], rel=1e-10)
    np.testing.assert_allclose(two["grad"], one["grad"], rtol=1e-9)


MULTIPROCESS = textwrap.dedent("""
    import json, os, sys
    pid, port = int(sys.argv[1]), sys.argv[2]
    import jax
    jax.config.update("jax_enable_x64", True)
    from jsph.runs import sharding
    sharding.initialize(f"127.0.0.1:{port}", 2, pid)
    import jsph
    from jsph.runs import sweep
    assert jax.process_count() == 2 and len(jax.local_devices()) == 1, jax.devices()
    flat = jsph.load_scene("disc2d", json.loads(sys.argv[3]))
    res = sweep.sweep(flat, {"impact.velocity": json.loads(sys.argv[4])})
    out = {"devices": res.devices, "batch": res.batch, "main": sharding.is_main_process(),
           "runs": [[r["impact.velocity"], r["steps"], r["rebound_velocity"], r["energy"]["kinetic"],
                     r["energy"]["internal"]] for r in res.runs]}
    print("RESULT" + json.dumps(out), flush=True)
""")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_sweep_gathers_the_single_process_result(tmp_path):
    script = tmp_path / "multiprocess.py"
    script.write_text(MULTIPROCESS)
    port = str(_free_port())
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, str(script), str(i), port, json.dumps(SWEEP),
                               json.dumps(VELOCITIES)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
    try:
        outs = [p.communicate(timeout=600) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (so, se) in zip(procs, outs):
        assert p.returncode == 0, se[-3000:]
    results = [json.loads(so.split("RESULT", 1)[1]) for so, _ in outs]
    assert [r["main"] for r in results] == [True, False]
    ref = sweep.sweep(jsph.load_scene("disc2d", SWEEP), {"impact.velocity": VELOCITIES}, devices=1)
    expected = np.array([[r["impact.velocity"], r["steps"], r["rebound_velocity"], r["energy"]["kinetic"],
                          r["energy"]["internal"]] for r in ref.runs])
    assert expected[2, 4] > 0.0          # the fastest member has hit the target: not a trivial free flight
    for r in results:
        assert (r["devices"], r["batch"]) == (2, 4)    # one device per process, 3 members padded to 4
        np.testing.assert_allclose(np.array(r["runs"]), expected, rtol=1e-10, atol=1e-20)
