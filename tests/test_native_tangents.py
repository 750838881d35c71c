"""The native ops' derivatives (jsph.native, option numerics.kernels): their tangents equal
the pure-JAX JVPs of jsph.physics.sph, which define them, op by op on an irregular reference
(float64 to 1e-10, and float32 to rounding where the packed loops run), in the run's inputs and
in the reference data of a traced reference update, for several directions and sweep members in
one call, in reverse mode, and for a whole impact (tests/test_native.py checks the values)."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jsph
from jsph.core import geometry
from jsph import native
from jsph.physics import sph
from jsph.runs.driver import simulate
from jsph.physics.model import build_model, with_option
from test_native import _fields, _models, pytestmark  # noqa: F401 (pytestmark: no compiler, no test)

DISC = ["discretization.spacing=5e-6", "run.t_end=6e-8", "numerics.precision=float64",
        "material.plastic=false", "boundary.absorbing=false", "impact.velocity=60",
        "adhesion.G_c=40.0", "adhesion.sigma_c=300e6", "adhesion.relaxation=1.0",
        "contact.fixed_iterations=true"]


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_outcome_derivative_native_equals_jax(mode):
    """d(stuck fraction)/dG_c through contact, adhesion and the SPH terms of the 2D disc: the
    native kernels (pair loops and contact sweeps) give the pure-JAX value and derivative, in
    forward and in reverse mode (test_gradients checks both against finite differences)."""
    from jsph.runs import gradients
    res = {}
    for k in ("jax", "native"):
        sim = jsph.build(jsph.load_scene("disc2d", DISC + [f"numerics.kernels={k}"]))
        res[k] = gradients.value_and_derivative(sim, "soft_stuck_fraction", "adhesion.G_c", mode)
    (va, da), (vb, db) = res["jax"], res["native"]
    assert abs(float(da)) > 0
    assert abs(float(vb) - float(va)) <= 1e-10 * max(abs(float(va)), 1e-12)
    assert abs(float(db) - float(da)) <= 1e-8 * abs(float(da))


def _irregular_models(dim, dtype=jnp.float64, box=(6e-3, 5e-3, 4e-3)):
    """Models (float64 unless `dtype` says) on a perturbed lattice (reference positions moved by
    up to 15 % of the spacing, volumes +-30 %): every particle has its own L and pair weights."""
    import dataclasses
    rng = np.random.default_rng(11 + dim)
    ps = geometry.box(box[:dim], 1e-3, "hcp")
    ps = dataclasses.replace(ps, x=ps.x + 1.5e-4 * rng.uniform(-1, 1, ps.x.shape),
                             volume=ps.volume * rng.uniform(0.7, 1.3, ps.n))
    a = build_model(ps, 1.2e-3, ("sph", "hourglass", "viscosity"), options={"kernels": "jax"},
                    dtype=dtype)
    return a, with_option(a, "kernels", "native")


def _op_inputs(model, seed):
    r = np.random.default_rng(seed)
    n, d = model.n, model.dim
    x = model.X + 2e-5 * r.standard_normal((n, d))
    F = np.eye(d) + 0.01 * r.standard_normal((n, d, d))
    return [jnp.asarray(q) for q in (x, 30.0 * r.standard_normal((n, d)),
                                     1e-6 * (1 + r.random(n)), 1e8 * r.standard_normal((n, d, d)),
                                     F)]


# Each op of jsph.physics.sph as a function of (x, v, m, P, F); the linear ones (F, force, the
# energy-form hourglass sums) get native tangents, and so do the viscosity sums (and the fused
# F + viscosity op) where the masses are fixed; the others take the pure-JAX ones.
OPS = {
    "F": lambda M, x, v, m, P, F: sph.deformation_gradient(M, x),
    "force": lambda M, x, v, m, P, F: sph.internal_force(M, P),
    "hourglass": lambda M, x, v, m, P, F: sph.hourglass_force(M, x, F, 7e10, 1.0),
    "hourglass_energy": lambda M, x, v, m, P, F: sph.hourglass_energy_split(M, x, F, 7e10, 1.0),
    "viscosity": lambda M, x, v, m, P, F: sph.viscosity_force(M, x, v, m, 2700.0, 6000.0, 1.0, 2.0),
    "fused": lambda M, x, v, m, P, F: sph.deformation_gradient_and_viscosity(
        M, x, v, m, 2700.0, 6000.0, 1.0, 2.0),
}


# The arguments of (x, v, m, P, F) each op reads: the ones its reverse-mode gradient is taken in.
READS = {"F": (0,), "force": (3,), "hourglass": (0, 4), "hourglass_energy": (0, 4),
         "viscosity": (0, 1, 2), "fused": (0, 1, 2)}


def _max_rel(u, z):
    """Largest |z - u| / max|u| over the leaves, on the host (op by op on the device every
    comparison would compile its own small program)."""
    return max(float(np.max(np.abs(b - a)) / np.max(np.abs(a)))
               for a, b in zip(map(np.asarray, jax.tree.leaves(u)), map(np.asarray, jax.tree.leaves(z))))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", list(OPS))
def test_native_tangents_equal_jax_on_an_irregular_reference(dim, name):
    """Per op, float64, on an irregular reference: the JVP through the native op (the native
    loop on the tangents where the op is linear) equals the pure-JAX JVP to 1e-10, for one
    direction and for three directions at once (vmap over a leading direction axis), and the
    reverse-mode gradient (the native transpose, native_adjoint.cc) equals the pure-JAX one.
    The masses have a tangent here, so the viscosity ops take the pure rule (their native
    kernel: test_native_viscosity_tangent_kernel_equals_jax)."""
    a, b = _irregular_models(dim)
    p0, t0 = _op_inputs(a, 0), _op_inputs(a, 1)
    t0[0] = t0[0] - a.X                       # tangents of the size of the fields' variations
    t0[4] = t0[4] - jnp.eye(dim)
    fa, fb = (lambda *p: OPS[name](a, *p)), (lambda *p: OPS[name](b, *p))
    ja = jax.device_get(jax.jit(lambda p, t: jax.jvp(fa, p, t)[1])(p0, t0))
    jb = jax.device_get(jax.jit(lambda p, t: jax.jvp(fb, p, t)[1])(p0, t0))
    assert all(float(np.max(np.abs(u))) > 0 for u in jax.tree.leaves(ja))
    assert _max_rel(ja, jb) < 1e-10, name
    T = [jnp.stack([t, -0.5 * t, t * t]) for t in t0]       # three different directions
    va = jax.device_get(jax.jit(jax.vmap(lambda t: jax.jvp(fa, p0, t)[1]))(T))
    vb = jax.device_get(jax.jit(jax.vmap(lambda t: jax.jvp(fb, p0, t)[1]))(T))
    for r in range(3):
        assert _max_rel(jax.tree.map(lambda u: u[r], va), jax.tree.map(lambda u: u[r], vb)) < 1e-10
    w = [jnp.asarray(np.random.default_rng(3).standard_normal(u.shape)) for u in jax.tree.leaves(ja)]
    loss = lambda f: (lambda *p: sum(jnp.sum(wi * o) for wi, o in zip(w, jax.tree.leaves(f(*p)))))
    used = READS[name]
    ga = jax.device_get(jax.jit(jax.grad(loss(fa), argnums=used))(*p0))
    gb = jax.device_get(jax.jit(jax.grad(loss(fb), argnums=used))(*p0))
    assert all(float(np.max(np.abs(g))) > 0 for g in ga), name      # each does reach the output
    assert _max_rel(ga, gb) < 1e-10, name


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", ["viscosity", "fused"])
def test_native_viscosity_tangent_kernel_equals_jax(dim, name):
    """The viscosity sums' native tangent kernel (jsph_viscosity_jvp, and jsph_grad_viscosity_jvp
    for the fused F + viscosity op), float64 on an irregular reference, tangents in x and v
    (masses fixed, as in a run): equal to the pure-JAX JVP to 1e-10 for one direction, for five
    directions pushed in one native call (a vmap over directions: one primitive in the program,
    no pair gather), and for three sweep members with two directions each (vmap over members of
    a vmap over directions: the kernel's member groups); reverse mode equals the pure one."""
    a, b = _irregular_models(dim)
    p0, t0 = _op_inputs(a, 0), _op_inputs(a, 1)
    t0[0] = t0[0] - a.X
    g = lambda M: (lambda x, v: OPS[name](M, x, v, *p0[2:]))
    P, Tn = tuple(p0[:2]), tuple(t0[:2])
    ja = jax.device_get(jax.jit(lambda: jax.jvp(g(a), P, Tn)[1])())
    jb = jax.device_get(jax.jit(lambda: jax.jvp(g(b), P, Tn)[1])())
    assert all(float(np.max(np.abs(u))) > 0 for u in jax.tree.leaves(ja))
    assert _max_rel(ja, jb) < 1e-10
    T = tuple(jnp.stack([t, -0.5 * t, t * t, 2.0 * t, jnp.roll(t, 1, axis=0)]) for t in Tn)
    dirs = lambda M: jax.vmap(lambda *t: jax.jvp(g(M), P, t)[1])
    va, vb = jax.device_get((jax.jit(dirs(a))(*T), jax.jit(dirs(b))(*T)))
    for r in range(5):
        assert _max_rel(jax.tree.map(lambda u: u[r], va), jax.tree.map(lambda u: u[r], vb)) < 1e-10
    text = str(jax.make_jaxpr(dirs(b))(*T))
    assert text.count("jsph_native_linear") == 1 and "gather" not in text
    # members: each its own positions and velocities, two directions each
    Pm = tuple(jnp.stack([p, p + 1e-6 * jnp.cos(p), p * 1.01]) for p in P)
    Tm = tuple(jnp.stack([t[:2], t[1:3], t[2:4]]) for t in T)
    mem = lambda M: jax.vmap(lambda p, t: jax.vmap(lambda *d: jax.jvp(g(M), p, d)[1])(*t))
    ma, mb = jax.device_get((jax.jit(mem(a))(Pm, Tm), jax.jit(mem(b))(Pm, Tm)))
    for q in range(3):
        for r in range(2):
            assert _max_rel(jax.tree.map(lambda u: u[q, r], ma),
                            jax.tree.map(lambda u: u[q, r], mb)) < 1e-10
    w = [jnp.asarray(np.random.default_rng(3).standard_normal(u.shape)) for u in jax.tree.leaves(ja)]
    loss = lambda M: (lambda x, v: sum(jnp.sum(wi * o) for wi, o in zip(w, jax.tree.leaves(g(M)(x, v)))))
    assert _max_rel(jax.jit(jax.grad(loss(a), argnums=(0, 1)))(*P),
                    jax.jit(jax.grad(loss(b), argnums=(0, 1)))(*P)) < 1e-10


def _reference_inputs(model, seed):
    """(ref, dref): the reference data of `model` as a traced update makes them
    (`traced_reference.kernel_data` of X and V: L and the pair weights) and their tangents for
    a random (dX, dV), as a rollout carries them after an update."""
    from jsph.physics import traced_reference
    r = np.random.default_rng(seed)
    X, V = jnp.asarray(model.X), jnp.asarray(model.volume)
    dX = jnp.asarray(1e-5 * r.standard_normal(X.shape), X.dtype)
    dV = jnp.asarray(0.05 * r.standard_normal(V.shape), V.dtype) * V

    def ref(X, V):
        L, pairs, _ = traced_reference.kernel_data(X, V, model.nbr, model.nbr_mask, model.h)
        return {"X": X, "volume": V, "L": L, "pairs": {k: pairs[k] for k in model.pairs}}
    return jax.jit(lambda *a: jax.jvp(ref, a[:2], a[2:]))(X, V, dX, dV)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", ["F", "force", "hourglass_energy", "viscosity", "fused"])
def test_native_tangents_in_the_reference_data_equal_jax(dim, name):
    """After a traced reference update (jsph.physics.traced_reference) the reference data X, V,
    L and the pair weights carry tangents. Per op, float64, irregular reference, tangents in the
    run's inputs and in the reference data at once (the masses fixed): the native tangent (the
    op's own part, the stored-weight parts, the hourglass sums' reference op) equals the pure-JAX
    JVP to 1e-10, for one direction and three in a vmap, and reverse mode equals the pure one;
    and the native tangent program has no pair gather (no pure-JAX fallback)."""
    import dataclasses
    a, b = _irregular_models(dim)
    p0, t0 = _op_inputs(a, 0), _op_inputs(a, 1)
    t0[0] = t0[0] - a.X
    t0[4] = t0[4] - jnp.eye(dim)
    t0[2] = jnp.zeros_like(t0[2])                       # masses fixed, as in a run
    r0, dr = _reference_inputs(a, 2)
    # at fixed reference weights the op's own part alone; the reference tangent must matter
    g = lambda M: (lambda x, v, P, F, ref: OPS[name](dataclasses.replace(M, **ref), x, v, p0[2],
                                                     P, F))
    P = (p0[0], p0[1], p0[3], p0[4], r0)
    T = (t0[0], t0[1], t0[3], t0[4], dr)
    ja = jax.device_get(jax.jit(lambda: jax.jvp(g(a), P, T)[1])())
    jb = jax.device_get(jax.jit(lambda: jax.jvp(g(b), P, T)[1])())
    T0 = T[:4] + (jax.tree.map(jnp.zeros_like, dr),)
    j0 = jax.device_get(jax.jit(lambda: jax.jvp(g(a), P, T0)[1])())
    assert _max_rel(ja, j0) > 1e-3, name
    assert _max_rel(ja, jb) < 1e-10, name
    T3 = jax.tree.map(lambda t: np.stack([t] * 3) if t.dtype == jax.dtypes.float0 else
                      jnp.stack([t, -0.5 * t, t * t]), T)
    dirs = lambda M: jax.vmap(lambda *t: jax.jvp(g(M), P, t)[1])
    va, vb = jax.device_get((jax.jit(dirs(a))(*T3), jax.jit(dirs(b))(*T3)))
    for q in range(3):
        assert _max_rel(jax.tree.map(lambda u: u[q], va), jax.tree.map(lambda u: u[q], vb)) < 1e-10
    assert "gather" not in str(jax.make_jaxpr(dirs(b))(*T3)), name
    w = [jnp.asarray(np.random.default_rng(3).standard_normal(u.shape)) for u in jax.tree.leaves(ja)]
    loss = lambda M: (lambda *p: sum(jnp.sum(wi * o) for wi, o in zip(w, jax.tree.leaves(g(M)(*p)))))
    args = (0, 2, 4) if name in ("force",) else (0, 1, 4) if name in ("viscosity", "fused") \
        else (0, 3, 4)
    grads = [[np.asarray(u) for u in jax.tree.leaves(jax.jit(jax.grad(loss(M), argnums=args,
                                                                      allow_int=True))(*P))
              if u.dtype != jax.dtypes.float0] for M in (a, b)]
    for u, z in zip(*grads):           # leaves the op does not read have zero gradients
        assert float(np.max(np.abs(z - u))) <= 1e-10 * float(np.max(np.abs(u))), name


@pytest.mark.parametrize("name", ["force", "hourglass_energy", "viscosity", "fused"])
def test_batched_reference_tangents_for_members_and_directions(name):
    """The reference-data tangent kernels take every batch member and direction in one call
    (jsph_force_weights_jvp, jsph_hourglass_energy_ref_jvp, jsph_viscosity_weights_jvp,
    jsph_grad_viscosity_weights_jvp: `Op.batched`). 3-D, float64, irregular reference: three
    sweep members, each with its own fields, reference and tangents, two directions each (a vmap
    over members of a vmap over directions: the kernels' member groups), equal to the pure-JAX
    JVP of each member and direction to 1e-10."""
    import dataclasses
    a, b = _irregular_models(3)
    refs = [_reference_inputs(a, 2 + q) for q in range(3)]
    fields = [_op_inputs(a, 5 + q) for q in range(3)]
    tangents = [_op_inputs(a, 9 + q) for q in range(6)]
    m = fields[0][2]

    def g(M):
        return lambda x, v, P, F, ref: OPS[name](dataclasses.replace(M, **ref), x, v, m, P, F)

    def member(q):
        f = fields[q]
        return (f[0], f[1], f[3], f[4], refs[q][0])

    def direction(q, r):
        t = tangents[2 * q + r]
        s = 1.0 if r == 0 else -0.7
        return (t[0] - a.X, t[1], t[3], t[4] - jnp.eye(3),
                jax.tree.map(lambda u: u if u.dtype == jax.dtypes.float0 else s * u,
                             refs[q][1]))
    stack = lambda trees: jax.tree.map(lambda *u: u[0] if u[0].dtype == jax.dtypes.float0
                                       else jnp.stack(u), *trees)
    Pm = stack([member(q) for q in range(3)])
    Tm = stack([stack([direction(q, r) for r in range(2)]) for q in range(3)])
    # float0 leaves (the integer neighbour lists) keep no batch axis
    axes = lambda t: jax.tree.map(lambda u: None if u.dtype == jax.dtypes.float0 else 0, t)
    mem = jax.jit(jax.vmap(lambda p, t: jax.vmap(lambda d: jax.jvp(g(b), p, d)[1],
                                                 in_axes=(axes(t),))(t),
                           in_axes=(axes(Pm), axes(Tm))))
    got = jax.device_get(mem(Pm, Tm))
    for q in range(3):
        for r in range(2):
            want = jax.device_get(jax.jit(lambda p, t: jax.jvp(g(a), p, t)[1])(member(q), direction(q, r)))
            assert _max_rel(want, jax.tree.map(lambda u: u[q, r], got)) < 1e-10, (name, q, r)


def test_packed_viscosity_tangent_equals_jax():
    """float32 in 3-D: the viscosity tangent kernels take the packed rows where simd_path() names
    a packed variant (the pair weights recomputed from X, V, L: doubling the stored ones leaves
    the native tangent bit-identical, and changes the pure-JAX one), and equal the pure-JAX JVP
    to float32 rounding (2e-5 of the largest entry, the forward loops' bound), for one direction
    and three in a vmap, viscosity alone and fused with F."""
    import dataclasses
    _, a, b = _models(3, jnp.float32, size=(12e-3, 9e-3, 7e-3))
    x, v, m, _ = _fields(a, seed=5)
    r = np.random.default_rng(6)
    dx = jnp.asarray(1e-5 * r.standard_normal(x.shape), jnp.float32)
    dv = jnp.asarray(10.0 * r.standard_normal(v.shape), jnp.float32)
    ops = {"viscosity": lambda M, x, v: sph.viscosity_force(M, x, v, m, 2700.0, 6000.0, 1.0, 2.0),
           "fused": lambda M, x, v: sph.deformation_gradient_and_viscosity(
               M, x, v, m, 2700.0, 6000.0, 1.0, 2.0)}
    pr = dict(a.pairs)
    pr.update({k: 2 * pr[k] for k in ("g", "dwdr")})
    packed = native.simd_path() != "portable"
    for name, f in ops.items():
        one = lambda M: jax.jit(lambda x, v, t, u: jax.jvp(lambda x, v: f(M, x, v), (x, v), (t, u))[1])
        ja, jb = jax.device_get((one(a)(x, v, dx, dv), one(b)(x, v, dx, dv)))
        assert _max_rel(ja, jb) < 2e-5, name
        jb2 = one(dataclasses.replace(b, pairs=pr))(x, v, dx, dv)
        ja2 = one(dataclasses.replace(a, pairs=pr))(x, v, dx, dv)
        assert not all(np.array_equal(np.asarray(p), np.asarray(q))
                       for p, q in zip(jax.tree.leaves(ja), jax.tree.leaves(ja2)))
        assert all(np.array_equal(np.asarray(p), np.asarray(q)) for p, q in
                   zip(jax.tree.leaves(jb), jax.tree.leaves(jb2))) == packed, (name, packed)
        T = (jnp.stack([dx, -2.0 * dx, jnp.roll(dx, 1, axis=0)]),
             jnp.stack([dv, 0.5 * dv, jnp.roll(dv, 2, axis=0)]))
        three = lambda M: jax.jit(jax.vmap(
            lambda t, u: jax.jvp(lambda x, v: f(M, x, v), (x, v), (t, u))[1]))
        va, vb = jax.device_get((three(a)(*T), three(b)(*T)))
        for q in range(3):
            assert _max_rel(jax.tree.map(lambda u: u[q], va), jax.tree.map(lambda u: u[q], vb)) < 2e-5


def test_packed_passes_of_several_members_equal_single_passes():
    """float32 in 3-D: the force, the energy-form hourglass sums and the F + viscosity tangent
    kernel run up to four tangent directions (or sweep members on one reference) in one packed
    pass. Six directions in one vmap (passes of four and two) give, direction by direction, the
    one-direction JVP to 1e-6 of the largest entry (each member's arithmetic is a single pass's;
    XLA may round the ops after the loop differently when they are batched) and the pure-JAX
    JVP to float32 rounding (2e-5, the forward loops' bound); a vmapped primal over five
    members gives each member's single call to 1e-6."""
    a, b = _irregular_models(3, jnp.float32, box=(12e-3, 9e-3, 7e-3))
    x, v, m, P, F = _op_inputs(a, 3)
    p0 = [jnp.asarray(q, jnp.float32) for q in (x, v, m, P, F)]
    r = np.random.default_rng(8)
    for name in ("force", "hourglass_energy", "fused"):
        used = READS[name]
        f = lambda M, *q: OPS[name](M, *[q[used.index(i)] if i in used else p0[i] for i in range(5)])
        prim = tuple(p0[i] for i in used)
        T = [jnp.asarray(r.standard_normal((6,) + u.shape) * np.std(np.asarray(u)), jnp.float32)
             for u in prim]
        one = lambda M: jax.jit(lambda *t: jax.jvp(lambda *q: f(M, *q), prim, t)[1])
        six = jax.jit(jax.vmap(lambda *t: jax.jvp(lambda *q: f(b, *q), prim, t)[1]))
        got = jax.device_get(six(*T))
        for q in range(6):
            t = tuple(u[q] for u in T)
            mine = jax.tree.map(lambda u: u[q], got)
            single = jax.device_get(one(b)(*t))
            assert _max_rel(single, mine) < 1e-6, (name, q)
            assert _max_rel(jax.device_get(one(a)(*t)), mine) < 2e-5, (name, q)
        if name == "fused":
            continue
        members = [u[None] + 0.1 * w[:5] for u, w in zip(prim, T)]
        swept = jax.device_get(jax.jit(jax.vmap(lambda *q: f(b, *q)))(*members))
        for q in range(5):
            single = jax.device_get(jax.jit(lambda *u: f(b, *u))(*[w[q] for w in members]))
            assert _max_rel(single, jax.tree.map(lambda u: u[q], swept)) < 1e-6, (name, q)


@pytest.mark.parametrize("name", ["hourglass_energy", "F", "force", "fused"])
def test_packed_reference_tangents_equal_jax(name):
    """float32 in 3-D, where the packed loops run: the loops recompute the pair weights
    (hg = V_i V_j W / R^2; g = L_i gw, c = L_j gw, gsum and dW/dR) from the reference geometry,
    so their tangent in the reference data is their derivative in (X, V, L), the weights'
    tangents formed in the loop (jsph_hourglass_energy_geo_jvp, jsph_grad_geo_jvp,
    jsph_force_geo_jvp, jsph_grad_viscosity_geo_jvp; each op takes the tangent in the run's
    inputs in the same pass, jsph_force_geo_jvp, jsph_hourglass_energy_tangent,
    jsph_grad_tangent and jsph_grad_viscosity_tangent). On an irregular reference with tangents
    as a traced update makes them (`_reference_inputs`: the weights' tangents those of
    kernel_data), together with tangents in the run's inputs and alone, it equals the pure-JAX JVP to
    float32 rounding (2e-5 of the largest entry, the forward loops' bound), for one direction
    and three in a vmap; the stored weights' tangents are not read (doubling them leaves the
    native tangent bit-identical where the packed loops run); reverse mode through kernel_data
    equals the pure one; and a tangent in the stored weights alone (X, V and L without one)
    takes the stored-weight kernel."""
    import dataclasses
    from jsph.physics import traced_reference
    f32 = jnp.float32
    a, b = _irregular_models(3, f32)
    cast = lambda q: [jnp.asarray(u, f32) for u in q]
    p0, t0 = cast(_op_inputs(a, 0)), cast(_op_inputs(a, 1))
    t0[0] = t0[0] - a.X
    t0[4] = t0[4] - jnp.eye(3, dtype=f32)
    r0, dr = _reference_inputs(a, 2)
    _, dr2 = _reference_inputs(a, 3)
    g = lambda M: (lambda x, v, P, F, ref: OPS[name](dataclasses.replace(M, **ref), x, v, p0[2],
                                                     P, F))
    P = (p0[0], p0[1], p0[3], p0[4], r0)
    T = (t0[0], t0[1], t0[3], t0[4], dr)
    one = lambda M, T: jax.jit(lambda: jax.jvp(g(M), P, T)[1])()
    ja, jb = jax.device_get((one(a, T), one(b, T)))
    T0 = T[:4] + (jax.tree.map(jnp.zeros_like, dr),)
    assert _max_rel(ja, one(a, T0)) > 1e-2, name          # the reference tangent matters
    assert _max_rel(ja, jb) < 2e-5, name
    doubled = dict(dr, pairs={k: u if u.dtype == jax.dtypes.float0 else 2 * u
                              for k, u in dr["pairs"].items()})
    jb2 = one(b, T[:4] + (doubled,))
    packed = native.simd_path() != "portable"
    assert all(np.array_equal(np.asarray(p), np.asarray(q)) for p, q in
               zip(jax.tree.leaves(jb), jax.tree.leaves(jb2))) == packed, (name, packed)
    T2 = (t0[0], -0.5 * t0[1], 2.0 * t0[3], t0[4], dr2)
    scaled = jax.tree.map(lambda u: u if u.dtype == jax.dtypes.float0 else -0.5 * u, T)
    T3 = jax.tree.map(lambda *u: u[0] if u[0].dtype == jax.dtypes.float0 else jnp.stack(u),
                      T, scaled, T2)
    axes = jax.tree.map(lambda u: None if u.dtype == jax.dtypes.float0 else 0, T3)
    dirs = lambda M: jax.jit(jax.vmap(lambda t: jax.jvp(g(M), P, t)[1], in_axes=(axes,)))(T3)
    va, vb = jax.device_get((dirs(a), dirs(b)))
    for q in range(3):
        assert _max_rel(jax.tree.map(lambda u: u[q], va), jax.tree.map(lambda u: u[q], vb)) < 2e-5

    def ref_of(X, V):
        L, pairs, _ = traced_reference.kernel_data(X, V, a.nbr, a.nbr_mask, a.h)
        return {"X": X, "volume": V, "L": L, "pairs": {k: pairs[k] for k in a.pairs}}
    w = [jnp.asarray(np.random.default_rng(3).standard_normal(u.shape), f32)
         for u in jax.tree.leaves(ja)]
    loss = lambda M: (lambda x, v, P, F, X, V: sum(
        jnp.sum(wi * o) for wi, o in zip(w, jax.tree.leaves(g(M)(x, v, P, F, ref_of(X, V))))))
    args = P[:4] + (r0["X"], r0["volume"])
    ga, gb = jax.device_get(tuple(jax.jit(jax.grad(loss(M), argnums=(0, 1, 2, 3, 4, 5)))(*args) for M in (a, b)))
    for u, z in zip(ga, gb):
        assert float(np.max(np.abs(z - u))) <= 2e-5 * float(np.max(np.abs(u))), name
    # the stored weights alone: X, V and L without a tangent (symbolic zeros)
    pairs_only = lambda M: jax.jit(lambda d: jax.jvp(
        lambda pr: g(M)(*P[:4], dict(r0, pairs=pr)), (r0["pairs"],), (d,))[1])(dr["pairs"])
    assert _max_rel(pairs_only(a), pairs_only(b)) < 2e-5, name
    # the reference data alone (the run's inputs without a tangent): the geometry kernel alone;
    # with both, each op takes them in one pass (its fused kernel)
    ref_only = lambda M: jax.jit(lambda d: jax.jvp(lambda ref: g(M)(*P[:4], ref), (r0,),
                                                    (d,))[1])(dr)
    assert _max_rel(ref_only(a), ref_only(b)) < 2e-5, name
    # (the fused kernel, the primal op, the two parts' kernels apart)
    fused = {"force": ("force_geo_jvp", "force", ()),
             "hourglass_energy": ("hourglass_energy_tangent", "hourglass_energy",
                                  ("hourglass_energy_geo_jvp",)),
             "F": ("grad_tangent", "grad", ("grad_geo_jvp",)),
             "fused": ("grad_viscosity_tangent", "grad_viscosity",
                       ("grad_viscosity_jvp", "grad_viscosity_geo_jvp"))}[name]
    if packed:
        hlo = jax.jit(lambda: jax.jvp(g(b), P, T)[1]).lower().as_text()
        assert f"@jsph_{fused[0]}_f32(" in hlo, name
        # no second pass for the tangent in the run's inputs (the primal call, where the
        # program keeps it, is the only one), nor the geometry kernel apart
        assert hlo.count(f"@jsph_{fused[1]}_f32(") <= 1, name
        assert not any(f"@jsph_{apart}_f32(" in hlo for apart in fused[2]), name


def test_linear_ops_take_the_native_tangent():
    """The tangent programs of the linear ops call the native loop (the linear primitive of
    jsph.native) and no pure-JAX pair gather: F once per direction, the force and the hourglass
    sums, whose loops take the batch axes, once for all three directions; the nonlinear
    hourglass keeps the pure-JAX tangent (gathers)."""
    a, b = _irregular_models(3)
    p0, t0 = _op_inputs(a, 0), _op_inputs(a, 1)
    T = [jnp.stack([t, 2 * t, 3 * t]) for t in t0]
    for name, n_lin, gathers in (("F", 3, False), ("force", 1, False),
                                 ("hourglass_energy", 1, False), ("hourglass", 0, True)):
        fb = lambda *p: OPS[name](b, *p)
        text = str(jax.make_jaxpr(jax.vmap(lambda t: jax.jvp(fb, p0, t)[1]))(T))
        assert text.count("jsph_native_linear") == n_lin, name
        assert ("gather" in text) == gathers, name


def test_reverse_mode_takes_the_native_transpose():
    """The reverse-mode programs of the linear ops (in the run's inputs) and of the viscosity
    sums (in x and v, the masses fixed) call their native transpose (native_adjoint.cc) and no
    pure-JAX scatter or gather; and the transpose of a batched op (a gradient of a sum over
    sweep members, every member its own (x, v), or its own v around one shared x, whose
    cotangent is the members' sum) equals the pure-JAX one."""
    import re
    a, b = _irregular_models(3)
    p0 = _op_inputs(a, 0)
    for name, used, target in (("F", (0,), "grad_vjp"), ("force", (3,), "force_vjp"),
                               ("hourglass_energy", (0, 4), "hourglass_energy_vjp"),
                               ("viscosity", (0, 1), "viscosity_vjp"),
                               ("fused", (0, 1), "grad_viscosity_vjp")):
        loss = lambda *p: sum(jnp.sum(o) for o in jax.tree.leaves(OPS[name](b, *p)))
        text = str(jax.make_jaxpr(jax.grad(loss, argnums=used))(*p0))
        assert f"jsph_{target}_f64" in set(re.findall(r"jsph_\w+", text)), name
        assert "scatter" not in text and "gather" not in text, name
    for name in ("viscosity", "fused"):
        w = [jnp.asarray(np.random.default_rng(5).standard_normal(u.shape))
             for u in jax.tree.leaves(jax.eval_shape(lambda: OPS[name](a, *p0)))]
        one = lambda M: (lambda x, v: sum(jnp.sum(wi * o) for wi, o in zip(
            w, jax.tree.leaves(OPS[name](M, x, v, *p0[2:])))))
        x, v = p0[0], p0[1]
        xs, vs = jnp.stack([x, x + 1e-6 * jnp.cos(x)]), jnp.stack([v, -0.5 * v])
        both = lambda M: jax.grad(lambda X, V: jnp.sum(jax.vmap(one(M))(X, V)), argnums=(0, 1))
        shared = lambda M: jax.grad(lambda x, V: jnp.sum(jax.vmap(one(M), in_axes=(None, 0))(x, V)),
                                    argnums=(0, 1))
        assert _max_rel(jax.jit(both(a))(xs, vs), jax.jit(both(b))(xs, vs)) < 1e-10, name
        assert _max_rel(jax.jit(shared(a))(x, vs), jax.jit(shared(b))(x, vs)) < 1e-10, name


def test_native_transposes_over_several_particle_ranges():
    """The transposes that add to a neighbour's row run over eight fixed particle ranges, each
    into a buffer of its own (native_adjoint.cc, `scatter_chunks`). On an irregular reference of
    2,113 particles (more than 8 x 256, so every range is used), float64, 3-D, the reverse-mode
    gradients of F, the force, the energy-form hourglass sums (in the run's inputs and in the
    reference data after a traced update) and F with the viscosity sums (masses fixed) equal the
    pure-JAX ones to 1e-10."""
    import dataclasses
    a, b = _irregular_models(3, box=(13e-3, 12e-3, 11e-3))
    assert a.n > 8 * 256
    p0 = _op_inputs(a, 0)
    r0, _ = _reference_inputs(a, 2)
    for name, used in (("F", (0,)), ("force", (3,)), ("hourglass_energy", (0, 4, 5)),
                       ("fused", (0, 1))):
        op = lambda M: (lambda x, v, m, P, F, ref: OPS[name](dataclasses.replace(M, **ref),
                                                              x, v, m, P, F))
        out = jax.eval_shape(op(a), *p0, r0)
        w = [jnp.asarray(np.random.default_rng(7).standard_normal(u.shape))
             for u in jax.tree.leaves(out)]
        loss = lambda M: (lambda *p: sum(jnp.sum(wi * o) for wi, o in
                                         zip(w, jax.tree.leaves(op(M)(*p)))))
        ga, gb = ([np.asarray(u) for u in jax.tree.leaves(jax.jit(jax.grad(
            loss(M), argnums=used, allow_int=True))(*p0, r0)) if u.dtype != jax.dtypes.float0]
            for M in (a, b))
        assert all(float(np.max(np.abs(u))) > 0 for u in ga[:2]), name
        for u, z in zip(ga, gb):
            assert float(np.max(np.abs(z - u))) <= 1e-10 * float(np.max(np.abs(u))), name


def test_impact_tangents_native_equal_jax():
    """A whole short stretch of an impact (the Johnson–Cook 2-D disc at 300 m/s, yielding:
    contact, adhesion, hourglass, viscosity; 30 steps, float64, from the state of step 120, as
    the disc meets the substrate): the tangents of the final positions and velocities with
    respect to log E and to a scaling of the velocities, pushed in one batched pass, are the same
    with the native kernels (native tangent loops for the pair sums and the material update, the
    implicit derivative of the contact solve) as with the pure-JAX loops, to 1e-10.
    The contact solve's implicit derivative is an iterative solve on both sides (native sweeps
    and pure-JAX sweeps, each stopped at contact.tolerance by its own criterion), so the
    tolerance is set to round-off here: the rules are compared, not two stopping points."""
    import dataclasses
    from jsph.step import make_step, rollout
    sims = {k: jsph.build(jsph.load_scene("disc2d", [
        "discretization.spacing=5e-6", "numerics.precision=float64", "impact.velocity=300",
        "adhesion.relaxation=0.5", "contact.tolerance=1e-14",
        "contact.iterations=5000", f"numerics.kernels={k}"]))
        for k in ("jax", "native")}
    s0 = simulate(sims["native"], n_steps=120)[0]
    assert float(jnp.max(s0.terms["sph"]["p"])) > 0        # Johnson-Cook: the disc has yielded
    out = {}
    for k, sim in sims.items():
        step = make_step(sim.model)

        def final(z):
            p = {**sim.params, "material.E": sim.params["material.E"] * jnp.exp(z[0])}
            s = rollout(step, p, dataclasses.replace(s0, v=s0.v * (1 + z[1])), 30)[0]
            return s.x, s.v
        z0 = jnp.zeros(2, jnp.float64)
        out[k] = jax.device_get(jax.jit(jax.vmap(lambda t: jax.jvp(final, (z0,), (t,))[1]))(jnp.eye(2)))
    for r in range(2):
        for u, z in zip(out["jax"], out["native"]):
            assert float(np.max(np.abs(u[r]))) > 1e-12, r      # round-off alone is ~1e-31
            assert float(np.max(np.abs(z[r] - u[r])) / np.max(np.abs(u[r]))) < 1e-10, r
