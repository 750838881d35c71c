"""Total-Lagrangian SPH core: patch test, rigid rotation, momentum conservation, agreement of the
pair-loop kernels with a direct (n, K) evaluation of the formulas."""
import math

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jsph.physics import elastic, sph
from jsph.core import geometry
from jsph.physics.model import build_model, gather
from jsph.physics.reference import reference_arrays
from jsph.step import initial_state, make_step, rollout


def _block(dim, lattice="hcp", dtype=jnp.float64, terms=("sph",), size=None):
    s = 1e-3
    size = size or ((10e-3, 9e-3, 8e-3)[:dim])
    ps = geometry.box(size, s, lattice)
    return ps, build_model(ps, 1.2 * s, terms, dtype=dtype)


def _interior(ps, depth):
    lo, hi = ps.x.min(axis=0), ps.x.max(axis=0)
    return np.all((ps.x > lo + depth) & (ps.x < hi - depth), axis=1)


CASES = [(3, "hcp"), (3, "sc"), (2, "hcp"), (2, "sc")]


@pytest.mark.parametrize("dim,lattice", CASES)
@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-6), (jnp.float32, 2e-4)])
def test_patch_affine_deformation(dim, lattice, dtype, tol):
    """x = A X + b gives F = A on every particle (the corrected gradient is exact for linear
    fields), to 1e-6 in float64; the internal force of the homogeneous stress vanishes on interior
    particles (support of their neighbours inside the body) and sums to zero over the body."""
    ps, model = _block(dim, lattice, dtype, size=(13e-3, 12.5e-3, 12e-3)[:dim])
    rng = np.random.default_rng(0)
    A = np.eye(dim) + 0.05 * rng.normal(size=(dim, dim))
    b = rng.normal(size=dim) * 1e-3
    x = jnp.asarray(ps.x @ A.T + b, dtype)
    F = np.asarray(sph.deformation_gradient(model, x))
    assert np.max(np.abs(F - A)) < tol
    P, _ = elastic.svk_stress(jnp.asarray(np.broadcast_to(A, F.shape), dtype), 26.9e9, 40.4e9)
    f = np.asarray(sph.internal_force(model, P))
    scale = float(np.max(np.abs(P))) * ps.volume[0] / ps.spacing        # force of |P| on one face
    inner = _interior(ps, 2 * 2 * model.h + 1e-9)                     # two supports deep
    assert inner.sum() > 0
    ftol = 1e-9 if dtype == jnp.float64 else 1e-4
    assert np.max(np.abs(f[inner])) < ftol * scale
    assert np.max(np.abs(f.sum(axis=0))) < ftol * scale * math.sqrt(ps.n)
    assert np.max(np.abs(f)) > 1e-2 * scale            # the surface does carry the traction


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_rotation_zero_stress_and_energy(dim):
    """A 90 degree rigid rotation (about a skew axis in 3D) plus a translation: F is the rotation,
    Green strain, stress, strain energy, internal and hourglass forces all vanish (float64)."""
    ps, model = _block(dim, terms=("sph", "hourglass"))
    if dim == 3:
        k = np.array([1.0, 2.0, 2.0]) / 3.0
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + Kx + Kx @ Kx                                   # Rodrigues, angle 90 deg
    else:
        R = np.array([[0.0, -1.0], [1.0, 0.0]])
    x = jnp.asarray(ps.x @ R.T + 3e-3)
    F = sph.deformation_gradient(model, x)
    np.testing.assert_allclose(F, np.broadcast_to(R, F.shape), atol=1e-9)
    lam, mu = elastic.lame(70e9, 0.3)
    P, psi = elastic.svk_stress(F, lam, mu)
    E = 70e9
    assert float(jnp.max(jnp.abs(P))) < 1e-8 * E
    assert float(jnp.sum(psi * model.volume)) < 1e-16 * E * float(model.volume.sum())
    f = sph.internal_force(model, P)
    fh = sph.hourglass_force(model, x, F, E, 0.1)
    fscale = E * ps.volume[0] / ps.spacing
    assert float(jnp.max(jnp.abs(f))) < 1e-8 * fscale
    assert float(jnp.max(jnp.abs(fh))) < 1e-8 * fscale
    fe = sph.hourglass_energy_force(model, x, F, E, 0.1)
    assert float(jnp.max(jnp.abs(fe))) < 1e-8 * fscale
    assert float(sph.hourglass_energy(model, x, E, 0.1)) < 1e-16 * E * float(model.volume.sum())
    # a 1 % stretch on top of the rotation is not rigid: the same checks see it
    P2, psi2 = elastic.svk_stress(F @ jnp.diag(jnp.asarray([1.01] + [1.0] * (dim - 1))), lam, mu)
    assert float(jnp.max(jnp.abs(P2))) > 1e-3 * E


@pytest.mark.parametrize("form", ["ganzenmuller", "energy"])
def test_momentum_conserved_1000_steps(form):
    """Isolated free body, random velocities (net linear and angular momentum non-zero), SPH +
    hourglass (either form) + viscosity, float64: linear and angular momentum constant to
    round-off over 1000 velocity-Verlet steps (all pair forces are equal, opposite and central,
    or derived from a frame-invariant energy)."""
    s = 1e-3
    ps = geometry.box((6e-3, 5e-3, 4e-3), s, "hcp")
    model = build_model(ps, 1.2 * s, ("sph", "hourglass", "viscosity"),
                        options={"hourglass_form": form}, dtype=jnp.float64)
    c = math.sqrt(70e9 / 2700.0)
    params = {k: jnp.asarray(v, jnp.float64) for k, v in {
        "material.E": 70e9, "material.nu": 0.3, "material.rho": 2700.0, "numerics.hourglass": 0.1,
        "numerics.visc_alpha": 0.5, "numerics.visc_beta": 1.0, "run.dt": 0.2 * s / c}.items()}
    rng = np.random.default_rng(0)
    v0 = jnp.asarray(rng.normal(size=ps.x.shape) * 2.0 + np.array([1.0, -2.0, 0.5]))
    st = initial_state(model, params, v0)
    m = params["material.rho"] * model.volume

    def mom(st):
        p = jnp.sum(m[:, None] * st.v, axis=0)
        L = jnp.sum(m[:, None] * jnp.cross(st.x, st.v), axis=0)
        return p, L
    step = make_step(model)
    end, (p_t, L_t) = jax.jit(lambda pr, st: rollout(step, pr, st, 1000,
                                                       observe=lambda pr, s: mom(s)))(params, st)
    p0, L0 = mom(st)
    pscale = float(jnp.sum(m * jnp.linalg.norm(st.v, axis=1)))
    Lscale = pscale * float(jnp.max(jnp.linalg.norm(st.x, axis=1)))
    assert float(jnp.max(jnp.abs(p_t - p0))) < 1e-12 * pscale
    assert float(jnp.max(jnp.abs(L_t - L0))) < 1e-12 * Lscale
    # the body did deform (the test is not trivially at rest)
    assert float(jnp.max(jnp.abs(end.terms["sph"]["F"] - jnp.eye(3)))) > 1e-7
    assert int(end.error) == 0


@pytest.mark.parametrize("dim", [2, 3])
def test_energy_hourglass_force_is_minus_the_energy_gradient(dim):
    """hourglass_form = 'energy': the force of the pair loops (the x_ij part and the hourglass
    stress pushed through the internal-force operator) equals minus jax.grad of the hourglass
    energy written directly over (K, n) arrays, on a non-affine configuration (float64)."""
    ps, model = _block(dim, terms=("sph", "hourglass"), size=(6e-3, 5e-3, 4e-3)[:dim])
    rng = np.random.default_rng(7)
    A = np.eye(dim) + 0.05 * rng.normal(size=(dim, dim))
    x = jnp.asarray(ps.x @ A.T + 0.03 * ps.spacing * rng.normal(size=ps.x.shape))
    E, alpha = 70e9, 0.3
    F = sph.deformation_gradient(model, x)
    f = sph.hourglass_energy_force(model, x, F, E, alpha)
    g = -jax.grad(lambda y: sph.hourglass_energy(model, y, E, alpha))(x)
    scale = float(jnp.max(jnp.abs(g)))
    assert scale > 1e-6 * E * ps.volume[0] / ps.spacing        # the perturbation is felt
    assert float(jnp.max(jnp.abs(f - g))) < 1e-10 * scale
    np.testing.assert_allclose(np.asarray(f.sum(axis=0)), 0.0, atol=1e-12 * scale * ps.n)


def _energy_form_block(seed, steps):
    """A free 5 x 4 x 4 mm HCP block, SPH + energy-form hourglass (alpha = 1, no viscosity),
    float64, random velocities: (model, v0, kinetic energy, [(params, steps)] at dt = 0.2 x the
    stability limit and at dt/2 with twice the steps, the same simulated time)."""
    s = 1e-3
    ps = geometry.box((5e-3, 4e-3, 4e-3), s, "hcp")
    model = build_model(ps, 1.2 * s, ("sph", "hourglass"), options={"hourglass_form": "energy"},
                        dtype=jnp.float64)
    c = math.sqrt(70e9 / 2700.0)
    v0 = jnp.asarray(np.random.default_rng(seed).normal(size=ps.x.shape))
    k0 = float(0.5 * jnp.sum(2700.0 * model.volume[:, None] * v0 ** 2))
    runs = [({k: jnp.asarray(v, jnp.float64) for k, v in {
        "material.E": 70e9, "material.nu": 0.3, "material.rho": 2700.0,
        "numerics.hourglass": 1.0, "run.dt": dt}.items()}, n)
        for dt, n in ((0.2 * s / c, steps), (0.1 * s / c, 2 * steps))]
    return model, v0, k0, runs


def test_energy_hourglass_conserves_energy():
    """A free elastic block with random velocities, SPH + energy-form hourglass (alpha = 1, no
    viscosity), float64, over the same simulated time at dt and dt/2 (dt = 0.2 x the stability
    limit): the deviation of kinetic + strain + hourglass energy from its start is below 2 % of
    the kinetic energy and falls by more than 3x when dt is halved (velocity Verlet's O(dt^2) for
    a conservative force; a force that creates energy leaves a drift that does not converge)."""
    model, v0, k0, runs = _energy_form_block(1, 1000)
    m = 2700.0 * model.volume

    def energies(pr, st):
        kin = 0.5 * jnp.sum(m[:, None] * st.v ** 2)
        return (kin, jnp.sum(st.terms["sph"]["strain_energy"]),
                sph.hourglass_energy(model, st.x, 70e9, 1.0))
    devs = []
    for params, n in runs:
        st = initial_state(model, params, v0)
        end, (kin, strain, hg) = jax.jit(lambda pr, st: rollout(
            make_step(model), pr, st, n, observe=energies))(params, st)
        assert float(jnp.max(hg)) > 1e-2 * k0               # the hourglass term does store energy
        assert int(end.error) == 0
        e0 = float(hg[0] + strain[0] + kin[0])
        devs.append(float(jnp.max(jnp.abs(kin + strain + hg - e0))) / k0)
    assert devs[0] < 0.02 and devs[1] < devs[0] / 3.0, devs


def test_booked_work_converges_as_dt_squared():
    """The work the step books for a force term (state.work, jsph.step's bookkeeping) against the
    closed-form energy change of that force: the energy-form hourglass force is minus the
    gradient of E_hg (checked above), so its exact work from rest is -E_hg(x). Free elastic
    block, random velocities, alpha = 1, float64, the same simulated time at dt and dt/2: the
    gap |W + E_hg| at the end is below 2 % of the kinetic energy (the bound of the energy test
    above) and falls by more than 3x when dt is halved: second order. (The rule jsph used
    before, dt/2 f^{n+1}.(v^{n+1/2} + v^{n+1}), is first order: 165 % and 82 % here.)"""
    model, v0, k0, runs = _energy_form_block(2, 600)
    gaps = []
    for params, n in runs:
        st = initial_state(model, params, v0)
        end, hg = jax.jit(lambda pr, st: rollout(
            make_step(model), pr, st, n,
            observe=lambda pr, s: sph.hourglass_energy(model, s.x, 70e9, 1.0)))(params, st)
        assert float(jnp.max(hg)) > 1e-2 * k0 and int(end.error) == 0
        gaps.append(abs(float(end.work["hourglass"]) + float(hg[-1])) / k0)
    assert gaps[0] < 0.02 and gaps[1] < gaps[0] / 3.0, gaps


def _dense_reference(model):
    """(gw, gw_sum, w_ref, dwdr_ref): the per-neighbour (n, K) reference data of
    `reference_arrays` on the model's neighbour list (host numpy, float64)."""
    nl, gw, _, gw_sum, w_ref, dwdr_ref = reference_arrays(
        np.asarray(model.X), np.asarray(model.volume), np.asarray(model.body), model.h,
        model.capacity)
    assert np.array_equal(nl.idx, np.asarray(model.nbr))
    return tuple(map(jnp.asarray, (gw, gw_sum, w_ref, dwdr_ref)))


def _reference_forces(model, dense, x, v, P, F, E, alpha, mass, rho, c0, a, b):
    """The formulas of jsph.physics.sph written directly over (n, K) arrays with the per-neighbour
    reference data `dense` (`_dense_reference`) and model.L: the pair loops, which read the
    slot-major `model.pairs`, must give the same numbers."""
    gw, gw_sum, w_ref, dwdr_ref = dense
    dx = gather(x, model.nbr) - x[:, None, :]
    Fr = jnp.einsum("ika,ikb->iab", dx, gw) @ jnp.swapaxes(model.L, 1, 2)
    A = P @ model.L
    fs = model.volume[:, None] * (jnp.einsum("iab,ib->ia", A, gw_sum)
                                  + jnp.einsum("ikab,ikb->ia", gather(A, model.nbr), gw))
    Xij = gather(model.X, model.nbr) - model.X[:, None, :]
    pred = jnp.einsum("ikab,ikb->ika", F[:, None] + gather(F, model.nbr), Xij)
    r = jnp.linalg.norm(dx, axis=-1, keepdims=True)
    e = jnp.where(model.nbr_mask[..., None], dx / jnp.where(r > 0, r, 1.0), 0.0)
    delta = jnp.sum((pred - 2 * dx) * e, axis=-1)
    R2 = jnp.where(model.nbr_mask, jnp.sum(Xij**2, -1), 1.0)
    cc = 0.5 * alpha * E * model.volume[:, None] * gather(model.volume, model.nbr) * w_ref / R2
    fh = -jnp.sum((jnp.where(model.nbr_mask, cc, 0.0) * delta)[..., None] * e, axis=1)
    xij, vij = -dx, v[:, None, :] - gather(v, model.nbr)
    vr = jnp.sum(vij * xij, -1)
    mu = model.h * vr / (r[..., 0] ** 2 + 0.01 * model.h**2)
    pi = jnp.where((vr < 0) & model.nbr_mask, (-a * c0 * mu + b * mu * mu) / rho, 0.0)
    fv = -jnp.sum((mass[:, None] * gather(mass, model.nbr) * pi * dwdr_ref)[..., None] * (-e),
                  axis=1)
    return Fr, fs, fh, fv


@pytest.mark.parametrize("dim", [2, 3])
def test_pair_loops_match_direct_formulas(dim):
    """The slot-loop kernels (model.pairs layout) equal a direct (n, K) evaluation of the same
    formulas in float64 on a randomly deformed, moving body."""
    ps, model = _block(dim, terms=("sph", "hourglass", "viscosity"), size=(6e-3, 5e-3, 4e-3)[:dim])
    rng = np.random.default_rng(2)
    x = jnp.asarray(ps.x + 3e-5 * rng.normal(size=ps.x.shape))
    v = jnp.asarray(rng.normal(size=ps.x.shape))
    mass = 2700.0 * model.volume

    dense = _dense_reference(model)

    @jax.jit
    def both(model, dense, x, v):
        F = sph.deformation_gradient(model, x)
        P, _ = elastic.svk_stress(F, 40e9, 27e9)
        got = (F, sph.internal_force(model, P), sph.hourglass_force(model, x, F, 70e9, 0.1),
               sph.viscosity_force(model, x, v, mass, 2700.0, 5900.0, 0.5, 1.0))
        return got, _reference_forces(model, dense, x, v, P, F, 70e9, 0.1, mass, 2700.0, 5900.0,
                                      0.5, 1.0)
    got, ref = both(model, dense, x, v)
    for g, r in zip(got, ref):
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=0,
                                   atol=1e-10 * float(jnp.max(jnp.abs(r))))


def test_slot_loop_unroll_changes_no_bit(monkeypatch):
    """The pure-JAX pair sums and their forward-mode derivative give the same bits whatever the
    slot-loop unrolling ($JSPH_SLOT_UNROLL: 1, the test suite's; 4, the default; 5, which does not
    divide K): unrolling changes the compiled code, not the order of the additions. A value out of
    range is refused with the variable's name and the allowed range."""
    ps, model = _block(3, terms=("sph", "hourglass", "viscosity"), size=(6e-3, 5e-3, 4e-3))
    K = model.capacity
    rng = np.random.default_rng(5)
    x = jnp.asarray(ps.x + 3e-5 * rng.normal(size=ps.x.shape))
    v = jnp.asarray(rng.normal(size=ps.x.shape))
    dx = jnp.asarray(1e-5 * rng.normal(size=ps.x.shape))
    mass = 2700.0 * model.volume

    def sums(x):
        F = sph.deformation_gradient(model, x)
        P, _ = elastic.svk_stress(F, 40e9, 27e9)
        return (F, sph.internal_force(model, P), sph.hourglass_force(model, x, F, 70e9, 0.1),
                sph.hourglass_energy_split(model, x, F, 70e9, 1.0),
                sph.viscosity_force(model, x, v, mass, 2700.0, 5900.0, 0.5, 1.0))
    unrolls = (1, 4, 5)
    assert any(K % u for u in unrolls), K
    out = {}
    for u in unrolls:
        monkeypatch.setenv(sph.UNROLL_ENV, str(u))
        assert sph.slot_unroll() == u
        jax.clear_caches()                       # read when tracing: trace anew
        out[u] = jax.device_get(jax.jit(lambda x, dx: jax.jvp(sums, (x,), (dx,)))(x, dx))
    for u in unrolls[1:]:
        for a, b in zip(jax.tree.leaves(out[unrolls[0]]), jax.tree.leaves(out[u])):
            assert np.array_equal(a, b), u
    for bad in ("0", "17", "four"):
        monkeypatch.setenv(sph.UNROLL_ENV, bad)
        with pytest.raises(ValueError, match=r"JSPH_SLOT_UNROLL.*from 1 to 16"):
            sph.slot_unroll()


def test_stress_power_identity_of_the_force_operator():
    """sum_i u_i . f_i(Q) = -sum_i V_i Q_i : G_i(u) for any stress field Q and velocity field u
    (f = sph.internal_force, G = sph.deformation_gradient applied to u), float64 on a block with
    partial neighbourhoods at its faces: the identity the step uses to book the work
    of the energy-form hourglass stress without forming its force (step._hourglass_energy_parts)."""
    ps, model = _block(3, terms=("sph", "hourglass"), size=(6e-3, 5e-3, 4e-3))
    rng = np.random.default_rng(11)
    Q = jnp.asarray(rng.normal(size=(ps.n, 3, 3)))
    u = jnp.asarray(rng.normal(size=ps.x.shape))
    lhs = float(jnp.sum(u * sph.internal_force(model, Q)))
    rhs = -float(jnp.sum(model.volume[:, None, None] * Q * sph.deformation_gradient(model, u)))
    scale = float(jnp.sum(jnp.abs(u * sph.internal_force(model, Q))))
    assert abs(lhs - rhs) < 1e-12 * scale, (lhs, rhs)


def test_energy_hourglass_step_applies_the_whole_force():
    """The step applies the energy-form hourglass stress through the internal-force pass
    (f(P + Q)) and its pair part as the hourglass term: after 50 steps of a free block the
    acceleration equals (f(P) + sph.hourglass_energy_force) / m evaluated directly at the
    state's positions, float64."""
    model, v0, k0, runs = _energy_form_block(3, 50)
    params, n = runs[0]
    end = jax.jit(lambda pr, st: rollout(make_step(model), pr, st, n)[0])(
        params, initial_state(model, params, v0))
    F = sph.deformation_gradient(model, end.x)
    lam, mu = elastic.lame(70e9, 0.3)
    P, _ = elastic.svk_stress(F, lam, mu)
    f = sph.internal_force(model, P) + sph.hourglass_energy_force(model, end.x, F, 70e9, 1.0)
    a = f / (2700.0 * model.volume)[:, None]
    hg = sph.hourglass_energy_force(model, end.x, F, 70e9, 1.0)
    assert float(jnp.max(jnp.abs(hg))) > 1e-3 * float(jnp.max(jnp.abs(f)))   # the term is felt
    np.testing.assert_allclose(np.asarray(end.a), np.asarray(a), rtol=0,
                               atol=1e-9 * float(jnp.max(jnp.abs(a))))
