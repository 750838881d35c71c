"""The three kinds of data of a simulation: Model (static), Params (differentiable), State (evolving).

- `Model`: what does not change during a run and is never differentiated: counts, which physics
  terms are on (static Python values, hashed into the trace), and the reference-configuration
  arrays (positions, volumes, masses, neighbour lists, kernel gradients, boundary masks). It is a
  pytree whose static fields are metadata, so one compiled step serves every Params value.
- `Params`: a flat ``dict`` from dotted names (``"material.E"``, ``"adhesion.G_c"``, ``"run.dt"``)
  to float scalars. Any leaf can be differentiated with `jax.grad`/`jax.jvp`, swept with `jax.vmap`
  or fitted with optax; the names are the scene-file keys, so a CLI ``--set`` maps onto them 1:1.
- `State`: what evolves: positions, velocities, accelerations, time, step, error bits, the
  per-term sub-states (``state.terms[name]``) and the work done by each non-conservative term
  (``state.work[name]``, J), all float or int arrays.

Units are SI throughout (m, kg, s, Pa, J, K).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import kernel, neighbors
from .geometry import ParticleSet


def _pytree(cls, meta):
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f for f in fields if f not in meta], meta_fields=list(meta))


# Error bits carried in State.error; the host driver turns them into messages.
ERR_NONFINITE = 1        # a position, velocity or stress is NaN/inf
ERR_DET_F = 2            # det F <= 0 (a particle turned inside out)
ERR_CONTACT_OVERFLOW = 4  # contact candidate list needed more slots than it has
ERR_LINK_OVERFLOW = 8    # adhesion link table full
ERR_CONTACT_SOLVE = 16   # contact iterations did not converge
ERR_DISTORTION = 32      # reference configuration too distorted (see plasticity)
ERR_ENERGY = 64          # energy balance diverged (host check, numerics.energy_guard)
ERR_REFERENCE = 128      # a reference update found a degenerate neighbourhood (host check)
ERROR_NAMES = {ERR_NONFINITE: "non-finite value", ERR_DET_F: "det F <= 0 (inverted particle)",
               ERR_CONTACT_OVERFLOW: "contact candidate list overflow",
               ERR_LINK_OVERFLOW: "adhesion link table overflow",
               ERR_CONTACT_SOLVE: "contact solver did not converge",
               ERR_DISTORTION: "excessive distortion of the reference configuration",
               ERR_ENERGY: "energy balance diverged",
               ERR_REFERENCE: "reference update failed: too few neighbours for the kernel-gradient "
                              "correction (the particle has separated from its body)"}


class SingularReference(ValueError):
    """A particle's correction matrix B_i is singular (|det B_i| < 1e-8): it has too few
    neighbours within 2h. `.particle` is its index."""

    def __init__(self, particle: int, neighbours: int):
        self.particle, self.neighbours = int(particle), int(neighbours)
        super().__init__(f"particle {particle} has a singular kernel-gradient correction (too few "
                         f"neighbours: {neighbours}); increase discretization.h_factor")


@dataclasses.dataclass(frozen=True)
class Model:
    # ---- static (metadata: part of the compiled step's identity) ----
    dim: int
    n: int
    h: float                       # smoothing length [m]
    spacing: float                 # lattice spacing [m]
    n_bodies: int
    impactor: int                  # body id whose velocity/sticking is reported (-1: none)
    terms: tuple                   # names of the physics terms that are on, e.g. ("sph", "viscosity")
    options: tuple                 # static options as sorted (key, value) pairs
    # ---- arrays (data: traced, not differentiated) ----
    X: Any                         # (n, dim) reference positions [m]
    volume: Any                    # (n,) reference volume [m^dim]
    body: Any                      # (n,) int32
    fixed: Any                     # (n,) bool, zero-displacement particles (built-in base)
    surface: Any                   # (n,) bool
    sets: Any                      # dict name -> (n,) bool boundary sets
    nbr: Any                       # (n, K) int32 neighbour index, sentinel n
    nbr_mask: Any                  # (n, K) bool
    gw: Any                        # (n, K, dim) V_j * grad W(X_i - X_j) [m^dim / m^(dim+1)*m^dim]
    L: Any                         # (n, dim, dim) gradient correction, L_i = B_i^{-T}
    gw_sum: Any                    # (n, dim) sum_j gw_ij
    w_ref: Any                     # (n, K) W(|X_i - X_j|) reference kernel values
    dwdr_ref: Any                  # (n, K) dW/dr at |X_i - X_j|
    extra: Any                     # dict of per-term static arrays (contact, absorbing, ...)
    pairs: Any = None              # dict of slot-major per-pair arrays (K, n, ...) (sph.pair_arrays)

    def has(self, term: str) -> bool:
        return term in self.terms

    def option(self, key, default=None):
        return dict(self.options).get(key, default)

    @property
    def capacity(self) -> int:
        return int(self.nbr.shape[1])


_pytree(Model, ("dim", "n", "h", "spacing", "n_bodies", "impactor", "terms", "options"))


@dataclasses.dataclass
class State:
    x: Any          # (n, dim) current positions [m]
    v: Any          # (n, dim) velocities at the integer step [m/s]
    a: Any          # (n, dim) accelerations at the integer step [m/s^2]
    t: Any          # () time [s]
    step: Any       # () int32
    error: Any      # () int32 bit set of ERR_*
    err_step: Any   # () int32, first step with an error (-1: none)
    err_index: Any  # () int32, the particle (or pair) that raised it
    terms: Any      # dict term name -> sub-state pytree
    work: Any       # dict term name -> () accumulated work done ON the system [J]

    def replace(self, **kw) -> "State":
        return dataclasses.replace(self, **kw)


_pytree(State, ())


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


def host_cast(a, dtype):
    """jnp array of `dtype` from host data, cast on the host: a float64 array handed to
    jnp.asarray(..., float32) is copied at 8 bytes per entry and converted on the device."""
    return jnp.asarray(np.asarray(a, np.dtype(jnp.dtype(dtype))))


def _reference_neighbors(X, body, h, capacity):
    # The cubic spline vanishes at 2h: a pair at exactly 2h contributes nothing, so cut just inside.
    return neighbors.build(np.asarray(X, np.float64), 2.0 * h * (1.0 - 1e-9), capacity=capacity,
                           groups=np.asarray(body),
                           what="SPH neighbour list (discretization.neighbor_capacity)")


def reference_fields(X, volume, body, h: float, capacity, dtype, native: bool = False) -> dict:
    """The Model fields that follow from a reference configuration (X, volume): nbr, nbr_mask,
    gw, L, gw_sum, w_ref, dwdr_ref and pairs, as jnp arrays of `dtype` (the builder's and the
    reference update's common path). The float64 data comes from `reference_arrays` +
    `sph.pair_arrays` (numpy), or with native=True from the C++ loop `native.reference_data`
    (same formulas, 1e-15 apart; tests/test_native.py), which falls back to numpy where the
    library is unavailable. Raises NeighborOverflowError if `capacity` is too small."""
    from . import native as native_mod
    from .sph import pair_arrays      # sph imports this module
    X = np.asarray(X, np.float64)
    volume = np.asarray(volume, np.float64)
    f = lambda a: host_cast(a, dtype)
    nl = _reference_neighbors(X, body, h, capacity)
    data = native_mod.reference_data(X, volume, nl.idx, h) if native else None
    if data is None:
        gw, L, gws, wref, dwdr = _kernel_data(X, volume, nl, h)
        pairs = pair_arrays(X, nl.idx, nl.mask, gw, L, volume, wref, dwdr, dtype)
        data = {"gw": gw, "L": L, "gw_sum": gws, "w_ref": wref, "dwdr_ref": dwdr}
    else:
        pairs = {k: f(data[k]) for k in ("g", "c", "gsum", "hg", "dwdr")}
        pairs["j"] = jnp.asarray(data["j"])
    out = {k: f(data[k]) for k in ("gw", "L", "gw_sum", "w_ref", "dwdr_ref")}
    out.update(nbr=jnp.asarray(nl.idx), nbr_mask=jnp.asarray(nl.mask), pairs=pairs)
    return out


def with_option(model: Model, key: str, value) -> Model:
    """The same model with one static option set (options are part of the compile key, so the
    step is traced anew), e.g. with_option(model, "kernels", "native")."""
    return dataclasses.replace(model, options=tuple(sorted({**dict(model.options),
                                                            key: value}.items())))


def with_capacity(model: Model, K: int) -> Model:
    """The same model with K >= model.capacity neighbour slots: the new slots are empty (sentinel
    n / the particle itself in the pair loops, zero weights), so every sum is unchanged. Used to
    give the members of a vmapped sweep one capacity after one member's reference update needed
    more (jsph.sweep)."""
    k0 = model.capacity
    if K == k0:
        return model
    if K < k0:
        raise ValueError(f"with_capacity: {K} slots < the model's {k0}")
    e = K - k0
    rows = lambda a, fill: jnp.concatenate([a, jnp.full(a.shape[:1] + (e,) + a.shape[2:], fill,
                                                         a.dtype)], axis=1)
    changes = dict(nbr=rows(model.nbr, model.n), nbr_mask=rows(model.nbr_mask, False),
                   gw=rows(model.gw, 0), w_ref=rows(model.w_ref, 0), dwdr_ref=rows(model.dwdr_ref, 0))
    if model.pairs is not None:
        slots = lambda a, fill: jnp.concatenate([a, jnp.broadcast_to(
            jnp.asarray(fill, a.dtype), (e,) + a.shape[1:])], axis=0)
        pr = dict(model.pairs)
        pr["j"] = slots(pr["j"], jnp.arange(model.n, dtype=pr["j"].dtype))   # empty: itself
        for k in ("g", "c", "hg", "dwdr"):
            pr[k] = slots(pr[k], 0)
        changes["pairs"] = pr
    return dataclasses.replace(model, **changes)


def build_model(ps: ParticleSet, h: float, terms, impactor: int = -1, fixed=None,
                options: dict | None = None, capacity: int | None = None, extra=None,
                dtype=None) -> Model:
    """Assemble a Model from a particle set. `fixed` is an (n,) bool mask of zero-displacement
    particles; `terms` the physics terms to switch on; `extra` per-term static arrays."""
    dtype = dtype or jnp.result_type(float)
    f = (lambda a: jnp.asarray(a, dtype=dtype))
    options = dict(options or {})
    if "sph" in terms or "contact" in terms:    # pair loops and contact solve: native or JAX
        from .native import resolve
        options["kernels"] = resolve(options.get("kernels", "auto"))
    if "sph" in terms:
        ref = reference_fields(ps.x, ps.volume, ps.body, h, capacity, dtype,
                               native=options.get("kernels") == "native")
    else:   # point-mass scenes: no SPH neighbours at all
        from .sph import pair_arrays     # sph imports this module: import here, at build time
        d = ps.dim
        nl = neighbors.NeighborList(idx=np.zeros((ps.n, 0), np.int32),
                                    mask=np.zeros((ps.n, 0), bool), cutoff=0.0, max_count=0)
        gw, wref, dwdr = np.zeros((ps.n, 0, d)), np.zeros((ps.n, 0)), np.zeros((ps.n, 0))
        L, gws = np.broadcast_to(np.eye(d), (ps.n, d, d)), np.zeros((ps.n, d))
        ref = dict(nbr=jnp.asarray(nl.idx), nbr_mask=jnp.asarray(nl.mask), gw=f(gw), L=f(L),
                   gw_sum=f(gws), w_ref=f(wref), dwdr_ref=f(dwdr),
                   pairs=pair_arrays(ps.x, nl.idx, nl.mask, gw, L, ps.volume, wref, dwdr, dtype))
    fixed = np.zeros(ps.n, bool) if fixed is None else np.asarray(fixed, bool)
    return Model(
        dim=ps.dim, n=ps.n, h=float(h), spacing=float(ps.spacing),
        n_bodies=int(ps.body.max()) + 1, impactor=int(impactor), terms=tuple(terms),
        options=tuple(sorted(options.items())),
        X=f(ps.x), volume=f(ps.volume), body=jnp.asarray(ps.body, jnp.int32),
        fixed=jnp.asarray(fixed), surface=jnp.asarray(ps.surface),
        sets={k: jnp.asarray(v) for k, v in ps.sets.items()}, extra=extra or {}, **ref)


def gather(a, idx):
    """a[idx] with the sentinel index n reading a zero row (a padded with one row of zeros)."""
    pad = jnp.zeros((1,) + a.shape[1:], a.dtype)
    return jnp.concatenate([a, pad])[idx]
