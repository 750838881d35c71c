"""The `jsph` command line: scene round trip, bad input at build time and at run time, one
subprocess for the real console script (exit code, no traceback, no file left behind).

Runs use the cylinder scene at a coarse spacing (314 particles) with contact off, for a few
dozen steps: each compile costs seconds on 2 cores.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from jsph.cli import cli
from jsph.core import geometry
from jsph.scenes import scene
from jsph.scenes.impact import check_bodies_apart

TINY = ["--set", "contact.enabled=false", "--set", "adhesion.enabled=false",
        "--set", "discretization.spacing=5e-6", "--set", "run.t_end=5e-9"]

# fields of the summary that are measurements of the machine, not results of the run
TIMING = {"wall_seconds", "compile_seconds", "particle_steps_per_second", "output"}


def _run(argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_toml_round_trip_gives_the_same_summary(tmp_path, capsys):
    """`jsph show cylinder --set ... > my.toml; jsph run my.toml` == `jsph run cylinder --set ...`."""
    # numerics off only to keep the two compiles cheap; the keys still travel through the file
    light = TINY + ["--set", "numerics.hourglass=0", "--set", "numerics.visc_alpha=0"]
    code, toml_text, _ = _run(["show", "cylinder", *light], capsys)
    assert code == 0
    path = tmp_path / "my.toml"
    path.write_text(toml_text)
    code, out_file, _ = _run(["run", str(path), "--quiet", "--summary", str(tmp_path / "a.json")], capsys)
    assert code == 0
    code, out_builtin, _ = _run(["run", "cylinder", *light, "--quiet"], capsys)
    assert code == 0
    a = json.loads((tmp_path / "a.json").read_text())
    assert a == json.loads(out_file)            # the file and stdout carry the same summary
    b = json.loads(out_builtin)
    for s in (a, b):
        for k in TIMING:
            s.pop(k, None)
    assert a == b
    assert a["status"] == "complete" and a["steps"] == 30 and a["particles"] == 314
    for key in ("scene", "particles", "steps", "dt", "simulated_time", "energy"):
        assert key in a


def test_dt_above_stability_limit_is_refused(tmp_path, capsys):
    out = tmp_path / "run.h5"
    code, _, err = _run(["run", "cylinder", *TINY, "--set", "run.dt=1e-8", "--out", str(out)], capsys)
    assert code == 2
    assert "run.dt = 1e-08 s is above the stability limit" in err and "run.force_dt" in err
    assert err.count("\n") == 1 and not out.exists()


def test_neighbor_capacity_overflow_is_refused(tmp_path, capsys):
    out = tmp_path / "run.h5"
    code, _, err = _run(["run", "cylinder", *TINY, "--set", "discretization.neighbor_capacity=4",
                         "--out", str(out)], capsys)
    assert code == 2
    assert "discretization.neighbor_capacity" in err and "jsph: error:" in err
    assert err.count("\n") == 1 and not out.exists()


def test_overlapping_bodies_are_refused():
    """The builder's check: two boxes whose lattices interpenetrate by half a box."""
    s = 1e-6
    a = geometry.box([4e-6, 4e-6, 4e-6], s, "sc", 0, 0.5)
    b = geometry.box([4e-6, 4e-6, 4e-6], s, "sc", 1, 0.5).translated(np.array([0.0, 0.0, 2e-6]))
    ps = geometry.concat(a, b)
    with pytest.raises(scene.SceneError, match=r"bodies overlap at the start: particle \d+ \(body [01]\)"):
        check_bodies_apart(ps, s)
    # the same boxes one touching distance apart (their surface layers one spacing apart) pass
    far = geometry.box([4e-6, 4e-6, 4e-6], s, "sc", 1, 0.5)
    dz = a.x[:, 2].max() + s - far.x[:, 2].min()
    check_bodies_apart(geometry.concat(a, far.translated(np.array([0.0, 0.0, dz]))), s)


def test_option_misuse(capsys):
    code, _, err = _run(["run", "cylinder", "--every", "10"], capsys)
    assert code == 2 and "--every and --checkpoint-every need --out" in err
    code, _, err = _run(["run"], capsys)
    assert code == 2 and "needs a SCENE" in err
    code, _, err = _run(["run", "cylinder", "--resume", "x.h5"], capsys)
    assert code == 2 and "--resume RUN.h5 takes no SCENE" in err
    code, _, err = _run(["show"], capsys)
    assert code == 2 and "--help-keys" in err


def test_diverging_run_stops_with_step_and_particle(tmp_path, capsys):
    """dt 5x above the limit, forced: the run blows up within a few steps; the message names the
    step and the particle, exit 3, the file is kept but marked failed (never complete)."""
    import jsph
    out, summ = tmp_path / "div.h5", tmp_path / "div.json"
    code, _, err = _run(["run", "cylinder", *TINY, "--set", "run.t_end=1e-7", "--set", "run.dt=4e-9",
                         "--set", "run.force_dt=true", "--set", "numerics.hourglass=0",
                         "--set", "numerics.visc_alpha=0", "--out", str(out), "--summary", str(summ),
                         "--quiet"], capsys)
    assert code == 3
    assert err.count("\n") == 1 and err.startswith("jsph: run failed: step ")
    assert "at particle" in err and "Traceback" not in err
    run = jsph.load(out)
    assert run["status"] == "failed" and run["complete"] is False
    assert run["attrs"]["error"] in err
    assert run["attrs"]["steps_done"] < run["attrs"]["n_steps"]
    s = json.loads(summ.read_text())
    assert s["status"] == "failed" and s["error"] == run["attrs"]["error"]


def test_console_script_bad_input_no_traceback(tmp_path):
    """The installed entry point (python -m jsph): one line on stderr, exit 2, nothing written."""
    out = tmp_path / "run.h5"
    p = subprocess.run([sys.executable, "-m", "jsph", "run", "cylinder", "--set", "material.nu=0.5",
                        "--out", str(out), "--summary", str(tmp_path / "s.json")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.startswith("jsph: error: material.nu = 0.5 is out of range")
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    assert list(tmp_path.iterdir()) == []


def test_progress_log_and_bar(capsys, monkeypatch):
    """Progress output: plain lines (--log) with particle-steps/s and an ETA; the tqdm bar shows
    the same rate; nothing at all when disabled."""
    from types import SimpleNamespace

    from jsph.runs import driver
    sim = SimpleNamespace(model=SimpleNamespace(n=1000), n_steps=100, scene={"scene.name": "t"})
    import itertools
    clock = itertools.count(0.0, 2.0)            # every reading of the clock is 2 s later
    monkeypatch.setattr(driver.time, "perf_counter", lambda: next(clock))
    p = driver._Progress(sim, "log", 0, 1.5)
    p.update(50, 1e-9)           # 50 steps x 1000 particles in 2 s
    p.close()
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "jsph: t: 1000 particles, 100 steps, compiled in 1.5 s"
    assert err[1] == "jsph: step 50/100 (50%), t = 1e-09 s, 2.5e+04 particle-steps/s, ETA 0:00:02"
    p = driver._Progress(sim, True, 0, 1.5)
    p.update(100, 2e-9)
    p.close()
    err = capsys.readouterr().err
    assert "100/100" in err and "particle-steps/s" in err
    p = driver._Progress(sim, False, 0, 1.5)
    p.update(100, 2e-9)
    p.close()
    assert capsys.readouterr().err == ""


def test_plan_output_chunk_divides_the_snapshot_interval():
    assert cli.plan_output(1000, 10, 500, 1) == (10, 10)
    assert cli.plan_output(100000, 1200, 500, 1) == (1200, 400)     # largest divisor <= run.chunk
    assert cli.plan_output(100000, 1200, 500, 8) == (1200, 400)     # ... and a multiple of 8
    assert cli.plan_output(1660, None, 500, 1) == (17, 17)          # ~100 snapshots by default
    assert cli.plan_output(10**6, 503, 500, 1) == (503, 503)        # a prime: one chunk each
    with pytest.raises(scene.SceneError, match="--every 5 must be a multiple of run.record_every = 2"):
        cli.plan_output(1000, 5, 500, 2)


def test_missing_output_folder_is_found_before_the_run(tmp_path, capsys):
    code, _, err = _run(["run", "cylinder", *TINY, "--summary", str(tmp_path / "no" / "s.json")], capsys)
    assert code == 2 and "does not exist" in err
    code, _, err = _run(["run", "cylinder", *TINY, "--out", str(tmp_path / "no" / "r.h5")], capsys)
    assert code == 2 and "does not exist" in err


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_grad_several_parameters_with_timings(tmp_path, capsys, mode):
    """`jsph grad` with two --wrt on the two-mass link (k = 0.5, F_c = 0.5: the link breaks
    at t ~ 1.3 and the masses part, before any second contact): `ad`, `fd`, `fd_step` and
    `relative_error` keyed by parameter, AD within 1e-6 of the central differences for both
    (the outcome depends on both: dV/dG_c < 0, dV/dsigma_c > 0), the timings of each part and
    the compiled memory; reverse mode on the three checkpoint levels asked for."""
    path = tmp_path / "g.json"
    levels = ["--checkpoint-levels", "3"] if mode == "reverse" else []
    code, out, _ = _run(["grad", "two-mass", "--wrt", "adhesion.G_c", "--wrt", "adhesion.sigma_c",
                         "--of", "rebound_velocity", "--mode", mode, "--set", "run.t_end=2.0",
                         "--set", "spring.k=0.5", "--set", "adhesion.sigma_c=0.5",
                         "--summary", str(path), *levels], capsys)
    assert code == 0
    g = json.loads(path.read_text())
    assert g == json.loads(out)
    keys = ["adhesion.G_c", "adhesion.sigma_c"]
    assert g["mode"] == mode and g["wrt"] == keys
    for field in ("ad", "fd", "fd_step", "relative_error"):
        assert sorted(g[field]) == keys, field
    assert g["ad"]["adhesion.G_c"] < 0 < g["ad"]["adhesion.sigma_c"]
    for k in keys:
        assert g["relative_error"][k] < 1e-6, g
    for field in ("forward_seconds", "ad_seconds", "fd_seconds", "compile_seconds", "temp_bytes"):
        assert g[field] > 0, field
    if mode == "reverse":
        assert g["checkpoint_levels"] == 3 and len(g["checkpoint_lengths"]) == 3
        assert np.prod(g["checkpoint_lengths"]) >= 2000 and g["estimated_temp_bytes"] > 0


def test_grad_one_parameter_keeps_numbers_and_bad_key_is_named(tmp_path, capsys):
    """One --wrt: the fields stay numbers, dV/dG_c of the k = 0 link equals the closed form
    -(2/3) c / sqrt(1 - 2 G_c c), c = 1/M + 1/m (tests/test_two_mass.py); an unknown --wrt is
    refused with exit code 2 and the allowed names."""
    code, out, _ = _run(["grad", "two-mass", "--wrt", "adhesion.G_c", "--of", "rebound_velocity",
                         "--set", "run.t_end=0.6", "--set", "adhesion.sigma_c=0.5"], capsys)
    assert code == 0
    g = json.loads(out)
    c = 1.0 / 1.0 + 1.0 / 2.0
    assert g["wrt"] == "adhesion.G_c" and isinstance(g["ad"], float)
    assert g["ad"] == pytest.approx(-(2 / 3) * c / np.sqrt(1 - 2 * 0.2 * c), rel=1e-8)
    assert g["relative_error"] < 1e-6 and g["forward_seconds"] > 0
    code, _, err = _run(["grad", "two-mass", "--wrt", "adhesion.nope", "--of", "rebound_velocity",
                         "--summary", str(tmp_path / "bad.json")], capsys)
    assert code == 2 and "adhesion.nope" in err and "allowed" in err
    assert not (tmp_path / "bad.json").exists()
    for extra, words in ((["--mode", "reverse", "--checkpoint-levels", "0"], "allowed 1 to 8"),
                         (["--checkpoint-levels", "2"], "reverse only")):
        code, _, err = _run(["grad", "two-mass", "--wrt", "adhesion.G_c", "--of", "rebound_velocity",
                             *extra, "--summary", str(tmp_path / "bad.json")], capsys)
        assert code == 2 and "--checkpoint-levels" in err and words in err, err
        assert not (tmp_path / "bad.json").exists()
