"""Total-Lagrangian SPH with normalized kernel gradients (§2.1; Vignjevic & Campbell 2009,
doi:10.1007/978-0-387-84878-0_12; Ganzenmüller 2015, doi:10.1016/j.cma.2014.12.005).

With gw_ij = V_j grad W(X_i - X_j) and the correction L_i = B_i^{-T} (`reference.reference_arrays`):

    F_i = sum_j (x_j - x_i) (x) L_i gw_ij                           deformation gradient
    f_i = V_i sum_j (P_i L_i + P_j L_j) gw_ij                        internal force

The force is minus the derivative of the discrete strain energy sum_i V_i psi(F_i) with respect to
x_i (symmetric neighbour lists), so a pair's contributions are equal and opposite and a
frame-invariant energy conserves linear and angular momentum.

Layout (why it is faster on CPU): XLA's CPU gather costs about 1.3 ns per gathered row of 3 floats
and 3.4 ns per row of 9 (measured here), and materialising (n, K, d, d) intermediates or small
batched matrix products (einsum) cost far more than the arithmetic. So
the pair sums are loops over the K neighbour slots (`lax.fori_loop`, partly unrolled): slot k
gathers one row per particle (n, c) and adds its contribution to an (n, ...) accumulator that
stays in cache. The per-pair reference data is precomputed once, slot-major, by
`reference.pair_arrays` (`model.pairs`), and read as contiguous (n, d) slabs. Empty slots point
at the particle itself (x_j - x_i = 0) and carry zero reference weights, so they add exactly
nothing and no sentinel row has to be padded onto the gathered arrays.

Two implementations of the pair sums (option ``kernels``, key ``numerics.kernels``):
- the pure-JAX slot loops below: the reference, and the source of every derivative;
- native C++ loops (`jsph.native`, default where they build; chosen by `native.kernel`): the
  same formulas as XLA FFI calls, each pair computed once; where they run packed (float32,
  3-D, AVX-512) they recompute the per-pair weights from the reference geometry instead of
  reading them, and F and the viscosity share one pass
  (`deformation_gradient_and_viscosity`). Why native: the slot loops below are the best layout
  found for XLA, but XLA's CPU backend still emits one elementwise kernel per output component
  and recomputes the pair arithmetic in each (3 x 219 ops per 4 slots of the hourglass term,
  where ~230 are needed: read off the compiled HLO). At 17,007 particles, float32, the four sums
  take 91 ms per step in these slot loops and 12 ms natively (results/step_terms.json, portable
  C++ loops).

Shapes: n particles, K neighbour slots, d = dim. Every function is pure and jit/vmap/grad-safe.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp

from .. import native
from ..core import kernel
from .model import Model
from .reference import pair_arrays  # noqa: F401 (sph.pair_arrays: the layout the loops read)


UNROLL = 4      # slots per loop iteration: amortises the loop overhead, keeps code size small
UNROLL_ENV = "JSPH_SLOT_UNROLL"
UNROLL_RANGE = (1, 16)


def slot_unroll() -> int:
    """Slots per iteration of the slot loops: $JSPH_SLOT_UNROLL if set, else UNROLL. Read when a
    program is traced. Unrolling changes the compiled code, not the order of the additions (the
    accumulator takes slot k after slot k-1 either way), so the results are bit-identical
    (tests/test_sph.py::test_slot_loop_unroll_changes_no_bit). Unrolling runs the pure-JAX step
    faster and compiles it more slowly (`benchmarks/throughput.py --unroll`,
    docs/benchmarks.md); the test suite, whose problems are small and whose time goes into
    compiling, runs with 1 (tests/conftest.py)."""
    raw = os.environ.get(UNROLL_ENV) or None
    if raw is None:
        return UNROLL
    lo, hi = UNROLL_RANGE
    u = int(raw) if raw.strip().isdigit() else None
    if u is None or not lo <= u <= hi:
        raise ValueError(f"${UNROLL_ENV} = {raw!r}: allowed an integer from {lo} to {hi} "
                         f"(slots per iteration of the pure-JAX pair loops; default {UNROLL})")
    return u


def _slot_sum(fn, K, init):
    """sum_k fn(k) over the K neighbour slots, accumulated in a loop (no (K, n, ...) arrays)."""
    if K == 0:
        return init
    return jax.lax.fori_loop(0, K, lambda k, acc: jax.tree_util.tree_map(jnp.add, acc, fn(k)),
                             init, unroll=min(slot_unroll(), K))


# Inside the slot loops every small vector/matrix is a list of (n,) columns: XLA's CPU emitter
# vectorises along n, while reductions over a trailing axis of size 3 (or broadcasts into one)
# compile to scalar code that ran 10x slower here.
def _cols(a, lo, hi):
    return [a[..., c] for c in range(lo, hi)]


def _dot(u, w):
    return sum(a * b for a, b in zip(u, w))


def _unit_cols(u):
    """Unit vector (columns) and squared length of the columns u; zero and gradient-safe (double
    `where`) where u = 0. One rsqrt instead of a sqrt and a division."""
    r2 = _dot(u, u)
    ok = r2 > 0
    inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, r2, 1.0)), 0.0)
    return [a * inv for a in u], r2


# ---------------------------------------------------------------------------------------------
# The pair sums, as pure functions of arrays. They are the reference implementation and give
# the derivatives; with option kernels = 'native' the forward values come from the C++ loops of
# `jsph.native` (same formulas; the packed ones recompute the stored weights), see `native.kernel`.
# ---------------------------------------------------------------------------------------------
def _grad_sum(x, j, g):
    """sum_k (x_j - x_i) (x) g_ki, (n, d, d)."""
    n, d = x.shape

    def slot(k):
        dx = x[j[k]] - x                                          # x_j - x_i, (n, d)
        return dx[:, :, None] * g[k][:, None, :]                  # (x_j - x_i) (x) L_i gw_ij
    return _slot_sum(slot, j.shape[0], jnp.zeros((n, d, d), x.dtype))


def _force_sum(P, j, c, gsum, vol):
    """V_i [P_i gsum_i + sum_k P_j c_ki], (n, d)."""
    n, d = gsum.shape
    own = jnp.einsum("iab,ib->ia", P, gsum)                      # P_i sum_j L_i gw_ij
    P2 = P.reshape(n, d * d)

    def slot(k):
        Pj, ck = P2[j[k]], _cols(c[k], 0, d)                        # (n, d*d), d x (n,)
        return tuple(_dot(_cols(Pj, a * d, a * d + d), ck) for a in range(d))   # P_j L_j gw_ij
    nb = _slot_sum(slot, j.shape[0], tuple(jnp.zeros(n, P.dtype) for _ in range(d)))
    return vol[:, None] * (own + jnp.stack(nb, axis=-1))


def _hourglass_sum(x, F, j, X, hg):
    """sum_k hg_ki (((F_i + F_j) X_ij) . dx / |dx|^2 - 2) dx with dx = x_j - x_i and
    X_ij = X_j - X_i, (n, d): the pair's error along x^ times x^, written without the square root
    (see `hourglass_force`). X_ij is formed from the reference positions X in the same row gather
    as x_j and F_j: reading a stored (K, n, d) X_ij cost more memory traffic than the subtraction."""
    n, d = x.shape
    xFX = jnp.concatenate([x, F.reshape(n, d * d), X], axis=1)   # one row gather per slot
    xi, Fi, Xi = _cols(x, 0, d), F.reshape(n, d * d), _cols(X, 0, d)

    def slot(k):
        row = xFX[j[k]]                                            # (n, d + d*d + d)
        dx = [row[..., a] - xi[a] for a in range(d)]
        r2 = _dot(dx, dx)
        Xk = [row[..., d + d * d + b] - Xi[b] for b in range(d)]
        pd = 0.0
        for a in range(d):
            pred = _dot([Fi[:, a * d + b] + row[..., d + a * d + b] for b in range(d)], Xk)
            pd = pd + pred * dx[a]                                 # ((F_i + F_j) X_ij) . x_ij
        ok = r2 > 0
        s = jnp.where(ok, hg[k] * (pd / jnp.where(ok, r2, 1.0) - 2.0), 0.0)
        return tuple(s * dx[a] for a in range(d))
    f = _slot_sum(slot, j.shape[0], tuple(jnp.zeros(n, x.dtype) for _ in range(d)))
    return jnp.stack(f, axis=-1)


def _hourglass_energy_sums(x, F, j, X, hg):
    """(s, Pi) = (sum_k hg_ki delta_ki, sum_k hg_ki delta_ki (x) X_ij), (n, d) and (n, d, d), with
    the pair's error delta_ij = 1/2 (F_i + F_j) X_ij - x_ij, x_ij = x_j - x_i, X_ij = X_j - X_i
    (see `hourglass_energy_force`). One row gather per slot, as `_hourglass_sum`."""
    n, d = x.shape
    xFX = jnp.concatenate([x, F.reshape(n, d * d), X], axis=1)
    xi, Fi, Xi = _cols(x, 0, d), F.reshape(n, d * d), _cols(X, 0, d)

    def slot(k):
        row = xFX[j[k]]
        Xk = [row[..., d + d * d + b] - Xi[b] for b in range(d)]
        dl = [0.5 * _dot([Fi[:, a * d + b] + row[..., d + a * d + b] for b in range(d)], Xk)
              - (row[..., a] - xi[a]) for a in range(d)]
        w = [hg[k] * dl[a] for a in range(d)]
        return tuple(w), tuple(w[a] * Xk[b] for a in range(d) for b in range(d))
    z = lambda m: tuple(jnp.zeros(n, x.dtype) for _ in range(m))
    s, Pi = _slot_sum(slot, j.shape[0], (z(d), z(d * d)))
    return jnp.stack(s, axis=-1), jnp.stack(Pi, axis=-1).reshape(n, d, d)


def _viscosity_sums(x, v, m, j, dwdr, *, h):
    """(A, B) = sum_k [v_ij.x_ij < 0] m_j dwdr_ki (mu, mu^2) x^_ij, (n, d) each, with
    mu = h v_ij.x_ij / (|x_ij|^2 + 0.01 h^2), x_ij = x_i - x_j, v_ij = v_i - v_j. Pi_ij is linear
    in (mu, mu^2), so the coefficients alpha, beta, c0, rho are applied outside the loop."""
    n, d = x.shape
    xvm = jnp.concatenate([x, v, m[:, None]], axis=1)            # one row gather per slot
    xi, vi = _cols(x, 0, d), _cols(v, 0, d)

    def slot(k):
        row = xvm[j[k]]                                            # (n, 2d + 1)
        xij = [xi[a] - row[..., a] for a in range(d)]
        vij = [vi[a] - row[..., d + a] for a in range(d)]
        e, r2 = _unit_cols(xij)
        vr = _dot(vij, xij)
        mu = h * vr / (r2 + 0.01 * h * h)
        w = jnp.where(vr < 0, row[..., 2 * d] * dwdr[k] * mu, 0.0)
        return (tuple(w * e[a] for a in range(d)), tuple(w * mu * e[a] for a in range(d)))
    z = tuple(jnp.zeros(n, x.dtype) for _ in range(d))
    A, B = _slot_sum(slot, j.shape[0], (z, z))
    return jnp.stack(A, axis=-1), jnp.stack(B, axis=-1)


def _like(a):
    return jax.ShapeDtypeStruct(a.shape, a.dtype)


def _tensor(x):
    n, d = x.shape
    return jax.ShapeDtypeStruct((n, d, d), x.dtype)


# The native ops take the pure functions' arrays and then the reference geometry: the AVX-512
# loops recompute the pair weights g, c, hg, dwdr from X, V and L (with h) instead of reading
# them, which is less memory traffic (native_simd.h, `spline16`); the pure-JAX functions and the
# portable C++ loops read the stored weights. Each call passes only what its op does not have.
def deformation_gradient(model: Model, x):
    """F (n, d, d) from current positions x (n, d)."""
    pr = model.pairs
    grad = native.kernel(model, "grad", _grad_sum, lambda x, *_: _tensor(x),
                         native_attrs={"h": model.h, "stored": 0}, linear_in=(0,),
                         parts=(_grad_weights_part(model.h),), jvp=_grad_tangent(model.h, False),
                         transpose=("grad_vjp", lambda cts, a: (cts[0], a[1], a[2])))
    return grad(x, pr["j"], pr["g"], model.X.astype(x.dtype), model.volume.astype(x.dtype),
                model.L.astype(x.dtype))


def internal_force(model: Model, P):
    """Nodal internal forces (n, d) from the first Piola–Kirchhoff stress P (n, d, d) [Pa]."""
    pr = model.pairs
    part, jvp = _force_weights_part(model.h)
    force = native.kernel(model, "force", _force_sum, lambda P, j, c, gsum, *_: _like(gsum),
                          native_attrs={"h": model.h, "stored": 0}, linear_in=(0,),
                          parts=(part,), jvp=jvp,
                          transpose=("force_vjp", lambda cts, a: (cts[0], *a[1:5])))
    return force(P, pr["j"], pr["c"], pr["gsum"], model.volume.astype(P.dtype),
                 model.X.astype(P.dtype), model.L.astype(P.dtype))


def hourglass_force(model: Model, x, F, E, alpha):
    """Ganzenmüller (2015) hourglass control: penalises the part of each pair's separation that the
    particle's own F does not predict,

        f_i = sum_j 1/2 alpha E V_i V_j W_ij / |X_ij|^2 * ((F_i + F_j) X_ij - 2 x_ij) . x^_ij  (-x^_ij)

    with X_ij = X_j - X_i, x_ij = x_j - x_i. Zero for any affine motion; central and pairwise
    antisymmetric, so momentum (linear and angular) is conserved. alpha is dimensionless.
    (delta . x^) x^ = (delta . x_ij) x_ij / |x_ij|^2, so no square root is needed (1.4x faster
    in the pure-JAX loop, measured)."""
    pr = model.pairs
    hourglass = native.kernel(model, "hourglass", _hourglass_sum, lambda x, *_: _like(x),
                              native_attrs={"h": model.h})
    f = hourglass(x, F, pr["j"], model.X.astype(x.dtype), pr["hg"], model.volume.astype(x.dtype))
    return -(0.5 * alpha * E) * f


def hourglass_energy_split(model: Model, x, F, E, alpha):
    """The two parts of `hourglass_energy_force`: (pair force -alpha E s (n, d), hourglass stress
    Q = alpha E / 2 Pi / V (n, d, d)), with s_i = sum_j hg_ij delta_ij and
    Pi_i = sum_j hg_ij delta_ij (x) X_ij; the force is the pair force plus internal_force(Q). The
    step applies Q through the material's own internal-force pass (`step.sph_internal`)."""
    pr = model.pairs
    vol = model.volume.astype(x.dtype)
    sums = native.kernel(model, "hourglass_energy", _hourglass_energy_sums,
                         lambda x, *_: (_like(x), _tensor(x)),
                         native_attrs={"h": model.h}, linear_in=(0, 1),
                         parts=(_hourglass_reference_part(model.h),),
                         jvp=_hourglass_tangent(model.h),
                         transpose=("hourglass_energy_vjp", lambda cts, a: (*cts, *a[2:5])))
    s, Pi = sums(x, F, pr["j"], model.X.astype(x.dtype), pr["hg"], vol)
    return -(alpha * E) * s, (0.5 * alpha * E) * Pi / vol[:, None, None]


def hourglass_energy_force(model: Model, x, F, E, alpha):
    """Energy-consistent hourglass control (option hourglass_form = 'energy'): the force is minus
    the gradient of the hourglass energy

        E_hg = alpha E / 4 sum_i sum_j hg_ij |delta_ij|^2,   delta_ij = 1/2 (F_i + F_j) X_ij - x_ij

    (hg_ij = V_i V_j W_ij / |X_ij|^2, the weight of `hourglass_force`; each pair is counted from
    both ends, delta_ji = -delta_ij). Differentiating through x_ij gives the pair forces
    -alpha E sum_j hg_ij delta_ij (Ganzenmüller's force without the projection on x^); through
    F_i = F(x) it gives an hourglass stress dE_hg/dF_i = alpha E / 2 sum_j hg_ij delta_ij (x) X_ij,
    whose nodal forces are those of `internal_force` with P = that / V_i. Zero for any affine
    motion (delta = 0: the corrected gradient is exact there); E_hg is invariant under rigid
    motions (delta -> R delta), so linear and angular momentum are conserved although the pair
    part is not central; and conservative: the hourglass term can store and return energy but not create it (up to the
    integrator's O(dt^2) error), which the projected force of `hourglass_force` (not the gradient
    of anything) can. tests/test_sph.py checks this force against jax.grad of `hourglass_energy`
    and the O(dt^2) energy error of a free block. Cost: a (d + d^2)-wide pair accumulation per
    step, plus one internal-force pass here; the step instead adds the stress part to the
    material's stress before its own pass (`step.sph_internal`), so it pays no second pass."""
    pair, Q = hourglass_energy_split(model, x, F, E, alpha)
    return pair + internal_force(model, Q)


def hourglass_energy(model: Model, x, E, alpha):
    """E_hg [J] of `hourglass_energy_force` at positions x (F from x)."""
    pr = model.pairs
    F = deformation_gradient(model, x)
    X = model.X.astype(x.dtype)
    j = pr["j"]
    dX = X[j] - X[None]                                           # (K, n, d)
    Fm = 0.5 * (F[None] + F[j])                                   # (K, n, d, d)
    delta = jnp.einsum("kiab,kib->kia", Fm, dX) - (x[j] - x[None])
    return 0.25 * alpha * E * jnp.sum(pr["hg"] * jnp.sum(delta * delta, axis=-1))


def viscosity_force(model: Model, x, v, mass, rho, c0, alpha, beta):
    """Monaghan artificial viscosity on approaching pairs, evaluated with the reference kernel
    slope along the current pair direction (as in LAMMPS SMD's TLSPH):

        mu_ij = h v_ij.x_ij / (|x_ij|^2 + 0.01 h^2),  Pi_ij = (-alpha c0 mu_ij + beta mu_ij^2)/rho
        f_i = -sum_j m_i m_j Pi_ij dW/dr(R_ij) x^_ij,   only where v_ij.x_ij < 0

    x_ij = x_i - x_j, v_ij = v_i - v_j. Central and antisymmetric in the pair."""
    pr = model.pairs
    sums = native.kernel(model, "viscosity", _viscosity_sums,
                         lambda x, *_: (_like(x), _like(x)), h=model.h,
                         native_attrs={"stored": 0},
                         parts=(_viscosity_tangent(model, grad=False),
                                _viscosity_weights_part(model, grad=False)))
    A, B = sums(x, v, mass.astype(x.dtype), pr["j"], pr["dwdr"], model.X.astype(x.dtype))
    return _viscosity_from_sums(mass, A, B, rho, c0, alpha, beta)


def _viscosity_tangent(model: Model, grad: bool):
    """The part of the tangent (`native.wrap`'s `parts`) of the viscosity sums (and of F with
    them, `grad`) in (x, v): the native tangent kernel (`jsph_viscosity_jvp`,
    `jsph_grad_viscosity_jvp`: the derivative of the pure sums, written out in native_pairs.cc),
    every direction of a vmap in one call. The sums are linear in the stored weights (g, dwdr:
    the op's `weights`) and in the masses, so the tangent is this part plus the op on the
    weights' tangents; a mass tangent (no part of its own) takes the pure rule. It is linear in
    the tangents (`native.linear`); reverse mode transposes it with its own native loop
    (`jsph_viscosity_vjp`, `jsph_grad_viscosity_vjp`, native_adjoint.cc)."""
    h = model.h
    if grad:
        def pure(x, v, m, j, g, dwdr, dx, dv):
            sums = lambda x, v: (_grad_sum(x, j, g), *_viscosity_sums(x, v, m, j, dwdr, h=h))
            return jax.jvp(sums, (x, v), (dx, dv))[1]
        shapes = lambda x, *_: (_tensor(x), _like(x), _like(x))
        # fixed: m, j, g, dwdr; geometry: X, V, L
        op, fixed, geometry = "grad_viscosity_jvp", (2, 3, 4, 5), (6, 7, 8)
        transpose = ("grad_viscosity_vjp", lambda cts, a: (*a[:6], *cts))
    else:
        def pure(x, v, m, j, dwdr, dx, dv):
            return jax.jvp(lambda x, v: _viscosity_sums(x, v, m, j, dwdr, h=h), (x, v), (dx, dv))[1]
        shapes = lambda x, *_: (_like(x), _like(x))
        op, fixed, geometry = "viscosity_jvp", (2, 3, 4), (5,)        # m, j, dwdr; X
        transpose = ("viscosity_vjp", lambda cts, a: (*a[:5], *cts))
    k = len(fixed) + 2
    # linear in (dx, dv); the pure tangent map takes the arrays before the reference geometry,
    # which only the packed loops read (they recompute the pair weights from it)
    tangent = native.linear(op, pure, shapes, lin=(k, k + 1), n_pure=k + 2, h=h,
                            transpose=transpose)

    def part(primals, dts):
        return tuple(tangent(*primals[:2], *[primals[i] for i in fixed], *dts,
                             *[primals[i] for i in geometry]))
    return (0, 1), part


# The tangents in the reference data of F, F with the viscosity sums, and the internal force,
# non-zero after a traced reference update (`jsph.physics.traced_reference`). Each op is read as
# a function of its stored pair weights (the pure-JAX functions read them), which the packed
# loops recompute from the reference geometry (X, V, L); so is its tangent:
# - where `_geometry_live` (the packed loops run and the geometry has a tangent): the packed
#   loop's own derivative in (X, V, L), the weights' tangents formed in the loop from the
#   geometry's, the stored weights' tangents not read (`jsph_grad_geo_jvp`,
#   `jsph_grad_viscosity_geo_jvp`, `jsph_force_geo_jvp`). A rollout's weights are always those of
#   its geometry (`traced_reference.kernel_data`), so this is the same tangent, and the (K, n)
#   weight tangents are not read;
# - elsewhere, the op on the stored weights' tangents (portable loops that read them).
# Both are linear in the tangents, and both are transposed (reverse mode) as functions of the
# stored weights, by the stored-weight transposes of native_adjoint.cc: the cotangent goes to
# the weights, and from them through the update's own derivative to the geometry (the
# geometry's cotangent from these ops is zero).
def _geometry_part(stored, geo, group, n_weights: int, geometry: int, ref: int):
    """(group, part, True) for `native.wrap`'s parts: `group` the positions of the op's
    arguments with a tangent, the stored-weight part's `n_weights` first (the weights, and the
    force's volumes), those of the geometry (X, V, L) from `geometry` on; `ref` the position of
    X. stored(primals, tangents) and geo(*primals, *tangents) are the two kernels."""
    def part(primals, dts):
        lin = [native.instantiate(t, primals[i]) for t, i in zip(dts, group)]
        if _geometry_live(primals[ref], dts[geometry:]):
            return geo(*primals, *lin)
        return stored(primals, lin[:n_weights])
    return group, part, True


def _grad_weights_part(h: float):
    """The part of F's tangent in its stored pair weights g (see above): F is linear in g, so
    the stored-weight part is F's sum on the weights' tangents (`jsph_grad_weights_jvp`, every
    direction of a vmap in one call)."""
    shapes = lambda x, *_: _tensor(x)
    transpose = ("grad_weights_vjp", lambda cts, a: (a[0], a[1], *cts))
    tangent = native.linear("grad_weights_jvp", _grad_sum, shapes, lin=(2,), h=h,
                            transpose=transpose)
    # (x, j, g, X, vol, L, dg, dX, dvol, dL)
    geo = native.linear("grad_geo_jvp", lambda x, j, g, X, V, L, dg, *_: _grad_sum(x, j, dg),
                        shapes, lin=(6, 7, 8, 9), h=h, transpose=transpose,
                        call_args=lambda a: (a[0], a[1], *a[3:6], *a[7:10]))
    return _geometry_part(lambda p, dts: tangent(p[0], p[1], *dts), geo, (2, 3, 4, 5), 1, 1, 3)


def _viscosity_weights_part(model: Model, grad: bool):
    """The part of the viscosity sums' tangent (and of F with them, `grad`) in the stored pair
    weights (dwdr, and g; see above): the sums are linear in them, so the stored-weight part is
    the sums on the weights' tangents, run by `jsph_viscosity_weights_jvp` /
    `jsph_grad_viscosity_weights_jvp` (native_pairs.cc), which form each pair's viscosity
    quantities once for every direction of a vmap in one call; with F (the step's fused op) the
    geometry part is `jsph_grad_viscosity_geo_jvp`. Linear in the tangents; reverse mode
    transposes it natively (`jsph_viscosity_weights_vjp`, `jsph_grad_viscosity_weights_vjp`,
    native_adjoint.cc)."""
    h = model.h
    if grad:
        def pure(x, v, m, j, g, dwdr):
            return (_grad_sum(x, j, g), *_viscosity_sums(x, v, m, j, dwdr, h=h))
        shapes = lambda x, *_: (_tensor(x), _like(x), _like(x))
        op, group = "grad_viscosity_weights_jvp", (4, 5)
        transpose = ("grad_viscosity_weights_vjp", lambda cts, a: (*a[:4], *cts))
    else:
        def pure(x, v, m, j, dwdr):
            return _viscosity_sums(x, v, m, j, dwdr, h=h)
        shapes = lambda x, *_: (_like(x), _like(x))
        op, group = "viscosity_weights_jvp", (4,)
        transpose = ("viscosity_weights_vjp", lambda cts, a: (*a[:4], *cts))
    tangent = native.linear(op, pure, shapes, lin=group, h=h, transpose=transpose)
    stored = lambda primals, dts: tuple(tangent(*primals[:4], *dts))
    if not grad:            # viscosity alone (not the step's op): the stored weights' part only
        return group, lambda primals, dts: stored(primals, dts)
    # (x, v, m, j, g, dwdr, X, vol, L, dg, ddwdr, dX, dvol, dL)
    geo = native.linear("grad_viscosity_geo_jvp", lambda *a: pure(*a[:4], a[9], a[10]), shapes,
                        lin=(9, 10, 11, 12, 13), h=h, transpose=transpose,
                        call_args=lambda a: (*a[:4], *a[6:9], *a[11:14]))
    return _geometry_part(stored, lambda *a: tuple(geo(*a)), (4, 5, 6, 7, 8), 2, 2, 6)


def _grad_tangent(h: float, visc: bool):
    """`native.wrap`'s `jvp` rule of F (`visc` False) and of F with the viscosity sums (the
    step's op, `visc`): where the run's inputs (x, and v) and the reference geometry (X, V, L)
    both have tangents and `_geometry_live` (a rollout's step after a traced update, on the
    packed rows), the two parts in one packed pass, `jsph_grad_tangent` /
    `jsph_grad_viscosity_tangent` (the sum of the linear part, or of `jsph_grad_viscosity_jvp`,
    and of the geometry kernel, each pair's primal numbers formed once); elsewhere None, the
    parts (and a tangent in the masses, which no part covers, the pure rule). As the geometry
    kernels, a function of the stored weights (see above): its pure reference is the tangent in
    (x, v) and in the weights, and it is transposed by the two parts' own transposes, in (x, v)
    (`jsph_grad_vjp`, `jsph_grad_viscosity_vjp`) and in the weights."""
    if visc:
        def pure(x, v, m, j, g, dwdr, X, vol, L, dx, dv, dg, ddwdr, dX, dvol, dL):
            sums = lambda x, v, g, dwdr: (_grad_sum(x, j, g),
                                          *_viscosity_sums(x, v, m, j, dwdr, h=h))
            return jax.jvp(sums, (x, v, g, dwdr), (dx, dv, dg, ddwdr))[1]
        # (x, v, m, j, g, dwdr, X, vol, L, dx, dv, dg, ddwdr, dX, dvol, dL); the op takes
        # (x, v, m, j, X, vol, L, dx, dv, dX, dvol, dL)
        op = native.linear(
            "grad_viscosity_tangent", pure, lambda x, *_: (_tensor(x), _like(x), _like(x)),
            lin=tuple(range(9, 16)), h=h,
            transpose=(("grad_viscosity_vjp", lambda cts, a: (*a[:6], *cts)),
                       ("grad_viscosity_weights_vjp", lambda cts, a: (*a[:4], *cts))),
            call_args=lambda a: (*a[:4], *a[6:11], *a[13:16]))
        run, weights, geometry = (0, 1), (4, 5), (6, 7, 8)
    else:
        def pure(x, j, g, X, vol, L, dx, dg, dX, dvol, dL):
            return _grad_sum(dx, j, g) + _grad_sum(x, j, dg)
        # (x, j, g, X, vol, L, dx, dg, dX, dvol, dL); the op takes (x, j, X, vol, L, dx, dX,
        # dvol, dL)
        op = native.linear(
            "grad_tangent", pure, lambda x, *_: _tensor(x), lin=(6, 7, 8, 9, 10), h=h,
            transpose=(("grad_vjp", lambda cts, a: (cts[0], a[1], a[2])),
                       ("grad_weights_vjp", lambda cts, a: (a[0], a[1], *cts))),
            call_args=lambda a: (*a[:2], *a[3:7], *a[8:11]))
        run, weights, geometry = (0,), (2,), (3, 4, 5)

    def jvp(primals, tangents, out):
        if (all(native.is_zero(tangents[i]) for i in run)
                or (visc and not native.is_zero(tangents[2]))
                or not _geometry_live(primals[0], [tangents[i] for i in geometry])):
            return None
        got = op(*primals, *[native.instantiate(tangents[i], primals[i])
                             for i in run + weights + geometry])
        return tuple(got) if visc else got
    return jvp


def _force_weights_part(h: float):
    """(part, jvp) for the internal force's kernel: the part of its tangent in its pair weights
    and volumes (c, gsum, V; see above), and the rule (`native.wrap`'s `jvp`) that fuses it with
    the tangent in P where the geometry kernel runs. f_i = V_i [P_i gsum_i + sum_j P_j c_ij] is
    bilinear in (c, gsum) and V, so the stored-weight part is its own native op,
    `jsph_force_weights_jvp` (native_pairs.cc: P_j read once per pair for every direction of a
    vmap in one call), and the geometry part `jsph_force_geo_jvp`, whose dV is the volume's
    whole tangent (as a factor and in the weights). That kernel takes dP as well: the force is
    linear in P L, so with (P dL + dP L) in its rows the tangent in P costs it nothing, and a
    rollout's step (P and the reference data both with tangents) runs one pass, not two. Linear
    in the tangents; transposed by `jsph_force_vjp` in P and `jsph_force_weights_vjp` in the
    weights (native_adjoint.cc)."""
    def pure(P, j, c, gsum, vol, dc, dgsum, dvol):
        return jax.jvp(lambda c, gsum, vol: _force_sum(P, j, c, gsum, vol), (c, gsum, vol),
                       (dc, dgsum, dvol))[1]
    shapes = lambda P, j, c, gsum, *_: _like(gsum)
    weights_t = ("force_weights_vjp", lambda cts, a: (*a[:5], *cts))
    tangent = native.linear("force_weights_jvp", pure, shapes, lin=(5, 6, 7),
                            transpose=weights_t)
    # (P, j, c, gsum, vol, X, L, dP, dc, dgsum, dvol, dX, dL); force_geo_jvp takes
    # (P, j, X, vol, L, dP, dX, dvol, dL)
    geo = native.linear(
        "force_geo_jvp", lambda *a: _force_sum(a[7], *a[1:5]) + pure(*a[:5], *a[8:11]), shapes,
        lin=(7, 8, 9, 10, 11, 12), h=h,
        transpose=(("force_vjp", lambda cts, a: (cts[0], *a[1:5])), weights_t),
        call_args=lambda a: (a[0], a[1], a[5], a[4], a[6], a[7], a[11], a[10], a[12]))
    group = (2, 3, 4, 5, 6)
    part = _geometry_part(lambda p, dts: tangent(*p[:5], *dts),
                          lambda *a: geo(*a[:7], jnp.zeros_like(a[0]), *a[7:]), group, 3, 2, 5)

    def jvp(primals, tangents, out):
        dts = [tangents[i] for i in group]
        if native.is_zero(tangents[0]) or not _geometry_live(primals[5], dts[2:]):
            return None         # the parts: the tangent in P alone, or the weights' alone
        return geo(*primals, tangents[0], *[native.instantiate(t, primals[i])
                                            for t, i in zip(dts, group)])
    return part, jvp


def _hourglass_weights(X, vol, j, h: float):
    """hg_ij = V_i V_j W(R) / R^2 (K, n) of the reference (X, vol) for the slot-major list j, as
    `traced_reference.kernel_data` forms it (empty slots, j = i, zero)."""
    Xij = X[j] - X[None]
    R2 = jnp.sum(Xij * Xij, axis=-1)
    ok = R2 > 0
    R2s = jnp.where(ok, R2, 1.0)
    return jnp.where(ok, vol[None] * vol[j] * kernel.w(jnp.sqrt(R2s), h, X.shape[-1]) / R2s, 0.0)


def _geometry_live(x, dts) -> bool:
    """Whether the hourglass sums' reference part takes its kernel in the geometry (X, V):
    where the packed loops run (`native.packed_applies`), which recompute hg from it, and some
    of its tangents `dts` (symbolic zeros included) are non-zero. A rollout's weights are always
    those of its (X, V) (`traced_reference.kernel_data`), so their tangent is the geometry's,
    and the stored weights' (K, n) tangent need not be read; where only the stored weights have
    a tangent, the stored-weight kernel takes it."""
    return native.packed_applies(x.dtype, x.shape[-1]) and not all(native.is_zero(t) for t in dts)


def _hourglass_reference_ops(h: float):
    """(stored, geo): the two reference tangents of the energy-form hourglass sums as linear
    native ops, stored(x, F, j, X, hg, dX, dhg) (`jsph_hourglass_energy_ref_jvp`) and
    geo(x, F, j, X, vol, dX, dvol) (`jsph_hourglass_energy_geo_jvp`, packed loops only),
    transposed by `jsph_hourglass_energy_ref_vjp` and `jsph_hourglass_energy_geo_vjp`
    (native_adjoint.cc; geo forms hg = `_hourglass_weights`(X, V) and its transpose in the
    loop)."""
    def pure_stored(x, F, j, X, hg, dX, dhg):
        return jax.jvp(lambda X, hg: _hourglass_energy_sums(x, F, j, X, hg), (X, hg),
                       (dX, dhg))[1]

    def pure_geo(x, F, j, X, vol, dX, dvol):
        sums = lambda X, vol: _hourglass_energy_sums(x, F, j, X, _hourglass_weights(X, vol, j, h))
        return jax.jvp(sums, (X, vol), (dX, dvol))[1]
    shapes = lambda x, *_: (_like(x), _tensor(x))
    args = lambda cts, a: (*a[:5], *cts)
    return (native.linear("hourglass_energy_ref_jvp", pure_stored, shapes, lin=(5, 6), h=h,
                          transpose=("hourglass_energy_ref_vjp", args)),
            native.linear("hourglass_energy_geo_jvp", pure_geo, shapes, lin=(5, 6), h=h,
                          transpose=("hourglass_energy_geo_vjp", args)))


def _hourglass_reference_part(h: float):
    """The part of the energy-form hourglass sums' tangent (`native.wrap`'s `parts`) in the
    reference data, non-zero in a rollout that updates its reference
    (`jsph.physics.traced_reference`). The sums are not linear in X (delta and the outer factor
    both hold X_ij), so the part is a tangent kernel of its own, linear in the tangents, with
    a native transpose (`_hourglass_reference_ops`):
    - where `_geometry_live`, `jsph_hourglass_energy_geo_jvp`: the packed loop's derivative in
      (X, V), which recomputes hg from them, hg's tangent formed from (dX, dV) in the loop;
    - elsewhere (float64, 2-D, a CPU without AVX2, or only hg itself with a tangent),
      `jsph_hourglass_energy_ref_jvp`: the derivative of `_hourglass_energy_sums` in (X, hg),
      which the portable loops read.
    Both equal the pure-JAX JVP (tests/test_native_tangents.py)."""
    stored, geo = _hourglass_reference_ops(h)

    def part(primals, dts):
        x, F, j, X, hg, vol = primals
        dX, dhg, dvol = dts
        if _geometry_live(x, (dX, dvol)):
            return tuple(geo(x, F, j, X, vol, native.instantiate(dX, X),
                             native.instantiate(dvol, vol)))
        return tuple(stored(x, F, j, X, hg, native.instantiate(dX, X),
                            native.instantiate(dhg, hg)))
    return (3, 4, 5), part, True


def _hourglass_tangent(h: float):
    """`native.wrap`'s `jvp` rule of the energy-form hourglass sums: where the run's inputs
    (x, F) and the reference geometry (X, V) both have tangents and `_geometry_live` (a
    rollout's step after a traced update, on the packed rows), the two parts in one packed pass,
    `jsph_hourglass_energy_tangent` (the sum of the linear part and of
    `jsph_hourglass_energy_geo_jvp`, each pair's primal numbers formed once); elsewhere None,
    the parts. Transposed by the two parts' own transposes (`jsph_hourglass_energy_vjp` in
    (x, F), `jsph_hourglass_energy_geo_vjp` in (X, V))."""
    def pure(x, F, j, X, hg, vol, dx, dF, dX, dvol):
        lin = _hourglass_energy_sums(dx, dF, j, X, hg)
        sums = lambda X, vol: _hourglass_energy_sums(x, F, j, X, _hourglass_weights(X, vol, j, h))
        ref = jax.jvp(sums, (X, vol), (dX, dvol))[1]
        return tuple(a + b for a, b in zip(lin, ref))
    # (x, F, j, X, hg, vol, dx, dF, dX, dvol); the op takes (x, F, j, X, vol, dx, dF, dX, dvol)
    op = native.linear(
        "hourglass_energy_tangent", pure, lambda x, *_: (_like(x), _tensor(x)),
        lin=(6, 7, 8, 9), h=h,
        transpose=(("hourglass_energy_vjp", lambda cts, a: (*cts, *a[2:5])),
                   ("hourglass_energy_geo_vjp", lambda cts, a: (*a[:4], a[5], *cts))),
        call_args=lambda a: (*a[:4], *a[5:]))

    def jvp(primals, tangents, out):
        dx, dF, dX, dvol = (tangents[i] for i in (0, 1, 3, 5))
        if (native.is_zero(dx) and native.is_zero(dF)) or not _geometry_live(primals[0],
                                                                              (dX, dvol)):
            return None
        return tuple(op(*primals, *[native.instantiate(t, primals[i])
                                    for t, i in zip((dx, dF, dX, dvol), (0, 1, 3, 5))]))
    return jvp


def _viscosity_from_sums(mass, A, B, rho, c0, alpha, beta):
    return -mass[:, None] * ((-alpha * c0 / rho) * A + (beta / rho) * B)


def deformation_gradient_and_viscosity(model: Model, x, v, mass, rho, c0, alpha, beta):
    """(F, viscosity force) of `deformation_gradient`(x) and `viscosity_force`(x, v, ...), in one
    pass over the pairs where the packed native loops run: both sums read the neighbour rows of
    x and the kernel slope of the same reference pairs, so the fused loop reads and recomputes
    them once (paper's sphere, one thread: 2.35 + 2.65 ms for the two packed loops apart, 3.22 ms
    fused; results/pair_loops_recompute.json). The pure-JAX path and the portable C++ build run
    the two sums one after the other."""
    pr = model.pairs

    def pure(x, v, m, j, g, dwdr, *, h):
        return (_grad_sum(x, j, g), *_viscosity_sums(x, v, m, j, dwdr, h=h))

    sums = native.kernel(model, "grad_viscosity", pure,
                         lambda x, *_: (_tensor(x), _like(x), _like(x)), h=model.h,
                         native_attrs={"stored": 0},
                         parts=(_viscosity_tangent(model, grad=True),
                                _viscosity_weights_part(model, grad=True)),
                         jvp=_grad_tangent(model.h, True))
    dt = x.dtype
    F, A, B = sums(x, v, mass.astype(dt), pr["j"], pr["g"], pr["dwdr"], model.X.astype(dt),
                   model.volume.astype(dt), model.L.astype(dt))
    return F, _viscosity_from_sums(mass, A, B, rho, c0, alpha, beta)
