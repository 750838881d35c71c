"""The sphere scene (§4) at a very coarse resolution (5 µm spacing: 81 + 338 particles, a smaller
block): Johnson–Cook impacts with contact, adhesion, absorbing sides and the reference update.

- 500 m/s: the energy balance (initial kinetic energy = kinetic + elastic + plastic dissipation +
  adhesion + absorbed + viscous/hourglass/contact losses) closes within 2 %.
- 1000 m/s: reaches 0.35 µs without NaN, without any impactor particle passing through the
  substrate, with the reference configuration updated on the way.
- The reference update itself: stress, plastic strain, temperature, masses and the nodal forces
  of a homogeneously deformed block carry over.
- A run that goes unstable stops with a message naming the step, the particle and the quantity,
  and the partial result stays readable.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsph
from jsph.runs import driver
from jsph.core import geometry
from jsph.physics import plasticity, sph
from jsph import step as S
from jsph.physics.model import build_model

TABLE2 = dict(E=70e9, nu=0.3, rho=2700.0, A=148.4e6, B=345.5e6, N=0.183, C=0.001, pdot0=1.0,
              M=0.9, T0=300.0, T_melt=916.0, cp=904.0, taylor_quinney=0.9)
COARSE = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]"]


def coarse_run(*sets, throw=True):
    flat = jsph.load_scene("sphere", COARSE + list(sets))
    sim = jsph.build(flat)
    return driver.run(sim, progress=False, throw=throw)


def test_jc_impact_500_energy_balance():
    r = coarse_run("impact.velocity=500", "run.t_end=1.0e-7")
    s, e = r.summary, r.summary["energy"]
    assert s["error"] is None
    assert abs(e["balance_error"]) < 0.02, e
    assert e["max_balance_error"] < 0.02, e
    # every part is there and has the right sign; plastic work dominates at 500 m/s
    for k in ("kinetic", "internal", "plastic_dissipation", "adhesion", "absorbed"):
        assert e[k] >= 0.0, (k, e[k])
    assert e["plastic_dissipation"] > 0.2 * e["initial"]
    assert e["absorbed"] > 0.0
    np.testing.assert_allclose(e["heat"], 0.9 * e["plastic_dissipation"], rtol=1e-5)
    assert s["max_plastic_strain"] > 0.2 and s["max_temperature"] > 320.0


def _impactor_inside_target(x, body, spacing):
    """Impactor particles with a target particle closer than half a spacing (overlap), or below
    the target's lowest particle (through it)."""
    xi, xt = x[body == 0], x[body == 1]
    d = np.linalg.norm(xi[:, None, :] - xt[None, :, :], axis=-1)
    overlap = np.sum(d.min(axis=1) < 0.5 * spacing)
    below = np.sum(xi[:, 2] < xt[:, 2].min())
    return int(overlap), int(below)


def test_jc_impact_1000_reaches_end_without_tunnelling():
    r = coarse_run("impact.velocity=1000", "run.t_end=3.5e-7")
    s = r.summary
    assert s["error"] is None
    assert s["simulated_time"] >= 3.5e-7 * (1 - 1e-6)
    x = np.asarray(r.state.x)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(np.asarray(r.state.v)))
    overlap, below = _impactor_inside_target(x, np.asarray(r.sim.model.body), 5e-6)
    assert overlap == 0 and below == 0
    assert s["min_gap_over_spacing"] > -0.05
    assert s["rereferences"] >= 1                      # the large-distortion path was exercised
    assert s["max_plastic_strain"] > 1.0
    assert abs(s["energy"]["balance_error"]) < 0.02, s["energy"]


def _block(plastic_state=True):
    s = 1e-6
    ps = geometry.box([6e-6, 6e-6, 6e-6], s, "sc", 0, 0.5)
    opts = {"material": "johnson_cook", "eos": "linear", "thermal_softening": True,
            "rereference": True}
    model = build_model(ps, 1.2 * s, ["sph"], options=opts,
                        extra={"volume0": jnp.asarray(ps.volume, jnp.float64)}, dtype=jnp.float64)
    p = {f"material.{k}": jnp.asarray(v, jnp.float64) for k, v in TABLE2.items()}
    p.update({"run.dt": jnp.asarray(1e-11), "numerics.rereference_strain": jnp.asarray(0.5)})
    return ps, model, p


def test_rereference_carries_state_and_forces():
    ps, model, p = _block()
    # a homogeneous isochoric stretch with rotation, beyond yield, applied in 20 increments
    st = S.initial_state(model, p, jnp.zeros_like(model.X))
    X = np.asarray(model.X)
    c = X.mean(0)
    sub = st.terms["sph"]

    @jax.jit
    def load(sub, x):
        F = sph.deformation_gradient(model, x)
        P, sub, _ = plasticity.stress_update(model, p, sub, F, None)
        return P, dict(sub, F=F)

    for k in range(1, 21):
        e = 0.3 * k / 20
        th = 0.5 * k / 20
        R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        Fk = R @ np.diag([np.exp(e), np.exp(-e / 2), np.exp(-e / 2)])
        x = jnp.asarray(c + (X - c) @ Fk.T)
        P, sub = load(sub, x)
    st = st.replace(x=x, terms={**st.terms, "sph": sub})
    f_before = np.asarray(sph.internal_force(model, P))
    m_before = np.asarray(S.masses(model, p))
    new_model, new_st = plasticity.rereference(model, st)
    nsub = new_st.terms["sph"]
    np.testing.assert_allclose(np.asarray(nsub["F"]), np.broadcast_to(np.eye(3), (model.n, 3, 3)))
    for k in ("sigma", "p", "T", "e_int", "w_p"):
        np.testing.assert_array_equal(np.asarray(nsub[k]), np.asarray(sub[k]))
    np.testing.assert_allclose(np.asarray(S.masses(new_model, p)), m_before, rtol=1e-12)
    # the current volumes: det F of a homogeneous isochoric map is 1 (interior particles)
    interior = ~np.asarray(ps.surface)
    np.testing.assert_allclose(np.asarray(new_model.volume)[interior], ps.volume[interior], rtol=1e-9)
    assert float(np.max(nsub["p"])) > 0.2
    # nodal forces from the new reference, P = sigma at F = I, equal the old ones (the same Cauchy
    # stress, divergence taken on the current configuration either way)
    F_new = sph.deformation_gradient(new_model, new_st.x)
    np.testing.assert_allclose(np.asarray(F_new)[interior], np.broadcast_to(np.eye(3), (interior.sum(), 3, 3)), atol=1e-9)
    f_after = np.asarray(sph.internal_force(new_model, nsub["P"]))
    # Particle by particle the surface forces differ at the discretisation level (the kernel
    # neighbourhoods differ); the traction resultant on each half of the block must carry over.
    scale = np.abs(f_before).max()
    xc = np.asarray(new_st.x)
    axis = np.asarray(Fk[:, 0]) / np.linalg.norm(Fk[:, 0])         # current stretch direction
    half = (xc - xc.mean(0)) @ axis > 0
    r_before, r_after = f_before[half].sum(0), f_after[half].sum(0)
    assert np.linalg.norm(r_after - r_before) < 0.02 * np.linalg.norm(r_before), (r_before, r_after)
    assert np.max(np.abs(f_after - f_before)) < 0.25 * scale
    np.testing.assert_allclose(f_after.sum(0), 0.0, atol=1e-9 * scale)
    assert int(new_st.error) == 0


def test_unstable_run_stops_with_error_naming_step_particle_quantity():
    flat = jsph.load_scene("sphere", COARSE + [
        "impact.velocity=1000", "run.t_end=4e-8", "run.dt=2.5e-9", "run.force_dt=true",
        "adhesion.enabled=false", "contact.enabled=false", "numerics.visc_alpha=0", "numerics.visc_beta=0",
        "numerics.rereference=false", "run.chunk=4"])
    sim = jsph.build(flat)
    with pytest.raises(driver.SimulationError) as exc:
        driver.run(sim, progress=False)
    msg = str(exc.value)
    assert msg.startswith("step ") and "at particle" in msg
    assert "non-finite" in msg or "det F" in msg
    res = exc.value.result
    assert res is not None and res.summary["error"] == msg
    step = int(res.state.err_step)
    # frozen just after the failing step (err_step counts from 0, state.step after it)
    assert 0 <= step < sim.n_steps - 1 and int(res.state.step) == step + 1
    assert len(res.series["t"]) >= 1 and np.all(np.isfinite(res.series["kinetic"][:-1]))


def test_reference_update_with_an_isolated_particle_stops_and_names_it():
    """A particle that has left its body (no neighbour within 2h) makes the correction matrix of
    a reference update singular: the hook does not raise, the state carries ERR_REFERENCE with
    that particle (so a driver run or a sweep member stops there with a message), and the
    Simulation is unchanged."""
    from jsph.physics.model import ERR_DISTORTION, ERR_REFERENCE
    sim = jsph.build(jsph.load_scene("disc2d", ["discretization.spacing=5e-6",
                                                "adhesion.enabled=false", "contact.enabled=false"]))
    shapes = jax.eval_shape(sim.init, sim.params)
    state = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    F = jnp.broadcast_to(jnp.eye(2, dtype=state.x.dtype), state.terms["sph"]["F"].shape)
    lone = 7
    x = sim.model.X.at[lone].add(jnp.asarray([0.0, 1e-3], sim.model.X.dtype))   # 200 spacings up
    state = state.replace(x=x, error=jnp.asarray(ERR_DISTORTION, jnp.int32),
                          terms={**state.terms, "sph": {**state.terms["sph"], "F": F}})
    new_sim, new_state = sim.rereference(sim, sim.params, state)
    assert new_sim is sim
    assert int(new_state.error) == ERR_DISTORTION | ERR_REFERENCE
    assert int(new_state.err_index) == lone
    msg = driver.describe_error(new_sim, new_state)
    assert f"at particle {lone}" in msg and "separated from its body" in msg


def test_stop_when_separated_keeps_the_outcome():
    """run.stop_when_separated ends a bouncing impact once the particle has flown off. The claim
    it rests on is checked on the full run: after the stop time no contact impulse or link
    acts again and the impactor's momentum stays constant (a free body); the stopped run's
    rebound velocity and stuck fraction are then those of the full run. In float64: in float32
    the rounding of the velocity updates alone moves a free body's momentum by ~1e-6 relative over
    the run (measured 0.9e-6 and 1.1e-6 with two orderings of the same pair sums; 1.9e-15 in
    float64, as fast here), which is no test of "constant"."""
    sets = ("impact.velocity=100", "run.t_end=3.5e-7", "run.chunk=100",
            "numerics.precision=float64")
    full = coarse_run(*sets)
    stop = coarse_run(*sets, "run.stop_when_separated=true")
    s, f = stop.summary, full.summary
    assert f.get("separated_at") is None and s["error"] is None
    t_sep = s["separated_at"]
    assert t_sep is not None and s["simulated_time"] == t_sep < 0.8 * f["simulated_time"]
    t = np.asarray(full.series["t"])
    after = t >= t_sep * (1 - 1e-9)
    assert np.any(np.asarray(full.series["contacts"])[~after]), "the bodies touched before"
    assert not np.any(np.asarray(full.series["contacts"])[after])
    assert not np.any(np.asarray(full.series["links"])[after])
    vz = np.asarray(full.series["com_velocity"])[after, full.sim.model.impactor, 2]
    assert vz[0] > 0.0 and np.ptp(vz) < 1e-12 * abs(vz[0]), (vz.min(), vz.max())
    assert s["rebound_velocity"] == pytest.approx(f["rebound_velocity"], rel=1e-12)
    assert s["sticks"] == f["sticks"] and s["stuck_fraction"] == f["stuck_fraction"] == 0.0


def test_compiled_chunk_is_shared_across_params_and_keyed_on_the_model():
    """A second run of one scene at another velocity reuses the first run's compiled chunk and
    initial state (same Model structure and argument shapes) and gives what a fresh compile
    gives; a static option that changes the step (the hourglass form) compiles all three (chunk,
    initial state, first observation) anew. The shared initial state is the scene's own sim.init."""
    kinds = lambda: sorted(k[0] for k in driver._COMPILED)
    driver._COMPILED.clear()
    sets = ("run.t_end=2e-8", "run.chunk=50")
    coarse_run("impact.velocity=100", *sets)
    assert kinds() == ["advance", "init", "observe"]
    shared = coarse_run("impact.velocity=500", *sets)
    assert kinds() == ["advance", "init", "observe"]
    sim = jsph.build(jsph.load_scene("sphere", COARSE + ["impact.velocity=300", *sets]))
    for a, b in zip(jax.tree_util.tree_leaves(driver.compiled_init(sim, sim.params)),
                    jax.tree_util.tree_leaves(jax.jit(sim.init)(sim.params))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    driver._COMPILED.clear()
    fresh = coarse_run("impact.velocity=500", *sets)
    for k in ("rebound_velocity", "max_plastic_strain", "max_temperature"):
        assert shared.summary[k] == fresh.summary[k], k
    coarse_run("impact.velocity=500", *sets, 'numerics.hourglass_form="ganzenmuller"')
    assert kinds() == ["advance", "advance", "init", "init", "observe", "observe"]
