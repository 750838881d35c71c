"""The contact stage of the step: candidate list, pair geometry, warm-started solve, link
creation, work (Eq. (13)) and breaking, impulses applied to v^{n+1/2}; and the term's
initial sub-state and work.

Energy bookkeeping: state.work["contact"] accumulates the work of all impulses J in the
leapfrog energy identity, J.(v^{n+1/2} + v^{n-1/2})/2 (exact kinetic-energy change for free
particles; zero for a particle held at rest against a steady force), so
`diagnostics.total_energy` closes. The adhesion energy consumed (sum of W, the paper's measure)
is reported separately: for a link held shut under a steady load, Eq. (13) consumes energy at a
rate O(dt) (the multiplier cancels the opening the kicks predict every step) that the leapfrog
identity does not see as lost; this is the paper's model and vanishes as dt -> 0.

Complexity per step: O(n_s) for the skin test, O(rows (Kc + Kl)) for the pair geometry,
O(engaged) per solver sweep, and at a rebuild O(n_s log n_s + rows 3^d C). Only the two O(n) copies in and out
(x, v at the surface particles) touch the whole model: the pair geometry gathers from (n_s + 1)-row
tables and the sweeps update an (n_s, d) velocity.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ... import native
from ...core.errors import ERR_CONTACT_OVERFLOW, ERR_CONTACT_SOLVE, ERR_LINK_OVERFLOW, flag_error
from ...core.keys import param
from ..model import Model, State
from .candidates import _maybe_rebuild, build_candidates
from .links import activation, adhesion_surface, link_capacity
from .pinballs import X_BREAK
from .solve import (_apply, _jacobi_implicit, _jacobi_tangent, _pad, _pair_key, _warm_init,
                    mass_split, warm_start)


# A constraint counts in the mass splitting when its pair is this close to touching (in units of
# R_i + R_j) or is linked: the pairs that can take an impulse during the step.
ENGAGE = 0.25
# A final relative residual above this means the iterations failed, not merely stopped early.
SOLVE_FAIL = 1e-2


def initial_substate(model: Model, params) -> dict:
    """Candidate list at the reference positions, empty link table (or the scene's t = 0 links).

    Shapes (rows = `pair_rows`, the surface indices that can hold a pair): cand (rows, Kc) int32;
    x_build (n_s, d) [m]; link_j (rows, Kl) int32 (sentinel n_s); link_active, link_broken
    (rows, Kl) bool; link_W [J], link_lam [N], link_E [J] (rows, Kl)."""
    surf = model.extra["contact_surf"]
    ns = int(surf.shape[0])
    kl = model.option("adhesion.capacity")
    nr = model.option("contact.rows", ns)
    dtype = model.X.dtype
    xs = model.X[surf]
    cand, need_rows, need_cells = build_candidates(model, xs)
    link_j = np.full((nr, kl), ns, np.int32)
    links0 = model.extra.get("contact_links0", np.zeros((0, 2), np.int32))
    if links0.shape[0]:     # host data (point-mass scenes, whose init closes over the model)
        links0 = np.asarray(links0)
        pos = {int(p): k for k, p in enumerate(np.asarray(surf))}
        fill = np.zeros(nr, int)
        for a, b in links0:
            ra, rb = sorted((pos[int(a)], pos[int(b)]))
            link_j[ra, fill[ra]] = rb
            fill[ra] += 1
    link_j = jnp.asarray(link_j)
    used = link_j < ns
    R = model.extra["contact_radius"]
    Rp = jnp.concatenate([R, jnp.zeros(1, R.dtype)])
    S = adhesion_surface(R[:nr, None], Rp[link_j], model.dim)                        # Eq. (11)
    E = jnp.where(used, param(params, "adhesion.G_c") * S, 0.0).astype(dtype)
    z = jnp.zeros((nr, kl), dtype)
    return {"cand": cand, "x_build": xs, "build_step": jnp.zeros((), jnp.int32),
            "rebuilds": jnp.zeros((), jnp.int32), "need_rows": need_rows, "need_cells": need_cells,
            "need_links": jnp.sum(used, axis=1).max().astype(jnp.int32),
            "need_active": jnp.zeros((), jnp.int32),
            "link_j": link_j, "link_active": used, "link_broken": jnp.zeros((nr, kl), bool),
            "link_W": z, "link_lam": z, "link_E": E, "link_dmax": z, "link_hidden": z,
            "residual": jnp.zeros((), dtype), "iterations": jnp.zeros((), jnp.int32),
            "unconverged": jnp.zeros((), jnp.int32),
            **_warm_init(model, dtype),
            "n_contacts": jnp.zeros((), jnp.int32),
            "min_gap": jnp.full((), jnp.inf, dtype), "mean_gap": jnp.zeros((), dtype)}


def initial_work(model: Model) -> dict:
    return {"contact": jnp.zeros((), model.X.dtype)}


def _safe_norm(d, valid):
    """|d| of a list of d (N,) component columns, 1 where not `valid`."""
    r2 = sum(c * c for c in d)
    r2s = jnp.where(valid, r2, 1.0)        # double where: no NaN gradient for empty slots
    r = jnp.sqrt(r2s)
    return jnp.where(valid, r, 1.0)


def contact_stage(model: Model, params, state: State, v_half, m):
    """Correct v_half (n, d) [m/s] by the contact and link impulses of this step; update the
    candidate list, the link table, the diagnostics and state.work["contact"]."""
    dt = params["run.dt"]
    sub = dict(state.terms["contact"])
    surf = model.extra["contact_surf"]
    R = model.extra["contact_radius"]
    ns = int(surf.shape[0])
    n, d = model.n, model.dim
    kc = model.option("contact.capacity")
    kl = model.option("adhesion.capacity")
    nr = model.option("contact.rows", ns)     # rows of the pair tables (`pair_rows`)
    adhesion = model.has("adhesion")
    dtype = v_half.dtype

    # Everything below works on the n_s surface particles (a pair's ends are surface indices,
    # sentinel n_s): gathers read (n_s + 1)-row tables that stay in cache and the solver sweeps
    # update an (n_s, d) velocity, instead of (n + 1)-row arrays of the whole model.
    xs = state.x[surf]
    vs = v_half[surf]
    sub = _maybe_rebuild(model, sub, xs, xs + dt * vs, state.step)
    cand, link_j = sub["cand"], sub["link_j"]
    active, broken = sub["link_active"], sub["link_broken"]
    used = link_j < ns
    # A listed pair with a link entry is handled by its link slot (one multiplier per pair).
    has_link = jnp.any((cand[:, :, None] == link_j[:, None, :]) & used[:, None, :], axis=2)
    c_valid = (cand < ns) & ~has_link

    # One constraint per slot: candidate slots first, then link slots. Row end A = the row's
    # surface particle (a broadcast, no gather), partner end B = part (surface index).
    K = kc + kl
    row = jnp.broadcast_to(jnp.arange(nr)[:, None], (nr, K)).ravel()
    part = jnp.concatenate([cand, link_j], axis=1).ravel()
    valid = jnp.concatenate([c_valid, used], axis=1).ravel()
    linked = jnp.concatenate([jnp.zeros_like(c_valid), active], axis=1).ravel()
    Rp = _pad(R)
    Ra, Rb = jnp.broadcast_to(R[:nr, None], (nr, K)).ravel(), Rp[part]
    at_rows = lambda col: jnp.broadcast_to(col[:nr, None], (nr, K)).ravel()  # value at end A

    def ends_diff(a):
        """a_A - a_B of every slot, as d component columns, for a surface field a (ns, d)."""
        ap = _pad(a)
        return [at_rows(a[:, c]) - ap[:, c][part] for c in range(d)]

    dvec = ends_diff(xs)                                                      # x_A - x_B
    r = _safe_norm(dvec, valid)
    nrm = [jnp.where(valid, dc / r, 0.0) for dc in dvec]
    g0 = jnp.where(valid, r - (Ra + Rb), 0.0)
    im = jnp.where(model.fixed, 0.0, 1.0 / m)
    ims = im[surf]
    imsp = _pad(ims)
    w_true = at_rows(ims) + imsp[part]
    valid = valid & (w_true > 0)
    wt_safe = jnp.where(valid, w_true, 1.0)

    # Band on the relative normal velocity u (opening positive): contact u >= -g0/dt; an active
    # link also u <= 0 (no opening), with a pull of at most cap = sigma_c S dt (Eqs. (11), (12)).
    u_lo = -g0 / dt
    u_hi = jnp.where(linked, jnp.maximum(u_lo, 0.0), jnp.inf)
    S = adhesion_surface(Ra, Rb, model.dim)                                          # Eq. (11)
    sigma_c = jnp.asarray(param(params, "adhesion.sigma_c"), dtype)
    # sigma_c = inf (Griffith) must not meet a zero tangent in a product (inf * 0 = NaN in jvp).
    griffith = jnp.isinf(sigma_c)
    sigma_s = jnp.where(griffith, 1.0, sigma_c)
    law = model.option("adhesion.law", "rigid")
    a_all = activation(model, params, state, row, part) if adhesion else None
    link_cols = lambda a: jnp.concatenate([jnp.zeros((nr, kc), a.dtype), a], axis=1).ravel()
    if law == "exponential":
        # Initially rigid law with exponential softening: the link holds the pair shut while its
        # pull stays below S t(delta_max), t = sigma_c exp(-delta_max / delta_c), G_c = sigma_c
        # delta_c; past it the gap opens with that pull. The strength only falls as delta_max grows
        # (irreversible); unloading is rigid (a held link stores and dissipates nothing).
        delta_c = params["adhesion.G_c"] / sigma_s
        t_cap = sigma_s * jnp.exp(-link_cols(sub["link_dmax"]) / delta_c)
    else:
        t_cap = sigma_s                                          # Dugdale plateau, Eq. (12)
    if a_all is not None:
        t_cap = t_cap * a_all
    cap = jnp.where(linked, jnp.where(griffith, jnp.inf, t_cap * S * dt), 0.0)

    # Only the engaged constraints (near touching, or linked) can take an impulse this step: a
    # pair a quarter pinball apart cannot close in one step at CFL <= 1 and impact speeds << c_L
    # (checked below). They are compacted into a fixed-capacity list, so the iterations cost
    # O(engaged), not O(n_s Kc).
    engaged = valid & ((g0 < ENGAGE * (Ra + Rb)) | linked)
    nc_all = engaged.shape[0]
    ka = model.option("contact.active_capacity")
    n_eng = jnp.sum(engaged).astype(jnp.int32)
    sel = jnp.nonzero(engaged, size=ka, fill_value=nc_all)[0]
    ok = sel < nc_all
    selc = jnp.minimum(sel, nc_all - 1)
    a = jnp.where(ok, row[selc], ns)
    b = jnp.where(ok, part[selc], ns)
    nrm_k = jnp.where(ok[:, None], jnp.stack([c[selc] for c in nrm], axis=-1), 0.0)   # (ka, d)
    ulo_k, uhi_k, cap_k = u_lo[selc], u_hi[selc], cap[selc]
    ws_safe, wt_k = mass_split(a, b, ok, ims)

    def rel_u_full(vs):
        return sum(nc * dc for nc, dc in zip(nrm, ends_diff(vs)))

    vref = jnp.maximum(jnp.max(jnp.abs(v_half)), jnp.finfo(dtype).tiny)

    shapes = lambda vs, *rest: (jax.ShapeDtypeStruct(vs.shape, vs.dtype),
                                jax.ShapeDtypeStruct((ka,), vs.dtype),
                                jax.ShapeDtypeStruct((), vs.dtype),
                                jax.ShapeDtypeStruct((), jnp.int32))
    pure = functools.partial(_jacobi_implicit, fixed=model.option("contact.fixed_iterations"))
    iters = int(model.option("contact.iterations"))
    accel = model.option("contact.solver", "jacobi") == "accelerated"
    solve = native.kernel(model, "jacobi", pure, shapes,
                          tol=float(model.option("contact.tolerance")), iters=iters, accel=accel,
                          jvp=lambda p, t, out: _jacobi_tangent(
                              p, t, out, iters=iters, accel=accel, native_sweeps=True,
                              tol=float(model.option("contact.tolerance"))))
    i32 = lambda t: t.astype(jnp.int32)
    key = _pair_key(a, b, ok, ns)
    warm = model.option("contact.warm_start", False)
    P0 = warm_start(sub, key, ok, cap_k) if warm else jnp.zeros_like(ulo_k)
    args = (vs, i32(a), i32(b), nrm_k, ulo_k, uhi_k, cap_k, ws_safe, wt_k, i32(ok), ims, vref, P0)
    vs, Pk, res, it = solve(*args)
    if warm:
        order = jnp.argsort(key)
        sub["warm_key"], sub["warm_P"] = key[order], jax.lax.stop_gradient(Pk[order])
    P = jnp.zeros(nc_all + 1, dtype).at[sel].set(Pk)[:nc_all]
    # A pair left out of the solve that would still interpenetrate is a solver failure.
    u_full = rel_u_full(vs)
    missed = valid & ~engaged & (g0 + dt * u_full < 0.0)

    # ---- links: work of Eq. (13), breaking, creation ----
    P2 = P.reshape(nr, K)
    P_link = P2[:, kc:]
    q = jnp.maximum(-P_link, 0.0) * active
    u_post = u_full.reshape(nr, K)[:, kc:]
    wl = w_true.reshape(nr, K)[:, kc:]
    wl_safe = wt_safe.reshape(nr, K)[:, kc:]
    u_a = u_post + q * wl                    # opening velocity the link's impulse cancels
    rows = jnp.arange(nr)[:, None]
    E_tot = link_capacity(model, params, state, rows, link_j)
    W_old = sub["link_W"]
    left = jnp.maximum(E_tot - W_old, 0.0)
    work_rule = model.option("adhesion.work", "impulse")
    dmax = sub["link_dmax"]
    if law == "exponential" or work_rule == "gap":
        # the link gaps at the end of the step if every impulse solved is applied
        g_pred = (_safe_norm(ends_diff(xs + dt * vs), valid) - (Ra + Rb)).reshape(nr, K)[:, kc:]
    if law == "exponential":
        # Dissipation of the law, exact: S a G_c (exp(-x_old) - exp(-x_new)), x = delta_max / delta_c.
        dmax_new = jnp.where(active, jnp.maximum(dmax, g_pred), dmax)
        scale = E_tot                                          # G_c S a
        dW = jnp.where(active, scale * (jnp.exp(-dmax / delta_c) - jnp.exp(-dmax_new / delta_c)), 0.0)
        brk = active & (dmax_new >= X_BREAK * delta_c)
        q_brk = q                # the pull of the breaking step is the law's own (~1e-3 sigma_c S)
        W_new = W_old + dW
        dmax = dmax_new
    else:
        if work_rule == "impulse":
            # Eq. (13) evaluated across the impulse: the link's impulse q = Lambda dt takes the
            # pair's opening velocity from u_a to u_post, so its work is q (u_a + u_post)/2 =
            # q (u_post + q w/2) (the kinetic energy it removes from the pair within the step; on
            # a link's first step this is exactly 1/2 (Lambda^n + Lambda^{n+1}) dgap with
            # Lambda^n = 0 and dgap = dt u_a).
            dW = q * (u_post + 0.5 * q * wl)
        else:
            # Eq. (13) read literally, 1/2 (Lambda^n + Lambda^{n+1}) dgap, with dgap the
            # predicted opening dt u_a ("predicted") or the actual gap change over the step after
            # the multiplier acted ("gap"). A link consumes only while its gap opens.
            q_old = sub["link_lam"] * dt
            dgap_dt = u_a if work_rule == "predicted" else (g_pred - g0.reshape(nr, K)[:, kc:]) / dt
            dW = jnp.maximum(0.5 * (q_old + q) * dgap_dt, 0.0)
        dW = jnp.where(active, dW, 0.0)
        brk = active & (W_old + dW >= E_tot)
        if work_rule == "impulse":
            # Breaking step: the pull q' in [0, q] that consumes exactly what is left,
            # q' (u_a - q' w/2) = G_c S - W, smallest root (continuous in G_c, energy exact).
            disc = u_a**2 - 2.0 * wl * left
            disc_s = jnp.where(brk & (disc > 0), disc, 1.0)
            q_brk = jnp.where(brk, (u_a - jnp.where(disc > 0, jnp.sqrt(disc_s), 0.0)) / wl_safe, q)
        else:
            # Breaking step: the share of the pull that books exactly what is left.
            q_brk = jnp.where(brk, q * left / jnp.where(dW > 0, dW, 1.0), q)
        q_brk = jnp.clip(q_brk, 0.0, q)      # round-off guard: never pull more than solved
        W_new = jnp.where(brk, E_tot, W_old + dW)
    corr = jnp.concatenate([jnp.zeros((nr, kc), dtype), jnp.where(brk, q - q_brk, 0.0)], axis=1)
    # Give back the unpaid pull. Only solved (engaged) link slots carry a pull, so the correction
    # goes through the compacted list: a scatter of ka entries instead of n_s (Kc + Kl).
    vs = _apply(vs, ims, jnp.where(ok, corr.ravel()[selc], 0.0), nrm_k, a, b)
    # What the applied pull removed from the pair's kinetic energy, q' (u_a - q' w/2), beyond what
    # the link booked: zero for the "impulse" rule, the held link's unbooked loss for the others.
    removed = jnp.where(active, q_brk * (u_a - 0.5 * q_brk * wl), 0.0)
    hidden = sub["link_hidden"] + removed - (W_new - W_old)
    lam = jnp.where(active, q_brk / dt, sub["link_lam"])
    active_new = active & ~brk
    broken_new = broken | brk
    if model.option("adhesion.relink", False):
        # A broken pair back in contact (a pushing impulse in its slot) links again, with fresh
        # surfaces: W, delta_max and Lambda start from zero.
        re = broken & used & (P_link > 0)
        active_new, broken_new = active_new | re, broken_new & ~re
        W_new, lam, dmax = (jnp.where(re, 0.0, W_new), jnp.where(re, 0.0, lam),
                            jnp.where(re, 0.0, dmax))

    n_contacts = jnp.sum((P > 0) & valid).astype(jnp.int32)
    if adhesion:
        # New links: candidate pairs (never linked before) whose contact impulse is active. The
        # r-th new pair of a row takes the row's r-th free link slot: queue the new partners in
        # rank order, then each free slot of rank r < (number of new pairs) reads queue[r].
        new = (P2[:, :kc] > 0) & c_valid
        free = ~used
        r_new = jnp.cumsum(new, axis=1) - 1
        r_free = jnp.cumsum(free, axis=1) - 1
        n_new = jnp.sum(new, axis=1)
        overflow = n_new > jnp.sum(free, axis=1)
        queue = jnp.full((nr, kc + 1), ns, jnp.int32).at[
            rows, jnp.where(new, r_new, kc)].set(cand)[:, :kc]
        put = free & (r_free < n_new[:, None])
        partner = jnp.take_along_axis(queue, jnp.clip(r_free, 0, kc - 1), axis=1)
        link_j = jnp.where(put, partner, link_j).astype(jnp.int32)
        E_tot = jnp.where(put, link_capacity(model, params, state, rows, link_j), E_tot)
        W_new = jnp.where(put, 0.0, W_new)
        lam = jnp.where(put, 0.0, lam)
        dmax = jnp.where(put, 0.0, dmax)
        active_new = active_new | put
        sub["need_links"] = jnp.maximum(sub["need_links"],
                                        jnp.max(jnp.sum(used, axis=1) + n_new).astype(jnp.int32))
        bad_link = jnp.zeros(n, bool).at[surf[:nr]].set(overflow)
        state = flag_error(state, ERR_LINK_OVERFLOW, bad_link)

    # ---- end-of-step gaps (x^{n+1} = x^n + dt v exactly), overflow and solver flags ----
    r_end = _safe_norm(ends_diff(xs + dt * vs), valid)
    g_end = jnp.where(valid, r_end - (Ra + Rb), jnp.inf)
    v = v_half.at[surf].set(vs)              # only surface particles take impulses
    g_link = g_end.reshape(nr, K)[:, kc:]
    n_act = jnp.sum(active_new)
    mean_gap = jnp.sum(jnp.where(active_new, g_link, 0.0)) / jnp.maximum(n_act, 1)

    over_rows = sub["need_rows"] > kc
    over_cells = sub["need_cells"] > model.option("contact.cell_capacity")
    state = flag_error(state, ERR_CONTACT_OVERFLOW,
                       jnp.zeros(n, bool).at[surf[0]].set(over_rows | over_cells))
    over_active = n_eng > ka
    sub["need_active"] = jnp.maximum(sub["need_active"], n_eng)
    state = flag_error(state, ERR_CONTACT_OVERFLOW, jnp.zeros(n, bool).at[surf[0]].set(over_active))
    state = flag_error(state, ERR_CONTACT_SOLVE, jnp.zeros(n, bool).at[surf[0]].set(
        (res > SOLVE_FAIL) | jnp.any(missed)))

    sub.update(link_j=link_j, link_active=active_new, link_broken=broken_new, link_W=W_new,
               link_lam=lam, link_E=E_tot, link_dmax=dmax, link_hidden=hidden, residual=res,
               iterations=it, n_contacts=n_contacts, min_gap=jnp.min(g_end), mean_gap=mean_gap,
               unconverged=sub["unconverged"] + (res >= model.option("contact.tolerance")))
    # Work of all impulses of the stage (contact + adhesion) in the leapfrog energy identity:
    # K^{n+1/2} - K^{n-1/2} = (dt f^n + J) . (v^{n+1/2} + v^{n-1/2})/2, so an impulse J does the
    # work J . (v^{n+1/2} + v^{n-1/2})/2 = J . (x^{n+1} - x^{n-1}) / (2 dt). With no other force
    # this is the exact kinetic-energy change; a particle held at rest against a steady force
    # gets zero (the impulse then only cancels what the kicks added), so total_energy closes.
    v_prev = state.v - 0.5 * dt * state.a                                       # v^{n-1/2}
    J = m[:, None] * (v - v_half)
    dK = 0.5 * jnp.sum(J * (v + v_prev))
    work = {**state.work, "contact": state.work["contact"] + dK}
    state = state.replace(terms={**state.terms, "contact": sub}, work=work)
    return v, state
