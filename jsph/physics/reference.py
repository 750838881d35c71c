"""Host-side precomputation of the reference configuration (numpy, float64): the neighbour list
within the kernel support, the kernel-gradient correction of the total-Lagrangian formulation
(§2.1) and the slot-major per-pair weights that the pair loops of `jsph.physics.sph` read.

Called by `model.build_model` and by every reference update (`plasticity.rereference`), never
inside the traced step. With native=True the same data comes from the C++ loop
`native.reference_data` (`native_reference.cc`), numpy where the library is unavailable.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..core import kernel, neighbors
from .. import native as native_lib
from ..core.errors import SingularReference


def host_cast(a, dtype):
    """jnp array of `dtype` from host data, cast on the host: a float64 array handed to
    jnp.asarray(..., float32) is copied at 8 bytes per entry and converted on the device."""
    return jnp.asarray(np.asarray(a, np.dtype(jnp.dtype(dtype))))


def reference_arrays(X: np.ndarray, volume: np.ndarray, body: np.ndarray, h: float,
                     capacity: int | None = None):
    """Neighbour list (within support 2h, never across bodies) and the kernel data of the
    total-Lagrangian formulation, all in float64 numpy:

        gw_ij = V_j grad W(X_i - X_j),   B_i = sum_j (X_j - X_i) (x) gw_ij,   L_i = B_i^{-T}

    so that the corrected gradient of any field f is grad f_i = sum_j (f_j - f_i) (x) L_i gw_ij,
    exact for linear fields (the "normalized formulation" of §2.1)."""
    nl = _reference_neighbors(X, body, h, capacity)
    return (nl, *_kernel_data(X, volume, nl, h))


def _kernel_data(X, volume, nl, h):
    """(gw, L, gw_sum, w_ref, dwdr) of `reference_arrays` for a given neighbour list (numpy)."""
    n, dim = X.shape
    Xp = np.concatenate([X, np.zeros((1, dim))])
    Vp = np.concatenate([volume, np.zeros(1)])
    d = X[:, None, :] - Xp[nl.idx]                               # X_i - X_j
    m = nl.mask
    rs = np.where(m, np.sqrt(np.einsum("ika,ika->ik", d, d)), 1.0)
    dwdr = np.where(m, np.asarray(kernel.dw_dr(rs, h, dim)), 0.0)
    wref = np.where(m, np.asarray(kernel.w(rs, h, dim)), 0.0)
    gw = (Vp[nl.idx] * dwdr / rs)[..., None] * d                  # V_j dW/dr (X_i - X_j)/r
    B = -np.matmul(np.swapaxes(d, 1, 2), gw)                      # sum (X_j - X_i) (x) gw
    det = np.linalg.det(B)
    if np.any(np.abs(det) < 1e-8):
        bad = int(np.argmin(np.abs(det)))
        raise SingularReference(bad, int(m[bad].sum()))
    L = np.transpose(np.linalg.inv(B), (0, 2, 1))
    return gw, L, gw.sum(axis=1), wref, dwdr


def _reference_neighbors(X, body, h, capacity):
    # The cubic spline vanishes at 2h: a pair at exactly 2h contributes nothing, so cut just inside.
    return neighbors.build(np.asarray(X, np.float64), 2.0 * h * (1.0 - 1e-9), capacity=capacity,
                           groups=np.asarray(body),
                           what="SPH neighbour list (discretization.neighbor_capacity)")


def reference_fields(X, volume, body, h: float, capacity, dtype, native: bool = False) -> dict:
    """The Model fields that follow from a reference configuration (X, volume): nbr, nbr_mask,
    L and pairs, as jnp arrays of `dtype` (the builder's and the reference update's common path).
    The float64 data comes from `reference_arrays` + `pair_arrays` (numpy), or with native=True
    from the C++ loop `native.reference_data` (same formulas, 1e-15 apart; tests/test_native.py),
    which falls back to numpy where the library is unavailable. Raises NeighborOverflowError if
    `capacity` is too small."""
    X = np.asarray(X, np.float64)
    volume = np.asarray(volume, np.float64)
    f = lambda a: host_cast(a, dtype)
    nl = _reference_neighbors(X, body, h, capacity)
    data = native_lib.reference_data(X, volume, nl.idx, h) if native else None
    if data is None:
        gw, L, gws, wref, dwdr = _kernel_data(X, volume, nl, h)
        pairs = pair_arrays(X, nl.idx, nl.mask, gw, L, volume, wref, dwdr, dtype)
        data = {"L": L}
    else:
        pairs = {k: f(data[k]) for k in ("g", "c", "gsum", "hg", "dwdr")}
        pairs["j"] = jnp.asarray(data["j"])
    # gw, gw_sum, w_ref and dwdr_ref are inputs of pair_arrays only: the step reads `pairs` and L
    out = {"L": f(data["L"])}
    out.update(nbr=jnp.asarray(nl.idx), nbr_mask=jnp.asarray(nl.mask), pairs=pairs)
    return out


def pair_arrays(X, nbr, mask, gw, L, volume, w_ref, dwdr_ref, dtype):
    """Per-pair reference data of the pair loops, slot-major (host numpy in, jnp of `dtype` out):

    - ``j``    (K, n) int32 neighbour index, empty slots -> the particle itself
    - ``g``    (K, n, d) L_i gw_ij   (F_i = sum_j (x_j - x_i) (x) g_ij)                [1/m]
    - ``c``    (K, n, d) L_j gw_ij   (f_i = V_i [P_i sum_j g_ij + sum_j P_j c_ij])      [1/m]
    - ``gsum`` (n, d)    sum_j g_ij                                                 [1/m]
    - ``hg``   (K, n) V_i V_j W_ij / |X_ij|^2, the hourglass pair weight              [m^(d-2)]
    - ``dwdr`` (K, n) dW/dr(|X_ij|), the viscosity pair slope                        [1/m^(d+1)]
    all zero on empty slots."""
    nbr, mask = np.asarray(nbr), np.asarray(mask)
    n, K = nbr.shape
    jT = np.where(mask, nbr, np.arange(n, dtype=np.int32)[:, None]).astype(np.int32).T  # (K, n)
    maskT = mask.T
    gwT = np.where(maskT[..., None], np.transpose(gw, (1, 0, 2)), 0.0)           # (K, n, d)
    L = np.asarray(L, np.float64)
    g = np.einsum("iab,kib->kia", L, gwT)                        # L_i gw_ij
    c = np.empty_like(g)
    for k in range(K):      # L_j gw_ij slot by slot: a (K, n, d, d) gather of L_j is 113 MB here
        c[k] = np.einsum("iab,ib->ia", L[jT[k]], gwT[k])
    vol = np.asarray(volume, np.float64)
    X = np.asarray(X, np.float64)
    R2 = np.where(maskT, np.sum((X[jT] - X[None]) ** 2, axis=-1), 1.0)
    f = lambda a: host_cast(a, dtype)
    return {"j": jnp.asarray(np.ascontiguousarray(jT)), "g": f(g), "c": f(c),
            "gsum": f(g.sum(axis=0)),
            "hg": f(np.where(maskT, vol[None, :] * vol[jT] * np.asarray(w_ref).T / R2, 0.0)),
            "dwdr": f(np.where(maskT, np.asarray(dwdr_ref).T, 0.0))}
