"""The assembled step: only active terms are traced, one compiled step serves a velocity sweep,
the time-step guard, and the measured stability limit of the scheme."""
import math

import numpy as np
import pytest

import jax
import jax.extend  # noqa: F401  (subjaxprs)
import jax.numpy as jnp

import jsph
from jsph.core import geometry
from jsph.physics.model import build_model
from jsph.scenes.scene import SceneError, validate
from jsph.step import evaluate_forces, force_terms, initial_state, make_step, masses, rollout

E, NU, RHO = 70e9, 0.3, 2700.0
C_L = math.sqrt(E * (1 - NU) / ((1 + NU) * (1 - 2 * NU)) / RHO)

IMPACT_OFF = ["material.plastic=false", "contact.enabled=false", "adhesion.enabled=false",
              "boundary.absorbing=false", "discretization.spacing=5e-6",
              'numerics.precision="float64"']


def _impact(extra=()):
    return jsph.build(jsph.load_scene("sphere", IMPACT_OFF + list(extra)))


def _hlo(sim):
    step = make_step(sim.model)
    st = sim.init(sim.params)
    return jax.jit(step).lower(sim.params, st).as_text(debug_info=True), \
        jax.make_jaxpr(step)(sim.params, st)


def _count(jaxpr, name):
    """Occurrences of primitive `name` in a jaxpr and all its sub-jaxprs."""
    n = sum(eqn.primitive.name == name for eqn in jaxpr.eqns)
    return n + sum(_count(sub, name) for sub in jax.extend.core.subjaxprs(jaxpr))


@pytest.mark.parametrize("kernels", ["jax", "native"])
def test_off_terms_absent_from_trace(kernels):
    """Elastic single-body physics with hourglass and viscosity off: the lowered step names only
    the sph stage (named scopes), and it has exactly the two pair loops of F and the internal force
    (slot loops of the pure-JAX kernels, or calls of the native ones); each term switched on adds
    its scope and one pair loop, except that the native build computes the viscosity in the
    deformation gradient's call (sph.deformation_gradient_and_viscosity). Contact, adhesion,
    absorbing and plasticity never appear when off."""
    k = [f"numerics.kernels={kernels}"]
    bare, jp0 = _hlo(_impact(k + ["numerics.hourglass=0.0", "numerics.visc_alpha=0.0",
                                  "numerics.visc_beta=0.0"]))
    full, jp1 = _hlo(_impact(k))
    for word in ("hourglass", "viscosity", "contact", "adhesion", "absorbing", "plastic"):
        assert word not in bare, word
    assert "sph" in bare
    for word in ("hourglass", "viscosity"):
        assert word in full, word
    for word in ("contact", "adhesion", "absorbing", "plastic"):
        assert word not in full, word
    if kernels == "jax":
        loops = lambda jp: _count(jp.jaxpr, "scan") + _count(jp.jaxpr, "while")
    else:   # no JAX loops left at all: each pair sum is one native call
        assert _count(jp1.jaxpr, "scan") + _count(jp1.jaxpr, "while") == 0
        loops = lambda jp: _count(jp.jaxpr, "ffi_call")
    assert loops(jp0) == 2
    assert loops(jp1) == (4 if kernels == "jax" else 3)
    if kernels == "native":     # the fused call where viscosity is on, the plain one where off
        assert "jsph_grad_viscosity_" in full and "jsph_viscosity_" not in full
        assert "jsph_grad_f" in bare and "jsph_grad_viscosity_" not in bare


def test_velocity_sweep_reuses_one_compiled_step():
    """A vmapped sweep over impact.velocity traces the step once; running the compiled sweep again
    with other velocities, or a single jitted run with a new velocity, does not retrace, and every
    member equals its own one-at-a-time run."""
    sim = _impact(["numerics.hourglass=0.0", "numerics.visc_alpha=0.0", "numerics.visc_beta=0.0"])
    traces = []
    step0 = make_step(sim.model)

    def step(p, s):
        traces.append(1)
        return step0(p, s)

    def one(v):
        p = {**sim.params, "impact.velocity": v}
        end, _ = rollout(step, p, sim.init(p), 5)
        return end.v
    sweep = jax.jit(jax.vmap(one))
    a = sweep(jnp.asarray([10.0, 20.0, 40.0]))
    n_traces = len(traces)
    assert n_traces == 1
    b = sweep(jnp.asarray([15.0, 25.0, 35.0]))
    assert len(traces) == n_traces
    single = jax.jit(one)
    r1 = single(jnp.asarray(15.0))
    t_single = len(traces)
    r2 = single(jnp.asarray(35.0))
    assert len(traces) == t_single                       # a new velocity is a new value, not a trace
    np.testing.assert_allclose(b[0], r1, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b[2], r2, rtol=1e-12, atol=1e-12)
    assert not np.allclose(a[0], a[2])


def test_dt_above_limit_refused_unless_forced():
    """run.dt above the stability limit is refused with a message that gives the limit; with
    run.force_dt = true it is accepted as given; run.dt = 0 picks run.cfl x the limit."""
    sim = _impact()
    limit = sim.info["dt_limit"]
    v = sim.scene["impact.velocity"]
    assert limit == pytest.approx(5e-6 / (C_L + v), rel=1e-9)        # h = 1.2 s: spacing / (c_L + v)
    assert float(sim.params["run.dt"]) == pytest.approx(sim.scene["run.cfl"] * limit, rel=1e-6)
    with pytest.raises(SceneError, match=f"{limit:.4g}"):
        _impact([f"run.dt={2 * limit!r}"])
    forced = _impact([f"run.dt={2 * limit!r}", "run.force_dt=true"])
    assert float(forced.params["run.dt"]) == pytest.approx(2 * limit, rel=1e-12)
    below = _impact([f"run.dt={0.9 * limit!r}"])
    assert float(below.params["run.dt"]) == pytest.approx(0.9 * limit, rel=1e-12)


def _block(h_factor, lattice="hcp"):
    s = 1e-3
    ps = geometry.box((10e-3, 9e-3, 8e-3), s, lattice)
    model = build_model(ps, h_factor * s, ("sph",), dtype=jnp.float64)
    params = {k: jnp.asarray(v, jnp.float64) for k, v in
              {"material.E": E, "material.nu": NU, "material.rho": RHO, "run.dt": 1.0}.items()}
    return ps, model, params


def _omega_max(model, params, iters=150):
    """Largest natural frequency of the SPH body linearised about its reference state, by power
    iteration on M^-1 K (K v = -d f(X + eps v)/d eps, by forward-mode AD)."""
    st = initial_state(model, params, jnp.zeros_like(model.X))
    m = masses(model, params)[:, None]
    (name, _), = force_terms(model)

    def force(u):
        return evaluate_forces(model, params, st.replace(x=model.X + u), u, m[:, 0])[0][name]
    op = jax.jit(lambda v: -jax.jvp(force, (jnp.zeros_like(v),), (v,))[1] / m)
    v = jnp.asarray(np.random.default_rng(0).normal(size=model.X.shape))
    for _ in range(iters):
        w = op(v)
        lam = float(jnp.vdot(v, w) / jnp.vdot(v, v))
        v = w / jnp.linalg.norm(w)
    return math.sqrt(lam)


@pytest.mark.parametrize("h_factor", [0.9, 1.2])
def test_stability_limit_measured(h_factor):
    """The central-difference limit is 2/omega_max of the linearised operator: a free block at 0.95
    of it stays bounded for 400 steps, at 1.05 of it blows up; the builder's limit
    min(spacing, 0.85 h)/c_L lies below it (and spacing/c_L alone would not for h = 0.9 s)."""
    ps, model, params = _block(h_factor)
    dt_crit = 2.0 / _omega_max(model, params)
    flat = validate({"discretization.h_factor": h_factor})
    from jsph.scenes.build import choose_dt
    _, limit = choose_dt(flat, 1e-3, C_L)
    assert limit < dt_crit
    if h_factor < 1.0:
        assert 1e-3 / C_L > dt_crit
    v0 = jnp.asarray(np.random.default_rng(1).normal(size=ps.x.shape) * 1e-3)
    step = make_step(model)
    ke = []
    for k in (0.95, 1.05):
        p = {**params, "run.dt": jnp.asarray(k * dt_crit)}
        st = initial_state(model, p, v0)
        end, _ = jax.jit(lambda p, st: rollout(step, p, st, 400))(p, st)
        ke.append(float(jnp.sum(masses(model, p)[:, None] * end.v**2)))
    ke0 = float(jnp.sum(masses(model, params)[:, None] * v0**2))
    assert ke[0] < 2 * ke0
    assert not (ke[1] < 1e6 * ke0)          # grew by > 1e6 (or overflowed to inf/nan)
