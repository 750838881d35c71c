"""The contact solve (Eq. (10)): the warm start from the last step's multipliers, the projected
Jacobi sweeps with mass splitting (plain or accelerated) and their implicit derivative.

Contact (§2.3, Eq. (10))
    On the mid-step velocity v^{n+1/2}, before the drift, each pair gets a normal impulse P along
    n = (x_i - x_j)/|x_i - x_j| (equal and opposite on i and j, so momentum is exact) such that the
    predicted end-of-step gap g0 + dt * u >= 0, g0 = |x_i - x_j| - R_i - R_j, u = n.(v_i - v_j)
    (the relative normal velocity, opening positive). Since |a + b| >= n.(a + b), the true
    end-of-step gap is at least this linear prediction. The impulses are found by a projected
    Jacobi iteration with mass splitting (each particle's inverse mass multiplied by its number
    of engaged constraints, Tonge, Benevolenski & Voroshilov 2012, doi:10.1145/2185520.2185601,
    which makes Jacobi converge), each sweep re-solving every pair exactly with its own impulse
    removed, until the relative residual max|dP| w / v_ref (v_ref = max |v|) falls below
    `contact.tolerance` or after `contact.iterations` sweeps. `contact.solver = "accelerated"`
    (the default) takes each sweep at Nesterov's extrapolated point with gradient restart, and
    `contact.warm_start` starts from the last step's impulses of the same pairs; plain sweeps
    stop at the sweep cap in most steps of the paper's sphere, the accelerated ones converge
    in every step (benchmarks/contact_solve.py). A step that stops above the tolerance is
    counted (`contact_unconverged_steps`). The default `lax.while_loop` stops
    at the tolerance; `contact.fixed_iterations = true` runs a static trip count with the
    converged sweeps frozen. Derivatives do not go through the sweeps: the converged solve is
    differentiated implicitly through its active-set optimality conditions (`_jacobi_tangent`),
    in forward and reverse mode alike. The
    residual and sweep count are in the diagnostics; a residual above 1e-2, or a pair left out
    of the solve that would interpenetrate, sets ERR_CONTACT_SOLVE. Only the engaged pairs
    (closer than R_i + R_j + 0.25 (R_i + R_j), or linked) enter the iterations, compacted into a
    fixed-capacity list (`contact.active_capacity`, overflow -> ERR_CONTACT_OVERFLOW), so a sweep
    costs O(engaged pairs). Holding the gap at zero is perfectly inelastic for point masses: the
    elastic rebound of SPH bodies comes from their elasticity.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ... import native
from ..model import Model


# Warm start of the contact solve: the last step's multipliers, keyed by the unordered pair of
# surface indices (lo (n_s + 1) + hi, int32), sorted by key so a lookup is a binary search. Pairs
# keep their key through candidate-list rebuilds and link creation, where slots move.
_NO_KEY = np.iinfo(np.int32).max


def warm_start_possible(n_surface: int) -> bool:
    """Whether every pair key (n_s + 1)^2 fits an int32 (n_s up to 46,339)."""
    return (n_surface + 1) ** 2 < _NO_KEY


def _warm_init(model: Model, dtype) -> dict:
    ka = model.option("contact.active_capacity")
    return {"warm_key": jnp.full((ka,), _NO_KEY, jnp.int32), "warm_P": jnp.zeros((ka,), dtype)}


def _pair_key(a, b, ok, ns: int):
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    return jnp.where(ok, lo * (ns + 1) + hi, _NO_KEY).astype(jnp.int32)


def warm_start(sub: dict, key, ok, cap_k):
    """(ka,) starting multipliers: the last step's for the same pair, projected on this step's
    bounds (P >= -cap; a pair no longer linked cannot pull), zero for a new pair. No derivative:
    the converged solve does not depend on its starting point."""
    keys, P_old = sub["warm_key"], sub["warm_P"]
    pos = jnp.minimum(jnp.searchsorted(keys, key), keys.shape[0] - 1)
    hit = ok & (keys[pos] == key)
    return jax.lax.stop_gradient(jnp.where(hit, jnp.maximum(P_old[pos], -cap_k), 0.0))


# Per-pair vectors are handled as lists of (N,) component columns: XLA's CPU code for an
# elementwise op followed by a reduction over a trailing axis of size 3 runs about 10x slower than
# the same arithmetic on columns (measured here, as in jsph.physics.sph).
def _cols(a):
    return [a[..., c] for c in range(a.shape[-1])]


def _pad(a, value=0):
    """a with one extra row of `value` appended, so the sentinel index reads it."""
    return jnp.concatenate([a, jnp.full((1,) + a.shape[1:], value, a.dtype)])


def _like(a):
    return jax.ShapeDtypeStruct(a.shape, a.dtype)


def _apply(vs, ims, dP, nrm, i, j):
    """vs + the impulses dP along the normals nrm (k, d) on the pair ends i (+) and j (-); the
    sentinel row n_s takes the empty slots."""
    ns = vs.shape[0]
    f = dP[:, None] * nrm
    dv = (jax.ops.segment_sum(f, i, num_segments=ns + 1)
          - jax.ops.segment_sum(f, j, num_segments=ns + 1))[:ns]
    return vs + ims[:, None] * dv


def mass_split(a, b, ok, ims):
    """(w, wt) (k,) of the compacted constraints: w, the split inverse mass that steers the
    sweeps (each end's inverse mass times its number of engaged constraints, Tonge et al. 2012;
    1 in empty slots), and wt = 1/m_a + 1/m_b, the true one that scales the residual (0 in empty
    slots). a, b (k,) surface indices (sentinel n_s), ok (k,) engaged, ims (n_s,) inverse
    masses."""
    ns = ims.shape[0]
    on = jnp.asarray(ok) > 0
    imsp = _pad(jnp.asarray(ims))
    okf = on.astype(imsp.dtype)
    cnt = jnp.maximum(jax.ops.segment_sum(okf, a, num_segments=ns + 1)
                      + jax.ops.segment_sum(okf, b, num_segments=ns + 1), 1.0)
    w = jnp.where(on, cnt[a] * imsp[a] + cnt[b] * imsp[b], 1.0)
    wt = jnp.where(on, imsp[a] + imsp[b], 0.0)
    return w, wt


def _jacobi(vs, a, b, nrm, ulo, uhi, cap, w, wt, ok, ims, vref, P0, *, tol, iters, fixed,
            accel=False):
    """Projected Jacobi sweeps with mass splitting on the compacted engaged constraints
    (module docstring, "Contact"): each sweep re-solves every constraint k exactly on the same
    velocities vs (n_s, d) with its own impulse removed, u_base = n_k.(v_a - v_b) - P_k w_k, so
    that ulo_k <= u <= uhi_k with a pull of at most cap_k, then applies all changes. The sweeps
    start from the impulses P0 (k,) applied to vs (the warm start; zeros for a cold one): the
    fixed point does not depend on where they start, only the number of sweeps to reach it.
    Stops when max|dP| wt / vref < tol or after `iters` sweeps; `fixed` runs the static trip
    count (frozen after convergence, same result) that reverse-mode AD needs. Returns (vs, P
    (k,), final relative residual, sweeps). The native kernel jsph_jacobi does exactly this.

    `accel` (contact.solver = "accelerated"): the same sweep taken at Nesterov's extrapolated
    point Y = P + beta_k (P - P_prev), beta_k = (t_k - 1)/t_{k+1}, t_{k+1} = (1 + sqrt(1 + 4
    t_k^2))/2, with the gradient restart of O'Donoghue & Candes (2015,
    doi:10.1007/s10208-013-9150-3): t = 1 when sum w dP (P_new - P) < 0, the step against the
    descent direction. A sweep is a projected gradient step of the dual problem with the
    diagonal metric w (the mass split makes diag(w) >= J M^-1 J^T, so the step is a
    majorisation), which the extrapolation turns from rate 1 - 1/kappa into about
    1 - 1/sqrt(kappa); the residual is then max|P_new - Y| wt / vref. The velocities are affine
    in P, so v(Y) = v(P) + beta (v(P) - v(P_prev)) costs no extra gather."""
    okb = ok > 0
    nk = _cols(nrm)

    def rel_u(vs):
        vsp = _pad(vs)
        return sum(nc * (vsp[:, c][a] - vsp[:, c][b]) for c, nc in enumerate(nk))

    def sweep(carry):
        vs, vm, P, Pm, tk, res, it, done = carry
        if accel:
            tn = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * tk * tk))
            beta = (tk - 1.0) / tn
            vy, Y = vs + beta * (vs - vm), P + beta * (P - Pm)
        else:
            tn, vy, Y = tk, vs, P
        u_base = rel_u(vy) - Y * w             # this constraint's own impulse removed
        push = jnp.maximum(ulo - u_base, 0.0) / w
        pull = jnp.minimum(jnp.maximum(u_base - uhi, 0.0) / w, cap)
        P_new = jnp.where(okb, push - pull, Y)
        dP = P_new - Y
        r_now = jnp.max(jnp.abs(dP) * wt) / vref
        vs_new = _apply(vy, ims, dP, nrm, a, b)
        restart = jnp.sum(w * dP * (P_new - P)) < 0.0
        keep = lambda new, old: jnp.where(done, old, new)    # frozen once converged
        return (keep(vs_new, vs), keep(vs, vm), keep(P_new, P), keep(P, Pm),
                keep(jnp.where(restart, 1.0, tn), tk), keep(r_now, res),
                jnp.where(done, it, it + 1), done | (r_now < tol))

    dtype = vs.dtype
    P0 = jnp.where(okb, P0, 0.0).astype(dtype)
    v0 = _apply(vs, ims, P0, nrm, a, b)
    one = jnp.ones((), dtype)
    carry = (v0, v0, P0, P0, one, jnp.zeros((), dtype), jnp.zeros((), jnp.int32),
             jnp.zeros((), bool))
    if fixed:
        # A static trip count: reverse-mode differentiable; sweeps after convergence are no-ops.
        out = jax.lax.fori_loop(0, iters, lambda _, c: sweep(c), carry)
    else:
        # Stop at the tolerance (forward-mode differentiable, the cheap default).
        out = jax.lax.while_loop(lambda c: (c[6] < iters) & ~c[7], sweep, carry)
    vs, _, P, _, _, res, it, _ = out
    return vs, P, res, it


def _nesterov_betas(iters: int) -> np.ndarray:
    """beta_k = (t_k - 1)/t_{k+1} of Nesterov's schedule, t_1 = 1 (numpy, a static table)."""
    t, out = 1.0, []
    for _ in range(iters):
        tn = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
        out.append((t - 1.0) / tn)
        t = tn
    return np.asarray(out)


def _jacobi_tangent(primals, tangents, out, *, iters, tol, accel=False, native_sweeps=False):
    """Tangent of the converged solve of `_jacobi` (its implicit derivative), from its optimality
    conditions instead of its sweeps. At the fixed point each constraint k is in one of three
    states: P_k > 0 (pushing: u_k = ulo_k), P_k < 0 below the cap (pulling: u_k = uhi_k), capped
    (P_k = -cap_k) or free (P_k = 0), with u_k = n_k.(v_a - v_b) of the solved velocities
    vs + ims J^T P. Holding that active set, dP is zero on free constraints, -dcap on capped
    ones, and on the equality set E solves the linear system (J M^-1 J^T)_EE dP_E = dtarget_E -
    (the change of u_E with P held). That system is a `lax.custom_linear_solve` (symmetric: its
    transpose is itself), so reverse mode transposes the solve, not its sweeps, and both modes
    run the sweeps the system needs: the same mass-split Jacobi sweeps as the primal (with
    `accel`, Nesterov's extrapolation on its fixed schedule), in a while loop that stops at the
    primal's relative residual `tol` or after `iters` sweeps. The split weights w, wt and vref
    only steer the iteration: they do not move the fixed point and have no tangent here. Returns
    the tangents of (vs, P, res, sweeps). The warm start P0 only steers the iteration too: no
    tangent.

    `native_sweeps` (the native model's rule): the system is solved by the native solve
    `jsph_jacobi` itself. On E with ulo = uhi = the right-hand side, no cap and zero starting
    velocities, its projected sweep is exactly the linear Jacobi sweep y + (rhs - A y)/w (the
    projection never binds), so one serial native call replaces the while loop of gathers and
    scatters, which was the largest single cost of a forward-mode derivative of an impact
    (benchmarks/gradients.py). It stops at max|dy| wt / vref < tol with vref = max|rhs| min(wt/w)
    over E, at least as strict as the pure loop's max|rhs - A y| < tol max|rhs|."""
    vs, a, b, nrm, ulo, uhi, cap, w, wt, ok, ims, vref, _ = primals
    dvs, _, _, dnrm, dulo, duhi, dcap, _, _, _, dims, _, _ = (
        native.instantiate(t, p) for t, p in zip(tangents, primals))
    vs_out, P = out[0], out[1]
    okb = ok > 0
    nk = lambda nrm: _cols(nrm)

    def rel_u(v, nrm):
        vp = _pad(v)
        return sum(nc * (vp[:, c][a] - vp[:, c][b]) for c, nc in enumerate(nk(nrm)))

    u_base = rel_u(vs_out, nrm) - P * w
    capped = okb & (P < 0) & (jnp.maximum(u_base - uhi, 0.0) / w >= cap)
    push = okb & (P > 0)
    eq = push | (okb & (P < 0) & ~capped)
    dtarget = jnp.where(push, dulo, duhi)
    dP0 = jnp.where(capped, -dcap, 0.0)
    # the change of u_k with the impulses' tangent fixed at dP0 (vs, normals, masses moving)
    post = lambda vs, nrm, ims, P: rel_u(_apply(vs, ims, P, nrm, a, b), nrm)
    _, r0 = jax.jvp(post, (vs, nrm, ims, P), (dvs, dnrm, dims, dP0))
    rhs = jnp.where(eq, dtarget - r0, 0.0)
    zero_v = jnp.zeros_like(vs)
    # (J M^-1 J^T)_EE on E, the identity elsewhere (where the right-hand side and dP are zero):
    # linear and symmetric, the operator of custom_linear_solve.
    def A(y):
        return jnp.where(eq, rel_u(_apply(zero_v, ims, jnp.where(eq, y, 0.0), nrm, a, b), nrm), y)
    betas = jnp.asarray(_nesterov_betas(iters) if accel else np.zeros(iters), P.dtype)

    def sweeps(A, rhs):
        scale = jnp.max(jnp.abs(rhs))

        def go(c):
            return (c[0] < iters) & (c[3] > tol * scale)

        def sweep(c):
            k, x, x_prev, _ = c
            y = x + betas[k] * (x - x_prev)
            r = rhs - A(y)
            return k + 1, jnp.where(eq, y + r / w, 0.0), x, jnp.max(jnp.abs(jnp.where(eq, r, 0.0)))
        z = jnp.zeros_like(rhs)
        return jax.lax.while_loop(go, sweep, (0, z, z, scale))[1]

    def native_solve(A, rhs):
        del A                                  # the native sweeps apply the same operator
        on = eq.astype(jnp.int32)
        ratio = jnp.min(jnp.where(eq, wt / w, jnp.inf))
        vref = jnp.maximum(jnp.max(jnp.abs(rhs)) * jnp.where(jnp.isfinite(ratio), ratio, 1.0),
                           jnp.finfo(rhs.dtype).tiny)
        t = jnp.where(eq, rhs, 0.0)
        shapes = lambda v, *_: (_like(v), _like(rhs), jax.ShapeDtypeStruct((), rhs.dtype),
                                jax.ShapeDtypeStruct((), jnp.int32))
        call = native.ffi._native_call("jacobi", shapes, {"tol": tol, "iters": iters,
                                                          "accel": int(accel)})
        y = call(zero_v, a, b, nrm, t, t, jnp.full_like(t, jnp.inf), w, wt, on, ims,
                 vref.astype(rhs.dtype), jnp.zeros_like(t))[1]
        return jnp.where(eq, y, 0.0)
    dPe = jax.lax.custom_linear_solve(A, rhs, native_solve if native_sweeps else sweeps,
                                      symmetric=True)
    dP = dP0 + dPe
    _, dvs_out = jax.jvp(lambda vs, nrm, ims, P: _apply(vs, ims, P, nrm, a, b),
                         (vs, nrm, ims, P), (dvs, dnrm, dims, dP))
    return dvs_out, dP, jnp.zeros_like(out[2]), np.zeros(out[3].shape, jax.dtypes.float0)


def _jacobi_implicit(*arrays, tol, iters, fixed, accel=False):
    """`_jacobi` with the implicit derivative of `_jacobi_tangent` (the pure-JAX path)."""
    @jax.custom_jvp
    def solve(*arrays):
        return _jacobi(*arrays, tol=tol, iters=iters, fixed=fixed, accel=accel)

    @solve.defjvp
    def _(primals, tangents):
        out = solve(*primals)
        return out, _jacobi_tangent(primals, tangents, out, iters=iters, tol=tol, accel=accel)
    return solve(*arrays)
