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

from ..core import neighbors
# re-exported: model.ERR_*, model.SingularReference, model.flag_error
from ..core.errors import (ERR_CONTACT_OVERFLOW, ERR_CONTACT_SOLVE, ERR_DET_F, ERR_DISTORTION,
                           ERR_ENERGY, ERR_LINK_OVERFLOW, ERR_NONFINITE, ERR_REFERENCE,
                           ERROR_NAMES, ErrorBit, SingularReference, flag_error)
from ..core.geometry import ParticleSet
from ..native import resolve as resolve_kernels
from .reference import host_cast, pair_arrays, reference_arrays, reference_fields


def _pytree(cls, meta):
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f for f in fields if f not in meta], meta_fields=list(meta))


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
    L: Any                         # (n, dim, dim) gradient correction, L_i = B_i^{-T}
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


def masses(model: Model, params):
    """Particle masses (n,) [kg]: rho * V, or the scene's explicit masses (point-mass scenes)."""
    if "mass" in model.extra:
        return model.extra["mass"]
    if "volume0" in model.extra:    # re-referenced bodies: model.volume is the current volume
        return params["material.rho"] * model.extra["volume0"]
    return params["material.rho"] * model.volume


def with_option(model: Model, key: str, value) -> Model:
    """The same model with one static option set (options are part of the compile key, so the
    step is traced anew), e.g. with_option(model, "kernels", "native")."""
    return dataclasses.replace(model, options=tuple(sorted({**dict(model.options),
                                                            key: value}.items())))


def with_capacity(model: Model, K: int) -> Model:
    """The same model with K >= model.capacity neighbour slots: the new slots are empty (sentinel
    n / the particle itself in the pair loops, zero weights), so every sum is unchanged. Used to
    give the members of a vmapped sweep one capacity after one member's reference update needed
    more (jsph.runs.sweep)."""
    k0 = model.capacity
    if K == k0:
        return model
    if K < k0:
        raise ValueError(f"with_capacity: {K} slots < the model's {k0}")
    e = K - k0
    rows = lambda a, fill: jnp.concatenate([a, jnp.full(a.shape[:1] + (e,) + a.shape[2:], fill,
                                                         a.dtype)], axis=1)
    changes = dict(nbr=rows(model.nbr, model.n), nbr_mask=rows(model.nbr_mask, False))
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
        options["kernels"] = resolve_kernels(options.get("kernels", "auto"))
    if "sph" in terms:
        ref = reference_fields(ps.x, ps.volume, ps.body, h, capacity, dtype,
                               native=options.get("kernels") == "native")
    else:   # point-mass scenes: no SPH neighbours at all
        d = ps.dim
        nl = neighbors.NeighborList(idx=np.zeros((ps.n, 0), np.int32),
                                    mask=np.zeros((ps.n, 0), bool), cutoff=0.0, max_count=0)
        gw, wref, dwdr = np.zeros((ps.n, 0, d)), np.zeros((ps.n, 0)), np.zeros((ps.n, 0))
        L = np.broadcast_to(np.eye(d), (ps.n, d, d))
        ref = dict(nbr=jnp.asarray(nl.idx), nbr_mask=jnp.asarray(nl.mask), L=f(L),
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
