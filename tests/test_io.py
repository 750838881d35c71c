"""HDF5 run files, XDMF, Ctrl-C and restart, through the real console script (subprocesses).

One uninterrupted run and one run interrupted by SIGINT (then resumed) of the same coarse
cylinder scene (314 particles, 297 steps, contact off) serve every test of this module.
"""
import json
import shutil
import signal
import subprocess
import sys
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest
import tomllib

import jsph
from jsph.scenes import scene

SETS = ["contact.enabled=false", "adhesion.enabled=false", "discretization.spacing=5e-6",
        "run.t_end=5e-8", "numerics.hourglass=0"]
ARGS = [a for s in SETS for a in ("--set", s)] + ["--every", "10", "--checkpoint-every", "50"]
JSPH = [sys.executable, "-m", "jsph"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("io")
    full = subprocess.Popen(JSPH + ["run", "cylinder", *ARGS, "--out", str(d / "full.h5"),
                                    "--summary", str(d / "full.json"), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    part = subprocess.Popen(JSPH + ["run", "cylinder", *ARGS, "--out", str(d / "part.h5"),
                                    "--summary", str(d / "part.json"), "--log"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # --log prints one line per chunk at first: interrupt as soon as the first chunk is done
    log = []
    for line in part.stderr:
        log.append(line)
        if line.startswith("jsph: step "):
            part.send_signal(signal.SIGINT)
            break
    p_out, p_err = part.communicate(timeout=300)
    f_out, f_err = full.communicate(timeout=300)
    assert full.returncode == 0, f_err
    shutil.copy(d / "part.h5", d / "interrupted.h5")
    interrupted_summary = json.loads((d / "part.json").read_text())
    res = subprocess.run(JSPH + ["run", "--resume", str(d / "part.h5"), "--quiet",
                                 "--summary", str(d / "resumed.json")],
                         capture_output=True, text=True, timeout=300)
    return {"dir": d, "part_code": part.returncode, "part_err": "".join(log) + p_err,
            "interrupted_summary": interrupted_summary, "resume": res,
            "full_summary": json.loads((d / "full.json").read_text())}


def test_file_layout(runs):
    path = runs["dir"] / "full.h5"
    flat = scene.load("cylinder", SETS)
    with h5py.File(path, "r") as f:
        a = f.attrs
        assert a["format"] == "jsph-run" and a["jsph_version"] == jsph.__version__
        assert a["status"] == "complete" and a["complete"]
        n, d, S = int(a["particles"]), int(a["dim"]), int(a["n_steps"])
        assert (n, d, S) == (314, 3, 297)
        assert a["steps_done"] == S and a["snapshot_every"] == 10
        assert a["unit_system"].startswith("SI")
        assert "Cauchy" in a["stress_measure"]
        assert scene.validate(scene.flatten(tomllib.loads(a["scene_toml"]))) == flat
        units = json.loads(a["units"])
        assert units["snapshots/x"] == "m" and units["snapshots/v"] == "m/s"
        assert units["snapshots/stress"] == "Pa" and units["series/kinetic"] == "J"
        assert units["series/t"] == "s" and units["series/work/viscosity"] == "J"
        for name in ("body", "X", "volume", "mass", "surface", "fixed", "connectivity"):
            assert f["particles"][name].shape[0] == n
        assert f["particles/X"].shape == (n, d)
        steps = f["snapshots/step"][()]
        assert list(steps) == list(range(0, S, 10)) + [S]
        k = len(steps)
        assert f["snapshots/x"].shape == (k, n, d) and f["snapshots/v"].shape == (k, n, d)
        assert f["snapshots/stress"].shape == (k, n, d, d)
        for name in ("x", "v", "stress", "step", "time"):
            assert f["snapshots"][name].attrs["unit"] == units[f"snapshots/{name}"]
        T = S + 1                                   # step 0 and every step (record_every = 1)
        assert list(f["series/step"][()]) == list(range(T))
        for name, shape in (("t", (T,)), ("kinetic", (T, 2)), ("internal", (T, 2)),
                            ("momentum", (T, 2, d)), ("com_velocity", (T, 2, d)),
                            ("impactor_velocity", (T,)), ("total_energy", (T,)),
                            ("work/viscosity", (T,))):
            assert f["series"][name].shape == shape, name
        np.testing.assert_array_equal(f["series/impactor_velocity"][()],
                                      f["series/com_velocity"][:, 0, -1])
        np.testing.assert_allclose(f["series/t"][()], f["series/step"][()] * a["dt"], rtol=1e-5)
        # the impactor starts at -impact.velocity along z
        np.testing.assert_allclose(f["series/impactor_velocity"][0], -20.0, rtol=1e-6)
        assert f["checkpoint"].attrs["step"] == S
        summary = json.loads(a["summary"])
    assert summary == runs["full_summary"]


def test_stress_is_cauchy_of_the_svk_law(runs):
    """The stored stress is sigma = F S F^T / det F with S = lambda tr(E) I + 2 mu E (SVK),
    recomputed here from the checkpoint's deformation gradient with numpy."""
    run = jsph.load(runs["dir"] / "full.h5", checkpoint=True)
    F = run["checkpoint"]["state"]["terms"]["sph"]["F"].astype(np.float64)
    E_mod, nu = run["scene"]["material"]["E"], run["scene"]["material"]["nu"]
    lam, mu = E_mod * nu / ((1 + nu) * (1 - 2 * nu)), E_mod / (2 * (1 + nu))
    G = 0.5 * (np.einsum("nki,nkj->nij", F, F) - np.eye(3))
    S = lam * np.trace(G, axis1=1, axis2=2)[:, None, None] * np.eye(3) + 2 * mu * G
    sigma = F @ S @ np.swapaxes(F, 1, 2) / np.linalg.det(F)[:, None, None]
    got = run["snapshots"]["stress"][-1]
    scale = np.abs(sigma).max()
    assert scale > 0
    np.testing.assert_allclose(got, sigma, atol=1e-4 * scale)
    np.testing.assert_allclose(got, np.swapaxes(got, 1, 2), atol=1e-4 * scale)   # symmetric


def test_load_api(runs):
    run = jsph.load(runs["dir"] / "full.h5")
    assert run["status"] == "complete" and run["complete"] is True
    assert set(run) >= {"attrs", "scene", "summary", "particles", "snapshots", "series", "units"}
    assert isinstance(run["snapshots"]["x"], np.ndarray)
    assert set(run["series"]["work"]) == {"viscosity"}
    assert run["scene"]["impact"]["velocity"] == 20.0
    assert "checkpoint" not in run


def test_xdmf_points_at_existing_datasets(runs):
    d = runs["dir"]
    root = ET.parse(d / "full.xmf").getroot()
    grids = root.findall("./Domain/Grid/Grid")
    with h5py.File(d / "full.h5", "r") as f:
        n, S = int(f.attrs["particles"]), len(f["snapshots/step"])
        assert root.find("./Domain/Grid").get("CollectionType") == "Temporal"
        assert len(grids) == S
        times = [float(g.find("Time").get("Value")) for g in grids]
        np.testing.assert_array_equal(times, f["snapshots/time"][()])
        checked = 0
        for gi, g in enumerate(grids):
            topo = g.find("Topology")
            assert topo.get("TopologyType") == "Polyvertex" and int(topo.get("NumberOfElements")) == n
            assert g.find("Geometry").get("GeometryType") == "XYZ"
            names = {a.get("Name") for a in g.findall("Attribute")}
            assert {"velocity", "stress", "body"} <= names
            for item in g.iter("DataItem"):
                if item.get("Format") != "HDF":
                    continue
                fname, dpath = item.text.strip().split(":")
                assert fname == "full.h5"
                ds = f[dpath]
                assert tuple(int(x) for x in item.get("Dimensions").split()) == ds.shape
                assert int(item.get("Precision")) == ds.dtype.itemsize
                checked += 1
            for slab in g.iter("DataItem"):
                if slab.get("ItemType") != "HyperSlab":
                    continue
                sel, data = slab.findall("DataItem")
                r = len(data.get("Dimensions").split())
                start, stride, count = np.array(sel.text.split(), int).reshape(3, r)
                assert start[0] == gi and list(stride) == [1] * r and count[0] == 1
                assert tuple(count) == tuple(int(x) for x in slab.get("Dimensions").split())
                assert count[1] == n
        assert checked > 0


def test_sigint_leaves_a_valid_file_that_says_how_far(runs):
    assert runs["part_code"] == 130, runs["part_err"]
    assert "Traceback" not in runs["part_err"]
    assert "interrupted at step" in runs["part_err"] and "--resume" in runs["part_err"]
    d = runs["dir"]
    run = jsph.load(d / "interrupted.h5", checkpoint=True)
    a = run["attrs"]
    assert run["status"] == "interrupted" and run["complete"] is False
    done = a["steps_done"]
    assert 0 < done < a["n_steps"] and done % 10 == 0          # stopped at a chunk boundary
    assert run["series"]["step"][-1] == done and len(run["series"]["t"]) == done + 1
    assert run["snapshots"]["step"][-1] == done
    assert run["checkpoint"]["attrs"]["step"] == done
    s = runs["interrupted_summary"]
    assert s["status"] == "interrupted" and s["interrupted"] is True and s["steps"] == done


def test_resume_reaches_the_uninterrupted_state_bit_for_bit(runs):
    res = runs["resume"]
    assert res.returncode == 0, res.stderr
    d = runs["dir"]
    full = jsph.load(d / "full.h5", checkpoint=True)
    resumed = jsph.load(d / "part.h5", checkpoint=True)
    assert resumed["status"] == "complete"
    assert resumed["attrs"]["steps_done"] == full["attrs"]["steps_done"]
    assert resumed["attrs"]["resumes"] == 1
    assert resumed["attrs"]["resumed_from"] == runs["interrupted_summary"]["steps"]

    def same(a, b, path):
        if isinstance(a, dict):
            assert set(a) == set(b), path
            for k in a:
                same(a[k], b[k], f"{path}/{k}")
        else:
            assert a.dtype == b.dtype and np.array_equal(a, b), path   # bit-identical
    same(full["checkpoint"]["state"], resumed["checkpoint"]["state"], "state")
    same(full["series"], resumed["series"], "series")
    np.testing.assert_array_equal(full["snapshots"]["x"][-1], resumed["snapshots"]["x"][-1])
    # the resumed summary covers the whole run: same physics fields as the uninterrupted one
    a, b = runs["full_summary"], json.loads((d / "resumed.json").read_text())
    for k in ("steps", "simulated_time", "energy", "rebound_velocity", "impactor_velocity_min"):
        assert a[k] == b[k], k
    assert b["resumed_from_step"] == runs["interrupted_summary"]["steps"]


def test_resume_of_a_complete_file_does_nothing(runs):
    p = subprocess.run(JSPH + ["run", "--resume", str(runs["dir"] / "full.h5")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "already complete" in p.stderr


def test_checkpoint_carries_a_rereferenced_model(tmp_path):
    """After a reference-configuration update (plasticity) the model is no longer the one the
    scene builds: the restart point stores it and resume restores every array exactly."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from jsph import io
    from jsph.scenes.build import build

    flat = scene.load("disc2d", ["discretization.spacing=5e-6", "adhesion.enabled=false",
                                 "contact.enabled=false"])
    sim = build(flat)
    assert sim.rereference is not None
    # a state of the right layout without running the (slow, eager) initial force evaluation
    shapes = jax.eval_shape(sim.init, sim.params)
    state = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    state = state.replace(x=sim.model.X)
    # an affine stretch of every particle: a distorted configuration to re-reference
    A = jnp.asarray([[1.3, 0.2], [0.0, 0.8]], state.x.dtype)
    state = state.replace(x=state.x @ A.T, terms={**state.terms, "sph": {
        **state.terms["sph"], "F": jnp.broadcast_to(A, state.terms["sph"]["F"].shape)}})
    new_sim, new_state = sim.rereference(sim, sim.params, state)
    w = io.RunWriter.create(tmp_path / "r.h5", sim, sim.params, every=10, chunk=10, record_every=1)
    w.set_sim(new_sim)
    w.checkpoint(new_state)
    w.close()
    attrs, st, params, model = io.read_checkpoint(tmp_path / "r.h5")
    assert attrs["rereferences"] == 1 and model is not None
    # the closest pair of the new reference, against scipy's all-pairs distances within each body
    from scipy.spatial.distance import pdist
    x, body = np.asarray(new_state.x, np.float64), np.asarray(sim.model.body)
    closest = min(pdist(x[body == b]).min() for b in np.unique(body)) / sim.model.spacing
    assert 0.3 < closest < 0.9                   # the stretch above brought neighbours closer
    np.testing.assert_allclose(new_sim.info["min_reference_pair_over_spacing"], closest, rtol=1e-6)
    np.testing.assert_allclose(attrs["min_reference_pair_over_spacing"], closest, rtol=1e-6)
    restored = io.restore_model(sim.model, model)          # template: the scene's model
    for (p, a), (_, b) in zip(io.state_paths(new_sim.model), io.state_paths(restored)):
        assert a.dtype == b.dtype and np.array_equal(a, b), p
    assert not np.array_equal(restored.X, sim.model.X)
    assert dataclasses.replace(restored).terms == sim.model.terms
    back = io.restore_state(jax.eval_shape(sim.init, sim.params), st)
    for (p, a), (_, b) in zip(io.state_paths(new_state), io.state_paths(back)):
        assert np.array_equal(a, b), p


def test_checkpoint_every_writes_restart_points(tmp_path, monkeypatch, capsys):
    """--checkpoint-every 10 with snapshots every 5: restart points at steps 10 and 20 during
    the run (a hard kill after them leaves a resumable file) and one at the end (30)."""
    from jsph.cli import cli
    from jsph import io
    taken = []
    orig = io.RunWriter.checkpoint

    def spy(self, state):
        orig(self, state)
        with_file = int(self.f["checkpoint"].attrs["step"])
        taken.append((int(state.step), with_file, self.f.attrs["status"]))
    monkeypatch.setattr(io.RunWriter, "checkpoint", spy)
    out = tmp_path / "c.h5"
    code = cli.main(["run", "cylinder", *[a for s in SETS[:3] for a in ("--set", s)],
                     "--set", "run.t_end=5e-9", "--set", "numerics.hourglass=0",
                     "--set", "numerics.visc_alpha=0", "--out", str(out), "--every", "5",
                     "--checkpoint-every", "10", "--quiet"])
    assert code == 0
    assert taken == [(10, 10, "running"), (20, 20, "running"), (30, 30, "running")]
    run = jsph.load(out, checkpoint=True)
    assert run["status"] == "complete" and run["checkpoint"]["attrs"]["step"] == 30
    assert list(run["snapshots"]["step"]) == [0, 5, 10, 15, 20, 25, 30]


def test_second_ctrl_c_during_a_write_waits_for_it(tmp_path, monkeypatch, capsys):
    """Two SIGINTs while the writer is recording step 20: the write completes, then the run
    aborts; the file is valid, consistent (series, snapshots, restart point all at step 20)."""
    import os

    from jsph.cli import cli
    from jsph import io
    orig = io.RunWriter.on_chunk

    def hooked(self, state, rec):
        if int(state.step) == 20:
            os.kill(os.getpid(), signal.SIGINT)        # stop after this chunk ...
            os.kill(os.getpid(), signal.SIGINT)        # ... no: abort now (mid-write)
        orig(self, state, rec)
    monkeypatch.setattr(io.RunWriter, "on_chunk", hooked)
    out = tmp_path / "ab.h5"
    code = cli.main(["run", "cylinder", *[a for s in SETS[:3] for a in ("--set", s)],
                     "--set", "run.t_end=1e-8", "--set", "numerics.hourglass=0",
                     "--out", str(out), "--every", "10", "--quiet"])
    assert code == 130
    run = jsph.load(out, checkpoint=True)
    assert run["status"] == "interrupted" and run["attrs"]["steps_done"] == 20
    assert run["checkpoint"]["attrs"]["step"] == 20 and run["series"]["step"][-1] == 20
    assert list(run["snapshots"]["step"]) == [0, 10, 20]
    n = len(run["series"]["step"])
    assert all(len(v) == n for v in run["series"].values() if isinstance(v, np.ndarray))
