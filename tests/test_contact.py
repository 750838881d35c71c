"""Contact machinery: candidate list vs brute force, momentum of the impulses, symmetry of the
contact of two identical free bodies, loud overflow, and re-contact of a broken pair."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsph
from jsph.physics import contact
from jsph.physics.contact import solve
from jsph.runs import driver
from jsph.diagnostics import make_observe
from jsph.step import make_step, masses, rollout

# Two identical simple-cubic cylinders, free (no built-in base), head-on: mirror images of each
# other about the mid-plane, so every quantity of one body must equal that of the other.
FREE = [("discretization.spacing", 5e-6), ("discretization.lattice", "sc"),
        ("numerics.precision", "float64"), ("geometry.gap", 0.01),
        ("geometry.target", "cylinder"), ("geometry.target_radius", 12.5e-6),
        ("geometry.target_height", 16.67e-6), ("geometry.target_inset", 0.1),
        ("boundary.base", "free"), ("adhesion.enabled", False), ("run.t_end", 1.6e-8)]


def brute_pairs(xs, body, rc):
    d = np.linalg.norm(xs[:, None] - xs[None], axis=-1)
    i, j = np.nonzero((d < rc) & (body[:, None] != body[None]))
    return {(a, b) for a, b in zip(i.tolist(), j.tolist()) if a < b}


def test_candidates_match_brute_force():
    flat = jsph.load_scene("cylinder", [("discretization.spacing", 5e-6),
                                        ("numerics.precision", "float64")])
    model = jsph.build(flat).model
    surf = np.asarray(model.extra["contact_surf"])
    body = np.asarray(model.extra["contact_body"])
    rc = model.option("contact.cutoff")
    rng = np.random.default_rng(0)
    xs = np.asarray(model.X)[surf].copy()
    xs[body == 0, 2] -= 0.8 * model.spacing          # press the impactor into the target's range
    xs += rng.normal(scale=0.1 * model.spacing, size=xs.shape)
    cand, need_rows, need_cells = jax.jit(lambda x: contact.build_candidates(model, x))(xs)
    cand = np.asarray(cand)
    ns = len(surf)
    # the table has only the rows that can hold a pair (contact.pair_rows); the brute-force set
    # has every pair, so a pair stored outside those rows would be missed and fail the test
    assert cand.shape[0] == contact.pair_rows(body) < ns
    got = {(r, int(c)) for r in range(cand.shape[0]) for c in cand[r] if c < ns}
    ref = brute_pairs(xs, body, rc)
    assert len(ref) > 50
    assert int(need_rows) <= model.option("contact.capacity")
    assert got == ref


@pytest.fixture(scope="module")
def free_run():
    sim = jsph.build(jsph.load_scene("cylinder", FREE))
    step = jax.jit(make_step(sim.model))
    observe = jax.jit(make_observe(sim.model))
    state = sim.init(sim.params)
    states, hit, obs = [], None, []
    for n in range(sim.n_steps):
        state = step(sim.params, state)
        obs.append(jax.device_get(observe(sim.params, state)))
        if hit is None and int(state.terms["contact"]["n_contacts"]) > 0:
            hit = n
        if hit is not None and n == hit + 5:
            states.append(state)
    obs = jax.tree_util.tree_map(lambda *a: np.stack(a), *obs)
    return sim, state, states, obs


def test_contact_impulses_conserve_momentum(free_run):
    """Impulses are equal and opposite: the stage changes no momentum beyond round-off."""
    sim, _, states, _ = free_run
    s = states[0]
    m = masses(sim.model, sim.params)
    v_half = s.v + 0.5 * sim.params["run.dt"] * s.a
    v_new, s2 = jax.jit(lambda p, st, vh: contact.contact_stage(sim.model, p, st, vh, m))(
        sim.params, s, v_half)
    assert int(s2.terms["contact"]["n_contacts"]) > 0
    dp = np.asarray(jnp.sum(m[:, None] * (v_new - v_half), axis=0))
    scale = float(jnp.sum(m * jnp.linalg.norm(v_new - v_half, axis=1)))
    assert scale > 0
    assert np.max(np.abs(dp)) < 1e-13 * scale


def test_identical_free_bodies_symmetric(free_run):
    sim, state, _, obs = free_run
    mom = obs["momentum"]                            # (t, body, d)
    mb = np.asarray(jax.ops.segment_sum(masses(sim.model, sim.params), sim.model.body,
                                        num_segments=2))
    assert mb[0] == pytest.approx(mb[1], rel=1e-12)
    p0 = mom[0].sum(0)
    # total momentum conserved; the two bodies' momenta mirror each other in the centre-of-mass frame
    assert np.max(np.abs(mom.sum(1) - p0)) < 1e-10 * np.abs(p0).max()
    vc = p0 / mb.sum()
    rel = mom - mb[None, :, None] * vc
    assert np.max(np.abs(rel[:, 0] + rel[:, 1])) < 1e-9 * np.abs(p0).max()
    ie = obs["internal"]
    assert ie.max() > 0
    assert np.max(np.abs(ie[:, 0] - ie[:, 1])) < 1e-6 * ie.max()
    # they bounced apart, and the contact never let them interpenetrate
    assert obs["com_velocity"][-1, 0, -1] > obs["com_velocity"][-1, 1, -1]
    assert obs["min_gap"].min() > -0.01 * sim.model.spacing


def test_forced_candidate_overflow_is_reported():
    sim = jsph.build(jsph.load_scene("cylinder", FREE + [("contact.capacity", 1)]))
    with pytest.raises(driver.SimulationError) as e:
        driver.run(sim, progress=False)
    msg = str(e.value)
    assert "contact candidate list overflow" in msg
    assert "contact.capacity >=" in msg
    need = int(e.value.result.state.terms["contact"]["need_rows"])
    assert need > 1 and f"needs {need} slots" in msg


def test_broken_pair_does_not_relink():
    """Griffith two-mass: the link breaks at once; M is then thrown back onto m. The pair touches
    again without linking (re-contact rule), the contact is perfectly inelastic (common velocity
    from momentum) and the consumed energy stays G_C."""
    sim = jsph.build(jsph.load_scene("two-mass", [("run.t_end", 1.0)]))
    step, observe = make_step(sim.model), make_observe(sim.model)
    advance = jax.jit(lambda p, s: rollout(step, p, s, 20, observe=observe))
    s, _ = advance(sim.params, sim.init(sim.params))
    sub = s.terms["contact"]
    assert not bool(sub["link_active"].any()) and bool(sub["link_broken"].any())
    W0 = float(sub["link_W"].sum())
    assert W0 == pytest.approx(0.2, rel=1e-12)
    v = np.asarray(s.v).copy()
    v[0, 2] = -1.0                                   # M back toward m (m moves at about -0.21)
    s = s.replace(v=jnp.asarray(v))
    M, m = 1.0, 2.0
    v_common = (M * v[0, 2] + m * v[1, 2]) / (M + m)
    obs = []
    for _ in range(30):                              # 600 steps: M reaches m after about 0.4
        s, o = advance(sim.params, s)
        obs.append(jax.device_get(o))
    obs = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *obs)
    assert obs["links"].max() == 0
    assert obs["contacts"].max() > 0                 # they did touch again
    R = 1.0 / math.sqrt(math.pi)
    gap = float(s.x[0, 2] - s.x[1, 2]) - 2 * R
    assert gap == pytest.approx(0.0, abs=1e-9)       # touching, not linked, not interpenetrating
    assert obs["min_gap"].min() > -1e-12
    assert float(s.v[0, 2]) == pytest.approx(v_common, rel=1e-12)
    assert float(s.v[1, 2]) == pytest.approx(v_common, rel=1e-12)
    assert float(s.terms["contact"]["link_W"].sum()) == pytest.approx(W0, rel=1e-12)


def _solve_problem(s, rng_seed=0):
    """A small projected-Jacobi problem, moved along a direction by s: six particles, eight
    constraints sharing them, with pushing, pulling, capped (Dugdale), free and empty slots;
    velocities, normals, bounds, caps and inverse masses all move with s."""
    rng = np.random.default_rng(rng_seed)
    ns, d = 6, 3
    pairs = [(0, 1), (1, 2), (2, 3), (0, 3), (3, 4), (4, 5), (1, 5), (2, 4)]
    a = np.array([p[0] for p in pairs] + [ns, ns], np.int32)
    b = np.array([p[1] for p in pairs] + [ns, ns], np.int32)
    ok = np.array([1] * len(pairs) + [0, 0], np.int32)
    ka = len(a)
    nrm = rng.standard_normal((ka, d))
    ims = 1.0 / (1 + rng.random(ns))
    vs = rng.standard_normal((ns, d))
    linked = np.array([0, 1, 0, 1, 1, 0, 1, 0, 0, 0], bool)
    ulo = 0.5 * rng.standard_normal(ka)
    cap = np.where(linked, [0, 0.3, 0, 5, 0.05, 0, 2, 0, 0, 0], 0.0)
    w, wt = contact.mass_split(a, b, ok, ims)
    dv, dulo = rng.standard_normal((ns, d)), 0.3 * rng.standard_normal(ka)
    dcap, dn, dims = np.where(linked, rng.random(ka), 0.0), 0.1 * rng.standard_normal((ka, d)), \
        0.1 * rng.standard_normal(ns)
    okc = ok[:, None] > 0
    nr = jnp.where(okc, nrm + s * dn, 0.0)
    nr = nr / jnp.sqrt(jnp.where(okc, jnp.sum(nr * nr, axis=1, keepdims=True), 1.0))
    lo = ulo + s * dulo
    hi = jnp.where(linked, jnp.maximum(lo, 0.0), jnp.inf)
    return (vs + s * dv, a, b, nr, lo, hi, jnp.where(linked, cap + s * dcap, 0.0), w, wt, ok,
            ims + s * dims, np.max(np.abs(vs)), np.zeros(ka))


def _check_implicit(implicit, unrolled_tol):
    """implicit(s) -> (vs, P) of the solve of `_solve_problem(s)`: its JVP at s = 0 equals
    central differences of the converged solve (400 unrolled sweeps) to 1e-8 and the AD through
    those sweeps to `unrolled_tol`, and so does its reverse-mode gradient of a scalar loss."""
    def unrolled(s):
        return solve._jacobi(*_solve_problem(s), tol=1e-15, iters=400, fixed=True)[:2]
    h = 1e-6
    fd = [(p - m) / (2 * h) for p, m in zip(unrolled(h), unrolled(-h))]
    ji = jax.jit(lambda s: jax.jvp(implicit, (s,), (1.0,))[1])(0.0)
    ju = jax.jit(lambda s: jax.jvp(unrolled, (s,), (1.0,))[1])(0.0)
    for i in range(2):
        scale = float(jnp.max(jnp.abs(fd[i])))
        assert scale > 0
        assert float(jnp.max(jnp.abs(ji[i] - fd[i]))) < 1e-8 * scale
        assert float(jnp.max(jnp.abs(ji[i] - ju[i]))) < unrolled_tol * scale
    loss = lambda f: (lambda s: jnp.sum(f(s)[0] ** 2) + jnp.sum(jnp.sin(f(s)[1])))
    gi = jax.jit(jax.grad(loss(implicit)))(0.0)
    gu = jax.jit(jax.grad(loss(unrolled)))(0.0)
    assert float(gi) == pytest.approx(float(gu), rel=unrolled_tol)


@pytest.mark.parametrize("fixed,accel", [(False, False), (True, False), (False, True)])
def test_implicit_solve_derivative_equals_unrolled_and_finite_differences(fixed, accel):
    """The contact solve's implicit derivative (contact.solve._jacobi_tangent: the linear system of
    the active set, solved by the same Jacobi sweeps) against (1) central finite differences of the
    converged solve and (2) forward- and reverse-mode AD through its 400 unrolled sweeps, on a
    problem with every kind of constraint; with the early exit (a while_loop) and with the
    fixed trip count; for the plain and the accelerated sweeps (contact.solver). float64."""
    P = solve._jacobi(*_solve_problem(0.0), tol=1e-15, iters=400, fixed=True)[1]
    P = np.asarray(P)
    assert (P > 0).sum() >= 2 and (P < 0).sum() >= 3 and (P == 0).sum() >= 3   # all kinds
    assert np.isclose(P, -0.3).any() and np.isclose(P, -0.05).any()            # capped links

    def implicit(s):
        return solve._jacobi_implicit(*_solve_problem(s), tol=1e-15, iters=400, fixed=fixed,
                                      accel=accel)[:2]

    _check_implicit(implicit, unrolled_tol=1e-12)


@pytest.mark.parametrize("accel", [False, True])
def test_native_implicit_solve_derivative_equals_unrolled_and_finite_differences(accel):
    """The native model's rule: the implicit derivative's linear system solved by the native
    solve jsph_jacobi (`_jacobi_tangent(native_sweeps=True)`, equality bounds on the active set)
    equals central finite differences to 1e-8 and the AD of the 400 unrolled sweeps to 1e-10,
    forward and reverse (the solve's transpose), plain and accelerated. float64."""
    from jsph import native
    if not native.available():
        pytest.skip(native.why_unavailable())
    tol, iters = 1e-15, 400
    shapes = lambda vs, *rest: (jax.ShapeDtypeStruct(vs.shape, vs.dtype),
                                jax.ShapeDtypeStruct((len(rest[0]),), vs.dtype),
                                jax.ShapeDtypeStruct((), vs.dtype),
                                jax.ShapeDtypeStruct((), jnp.int32))
    pure = lambda *a: solve._jacobi(*a, tol=tol, iters=iters, fixed=False, accel=accel)
    f = native.wrap("jacobi", pure, shapes, tol=tol, iters=iters, accel=accel,
                    jvp=lambda p, t, out: solve._jacobi_tangent(
                        p, t, out, iters=iters, tol=tol, accel=accel, native_sweeps=True))

    def implicit(s):
        args = _solve_problem(s)
        return f(*[jnp.asarray(q) for q in args[:9]], jnp.asarray(args[9], jnp.int32),
                 *[jnp.asarray(q) for q in args[10:]])[:2]

    assert "while" not in str(jax.make_jaxpr(lambda s: jax.jvp(implicit, (s,), (1.0,)))(0.0))
    _check_implicit(implicit, unrolled_tol=1e-10)
