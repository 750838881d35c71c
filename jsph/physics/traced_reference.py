"""The reference-configuration update as a traced, differentiable function, for the rollouts
that `jax.jvp` and `jax.vjp` differentiate (`jsph.runs.gradients`, and so `jsph calibrate`).

The host driver updates the reference between compiled chunks (`plasticity.rereference`:
numpy and a k-d tree, outside any trace). A differentiated rollout is one traced program, so
without this module it made no update at all and fitted another model than the scene's (on
the quick sphere the margins at 900 m/s differed in sign). Here the same update runs inside
the scan, right after the step whose distortion passed `numerics.rereference_strain` — the
state the driver's chunk freezes at and updates from — so the rollout follows the driver's
trajectory step for step (tests/test_traced_reference.py) and carries the derivative through
the update:

    X <- x,  V <- V det F,  neighbours within 2h rebuilt,  L_i = B_i^{-T} from (X, V),
    pair weights (g, c, gsum, hg, dwdr) from (X, V, L),  F <- I,  P <- sigma,  Q <- Q F^T / J.

The derivative of X, V, L and the weights with respect to x and F is what a differentiated
rollout needs: dropping it (freezing the reference data) would read dx as an elastic strain of
the new reference, where F = I holds exactly. The neighbour list is integer data with no
derivative; that is exact, as the cubic spline and its slope vanish at 2h, so a pair entering
or leaving the list changes nothing to first order.

The reference data live in the carried state (`state.terms["reference"]`: X, volume, nbr,
nbr_mask, L, pairs) and the step reads them through a Model rebuilt from them each step
(`model_of`). The neighbour search is a cell list over cells of side 2h keyed by integer
coordinates (as the contact candidates' `build_candidates`): sort the keys, scan the 3^d
neighbouring cells, keep the same-body pairs within 2h(1 - 1e-9) in ascending index order
(the host list's order). Capacities are fixed: the row capacity is the model's, the cell
capacity a margin over the initial configuration's busiest cell (`plan`). A row or cell over
capacity sets `ERR_NEIGHBOR_OVERFLOW` and leaves the reference as it was, a degenerate
neighbourhood (|det B| < 1e-8) sets `ERR_REFERENCE`; neither is ever silent.

The kernel data are computed in float64 when JAX's x64 switch is on (as the host update does),
in the run's precision otherwise.
"""
from __future__ import annotations

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..core import kernel, smallmat
from ..core.errors import ERR_DISTORTION, ERR_NEIGHBOR_OVERFLOW, ERR_REFERENCE
from .model import Model, State
from .plasticity import restarted_substate

# The fields of Model that a reference update replaces.
FIELDS = ("X", "volume", "nbr", "nbr_mask", "L", "pairs")
# Cells per axis (the flat key stays below 2^30, int32), as in contact.candidates.GRID.
_GRID = {2: 1 << 15, 3: 1 << 10}


def _cutoff(h: float) -> float:
    # the host list's cutoff (reference._reference_neighbors): the spline vanishes at 2h
    return 2.0 * h * (1.0 - 1e-9)


def plan(model: Model, margin: float = 1.5) -> dict:
    """Static sizes of the traced update, from the model's current (host) configuration: the
    row capacity K (the model's) and the cell capacity C, `margin` times the busiest cell of
    side 2h plus 4 (a solid's particles crowd a cell little: its density changes by a few per
    cent)."""
    X = np.asarray(model.X, np.float64)
    rc = _cutoff(model.h)
    c = np.floor((X - X.min(axis=0)) / rc).astype(np.int64)
    _, counts = np.unique(c, axis=0, return_counts=True)
    return {"capacity": model.capacity,
            "cell_capacity": int(math.ceil(margin * int(counts.max()))) + 4}


def carried(model: Model) -> dict:
    """The reference data of `model` as the carried entry state.terms['reference']."""
    return {k: getattr(model, k) for k in FIELDS}


def model_of(model: Model, ref: dict) -> Model:
    """`model` with the reference data `ref` (traced) in place of its own."""
    return dataclasses.replace(model, **ref)


def neighbor_list(X, body, h: float, capacity: int, cell_capacity: int):
    """(idx (n, K) int32 with sentinel n, mask (n, K), need () longest row, need_cells ()
    busiest cell): the same-body pairs with 0 < |X_i - X_j| < 2h(1 - 1e-9), each row in
    ascending index order, as `core.neighbors.build` lists them. Integer work only."""
    X = jax.lax.stop_gradient(X)
    n, d = X.shape
    rc = _cutoff(h)
    G = _GRID[d]
    lo = jnp.min(X, axis=0) - rc
    c = jnp.clip(jnp.floor((X - lo) / rc), 0, G - 1).astype(jnp.int32)
    strides = jnp.asarray([G**k for k in range(d)], jnp.int32)
    key = c @ strides
    order = jnp.argsort(key).astype(jnp.int32)
    skey = key[order]
    offs = jnp.asarray(list(itertools.product((-1, 0, 1), repeat=d)), jnp.int32)   # (3^d, d)
    t = jnp.arange(cell_capacity)
    bp = jnp.concatenate([body, jnp.full((1,), -1, body.dtype)])
    Xp = jnp.concatenate([X, jnp.zeros((1, d), X.dtype)])
    ii = jnp.arange(n, dtype=jnp.int32)[:, None]

    def one_offset(off):
        # the candidates of every particle in one neighbouring cell: (n, C) indices, n if not
        nc = c + off
        inside = jnp.all((nc >= 0) & (nc < G), axis=-1)
        nkey = jnp.where(inside, nc @ strides, -1)
        start = jnp.searchsorted(skey, nkey, side="left", method="scan_unrolled")
        stop = jnp.searchsorted(skey, nkey, side="right", method="scan_unrolled")
        cnt = jnp.where(inside, stop - start, 0)
        j = order[jnp.clip(start[:, None] + t, 0, n - 1)]
        ok = t[None, :] < cnt[:, None]
        j = jnp.where(ok, j, n)
        r2 = sum((X[:, None, a] - Xp[:, a][j]) ** 2 for a in range(d))
        keep = ok & (j != ii) & (bp[j] == body[:, None]) & (r2 < rc * rc)
        return jnp.where(keep, j, n).astype(jnp.int32), jnp.max(cnt)

    cand, cells = jax.lax.map(one_offset, offs)                    # (3^d, n, C), (3^d,)
    cand = jnp.moveaxis(cand, 0, 1).reshape(n, -1)
    count = jnp.sum(cand < n, axis=1)
    cand = jnp.sort(cand, axis=1)                                  # listed pairs first, by j
    if cand.shape[1] < capacity:
        cand = jnp.pad(cand, ((0, 0), (0, capacity - cand.shape[1])), constant_values=n)
    idx = cand[:, :capacity]
    return idx, idx < n, jnp.max(count).astype(jnp.int32), jnp.max(cells).astype(jnp.int32)


def kernel_data(X, volume, idx, mask, h: float):
    """(L (n, d, d), pairs) of the reference (X, volume) for the list (idx, mask): the traced
    counterparts of `reference._kernel_data` + `reference.pair_arrays` (same formulas, same
    slot-major layout), differentiable in X and volume; and |det B| per particle."""
    n, d = X.shape
    Xp = jnp.concatenate([X, jnp.zeros((1, d), X.dtype)])
    Vp = jnp.concatenate([volume, jnp.zeros((1,), volume.dtype)])
    dX = X[:, None, :] - Xp[idx]                                   # X_i - X_j  (n, K, d)
    r = jnp.sqrt(jnp.where(mask, jnp.sum(dX * dX, axis=-1), 1.0))
    dwdr = jnp.where(mask, kernel.dw_dr(r, h, d), 0.0)
    wref = jnp.where(mask, kernel.w(r, h, d), 0.0)
    gw = (Vp[idx] * dwdr / r)[..., None] * dX                      # V_j dW/dr (X_i - X_j)/r
    B = -jnp.einsum("nka,nkb->nab", dX, gw)                        # sum (X_j - X_i) (x) gw
    det = jnp.abs(smallmat.det(B))
    eye = jnp.eye(d, dtype=X.dtype)
    # a degenerate B (flagged by the caller) is replaced by I so that no NaN enters the trace
    Binv = smallmat.inv(jnp.where((det >= 1e-8)[:, None, None], B, eye))
    L = jnp.swapaxes(Binv, 1, 2)
    jT = jnp.where(mask, idx, jnp.arange(n, dtype=idx.dtype)[:, None]).T          # (K, n)
    maskT = mask.T
    gwT = jnp.where(maskT[..., None], jnp.swapaxes(gw, 0, 1), 0.0)               # (K, n, d)
    g = jnp.einsum("iab,kib->kia", L, gwT)                                       # L_i gw_ij
    c = jnp.einsum("kiab,kib->kia", L[jT], gwT)                                  # L_j gw_ij
    R2 = jnp.where(maskT, jnp.sum((X[jT] - X[None]) ** 2, axis=-1), 1.0)
    hg = jnp.where(maskT, volume[None, :] * volume[jT] * wref.T / R2, 0.0)
    pairs = {"j": jT.astype(jnp.int32), "g": g, "c": c, "gsum": g.sum(axis=0), "hg": hg,
             "dwdr": jnp.where(maskT, dwdr.T, 0.0)}
    return L, pairs, det


def _work_dtype(dtype):
    return jnp.float64 if jax.config.jax_enable_x64 else dtype


def update(model: Model, state: State, sizes: dict) -> State:
    """The reference update of `plasticity.rereference`, traced: `state` (with its reference
    data in terms['reference'] and ERR_DISTORTION set) -> the state relative to the current
    configuration as reference, ERR_DISTORTION cleared. On a row or cell overflow or a
    degenerate neighbourhood the reference and the stress state are kept and ERR_NEIGHBOR_OVERFLOW
    or ERR_REFERENCE is set (with the step and particle), as the host update refuses."""
    dtype = model.X.dtype
    wd = _work_dtype(dtype)
    ref = state.terms["reference"]
    sub = state.terms["sph"]
    F = sub["F"].astype(wd)
    detF = smallmat.det(F)
    X = state.x.astype(wd)
    vol = ref["volume"].astype(wd) * detF
    idx, mask, need, cells = neighbor_list(X, model.body, model.h, sizes["capacity"],
                                           sizes["cell_capacity"])
    L, pairs, det = kernel_data(X, vol, idx, mask, model.h)
    overflow = (need > sizes["capacity"]) | (cells > sizes["cell_capacity"])
    singular = jnp.any(det < 1e-8)
    ok = ~overflow & ~singular
    cast = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
    new_ref = {"X": cast(X), "volume": cast(vol), "nbr": idx.astype(ref["nbr"].dtype),
               "nbr_mask": mask, "L": cast(L),
               "pairs": {k: cast(pairs[k]) for k in ref["pairs"]}}
    new_sub = restarted_substate(sub, F, detF, dtype)
    pick = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)
    terms = dict(state.terms, reference=pick(new_ref, ref), sph=pick(new_sub, sub))
    bad = jnp.where(overflow, int(ERR_NEIGHBOR_OVERFLOW), 0) | jnp.where(
        singular & ~overflow, int(ERR_REFERENCE), 0)
    error = jnp.where(ok, state.error & ~int(ERR_DISTORTION), state.error | bad)
    first = ~ok & (state.err_step < 0)
    where_bad = jnp.where(overflow, -1, jnp.argmin(det)).astype(jnp.int32)
    return state.replace(terms=terms, error=error.astype(state.error.dtype),
                         err_step=jnp.where(ok, -1, jnp.where(first, state.step, state.err_step)),
                         err_index=jnp.where(ok, -1, jnp.where(first, where_bad,
                                                                 state.err_index)))


def make_step(model: Model, base_step):
    """step(params, state) -> state: `base_step(model)` (a `jsph.step.make_step`) on the model
    with the carried reference data, then the traced update where that step flagged
    ERR_DISTORTION (a `lax.cond`: under `vmap` both branches run, the update every step).

    The update is `jax.checkpoint`-ed: reverse mode keeps a cond's residuals for both branches
    at every step, and the update's (the candidate lists, the (n, K, d) pair geometry) are
    larger than the rest of the step's; without the checkpoint a two-level gradient of the
    quick Johnson-Cook sphere compiled to 488 MB of temporaries, with it to 229 MB. The
    backward pass recomputes the update only at the steps that made one."""
    sizes = plan(model)

    def step(params, state: State) -> State:
        m = model_of(model, state.terms["reference"])
        state = base_step(m)(params, state)
        due = (state.error & int(ERR_DISTORTION)) != 0
        return jax.lax.cond(due, jax.checkpoint(lambda s: update(m, s, sizes)), lambda s: s,
                            state)
    return step
