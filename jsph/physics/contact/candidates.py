"""The candidate list of contact pairs: a cell-binned Verlet list, rebuilt inside the
jitted step when a surface particle has moved more than skin/2.

Candidates (§2.4)
    Pairs (i, j) of surface particles of different bodies, stored once, in the row of the lower
    surface index: a fixed-capacity (rows, Kc) list (sentinel n_s; rows = `pair_rows`, the
    leading surface indices that can be the lower end of a pair: the impactor's surface
    particles when it is listed first) of all pairs closer than the
    cutoff r_c = 2 R_max + skin. It is rebuilt inside the jitted step when any surface particle
    has moved, at the start or at the predicted end of the step, more than skin/2 since the last
    build (so no pair that is not listed can reach contact: its distance stays above r_c - skin),
    and at least every `contact.rebuild_every` steps. The build bins the particles into cells of
    side r_c keyed by their integer cell coordinates, sorts the keys (O(n_s log n_s)) and scans the
    3^d neighbouring cells with `searchsorted` (O(n_s 3^d C) distance tests, C = cell capacity):
    never O(n_s^2). Cell coordinates are clipped to a grid of G cells per axis; clipping keeps
    neighbouring particles in neighbouring cells, so it can only crowd a cell (overflow, reported),
    never lose a pair. A row or a cell over capacity sets ERR_CONTACT_OVERFLOW and records the
    capacity needed (`describe_error` names it).
"""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp

from ...core.batching import member_cond
from ..model import Model


# A cell grid of at most GRID cells per axis keeps the flat cell key below 2^30 (int32).
GRID = {1: 1 << 30, 2: 1 << 15, 3: 1 << 10}


def build_candidates(model: Model, xs, body=None):
    """Candidate pairs of surface particles of different bodies closer than r_c.

    xs: (n_s, d) surface positions [m]; body: (n_s,) body index of each (the model's by
    default; passed in where the model's arrays are batched, `_maybe_rebuild`). Returns (cand
    (rows, Kc) int32 partner surface index with sentinel n_s, in the row of the lower index (rows = `pair_rows`: only those rows can hold a
    pair, so only they query the grid); need_rows () int32 longest row; need_cells () int32
    busiest cell). Integer work only: no gradient flows through it."""
    xs = jax.lax.stop_gradient(xs)
    ns, d = xs.shape
    rc = model.option("contact.cutoff")
    cc = model.option("contact.cell_capacity")
    kc = model.option("contact.capacity")
    nr = model.option("contact.rows", ns)
    G = GRID[d]
    body = model.extra["contact_body"] if body is None else body
    lo = jnp.min(xs, axis=0) - rc
    c = jnp.clip(jnp.floor((xs - lo) / rc), 0, G - 1).astype(jnp.int32)
    strides = jnp.asarray([G**k for k in range(d)], jnp.int32)
    key = c @ strides
    order = jnp.argsort(key)
    skey = key[order]
    offs = jnp.asarray(list(itertools.product((-1, 0, 1), repeat=d)), jnp.int32)   # (3^d, d)
    nc = c[:nr, None, :] + offs[None]                                                # (nr, 3^d, d)
    inside = jnp.all((nc >= 0) & (nc < G), axis=-1)
    nkey = jnp.where(inside, nc @ strides, -1)
    start = jnp.searchsorted(skey, nkey, side="left", method="scan_unrolled")
    stop = jnp.searchsorted(skey, nkey, side="right", method="scan_unrolled")
    cnt = jnp.where(inside, stop - start, 0)
    t = jnp.arange(cc)
    ok = t[None, None, :] < cnt[..., None]                                          # (nr, 3^d, C)
    j = order[jnp.clip(start[..., None] + t, 0, ns - 1)]
    j = jnp.where(ok, j, ns).reshape(nr, -1)
    ok = ok.reshape(nr, -1)
    i = jnp.arange(nr)[:, None]
    xp = jnp.concatenate([xs, jnp.zeros((1, d), xs.dtype)])
    bp = jnp.concatenate([body, jnp.full((1,), -1, body.dtype)])
    r2 = sum((xs[:nr, None, a] - xp[:, a][j]) ** 2 for a in range(d))        # column-wise
    valid = ok & (j > i) & (bp[j] != body[:nr, None]) & (r2 < rc * rc)
    rank = jnp.cumsum(valid, axis=1) - 1
    slot = jnp.where(valid & (rank < kc), rank, kc)
    cand = jnp.full((nr, kc + 1), ns, jnp.int32).at[i, slot].set(j.astype(jnp.int32))[:, :kc]
    return cand, jnp.max(jnp.sum(valid, axis=1)).astype(jnp.int32), jnp.max(cnt).astype(jnp.int32)


def _maybe_rebuild(model: Model, sub: dict, xs, xs_pred, step):
    skin = model.option("contact.skin")
    every = model.option("contact.rebuild_every")
    disp2 = jnp.maximum(jnp.sum((xs - sub["x_build"]) ** 2, axis=1),
                        jnp.sum((xs_pred - sub["x_build"]) ** 2, axis=1))
    need = (jnp.max(disp2) > (0.5 * skin) ** 2) | (step - sub["build_step"] >= every)

    # The list's own entries go through the branch, nothing with a tangent (member_cond: a
    # sweep member rebuilds when it needs to, not at every step as a vmapped lax.cond would).
    keys = ("cand", "x_build", "build_step", "rebuilds", "need_rows", "need_cells")
    lst = {k: jax.lax.stop_gradient(sub[k]) for k in keys}
    operand = (lst, jax.lax.stop_gradient(xs), step, model.extra["contact_body"])

    def rebuild(o):
        s, xs, step, body = o
        cand, nr, ncell = build_candidates(model, xs, body)
        return {**s, "cand": cand, "x_build": xs, "build_step": step,
                "rebuilds": s["rebuilds"] + 1, "need_rows": nr, "need_cells": ncell}
    return {**sub, **member_cond(need, rebuild, lambda o: o[0], operand)}
