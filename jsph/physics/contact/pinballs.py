"""Host side: pinball radii, capacities and the static contact and adhesion options a
builder puts in the Model.

Pinballs (§2.4)
    Every surface particle i carries a sphere of radius R_i. Automatic rule (contact.pinball_factor
    = 0): R_i = half the distance from i to its nearest particle of the same body, which is s/2 on
    a lattice of nearest-neighbour spacing s, so the pinballs of neighbouring surface particles
    touch. Covering argument: a pinball of radius r can slip between surface pinballs of radius R
    only through an opening whose circumradius c exceeds R + r. The widest openings of an SC or HCP
    surface are square facets, c = s/sqrt(2) = 0.71 s, and triangular facets have c = s/sqrt(3);
    with R = r = s/2, R + r = s > 0.71 s, so no pinball of another body (with the same or a coarser
    spacing) can pass through the surface: it has no holes. `contact.pinball_factor` = f > 0
    overrides the rule with R = f * s.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ...core.keys import SceneError, value
from ...core.neighbors import pairs_within
from .solve import warm_start_possible


def touching_distance(flat: dict, spacing: float) -> float:
    """Centre distance at which two lattice pinballs touch (used by builders to place bodies)."""
    f = value(flat, "contact.pinball_factor")
    return 2.0 * f * spacing if f > 0 else spacing


def pinball_radii(ps, flat: dict) -> np.ndarray:
    """(n,) pinball radius [m] of every particle by the rule in the module docstring."""
    s = ps.spacing
    f = value(flat, "contact.pinball_factor")
    if f > 0:
        return np.full(ps.n, f * s)
    i, j = pairs_within(ps.x, 1.5 * s)
    same = ps.body[i] == ps.body[j]
    i, j = i[same], j[same]
    d = np.linalg.norm(ps.x[i] - ps.x[j], axis=1)
    nearest = np.full(ps.n, s)             # isolated particles fall back to the lattice spacing
    np.minimum.at(nearest, i, d)
    return 0.5 * nearest


def pair_rows(body_s) -> int:
    """Number of leading surface indices that can hold a pair. A pair joins two bodies and is
    stored in the row of its lower surface index, so row i is usable iff a later surface particle
    belongs to another body. With t the last index whose body differs from the last particle's,
    every i <= t is usable (i < t: t or the last particle differs from body[i]; i = t: the last
    one does) and no i > t is: the count is t + 1. Bodies are contiguous (`geometry.concat`), so
    for an impactor listed before its target this is the impactor's surface count, and the
    candidate and link tables and the per-slot work of a step are (rows, K), not (n_s, K). Exact,
    not a capacity: no pair can fall outside."""
    body_s = np.asarray(body_s)
    other = np.nonzero(body_s != body_s[-1])[0] if len(body_s) else np.zeros(0, int)
    return int(other.max()) + 1 if len(other) else 0


def _ceil4(k: float) -> int:
    return max(4, int(math.ceil(k / 4.0)) * 4)


def _setup(ps, flat: dict, radius=None):
    surf = np.nonzero(ps.surface)[0].astype(np.int32)
    R = pinball_radii(ps, flat)[surf] if radius is None else np.broadcast_to(
        np.asarray(radius, np.float64), surf.shape).copy()
    skin = value(flat, "contact.skin") * ps.spacing
    rc = 2.0 * float(R.max()) + skin
    return surf, R, skin, rc


def static_arrays(ps, flat: dict, radius=None, initial_links=()) -> dict:
    """Per-surface-particle static arrays for model.extra.

    contact_surf (n_s,) int32 particle index of each surface particle (ascending);
    contact_radius (n_s,) pinball radius [m]; contact_body (n_s,) int32;
    contact_links0 (k, 2) int32 pairs of *particle* indices linked at t = 0 (point-mass scenes)."""
    surf, R, _, _ = _setup(ps, flat, radius)
    dtype = jnp.result_type(float)
    links0 = np.asarray(initial_links, np.int32).reshape(-1, 2)
    return {"contact_surf": jnp.asarray(surf), "contact_radius": jnp.asarray(R, dtype),
            "contact_body": jnp.asarray(ps.body[surf], jnp.int32),
            "contact_links0": links0}


def static_options(ps, flat: dict, radius=None) -> dict:
    """Static settings (hashed into the compiled step): cutoff, skin, capacities, solver."""
    surf, R, skin, rc = _setup(ps, flat, radius)
    xs, bs = ps.x[surf], ps.body[surf]
    dim = ps.dim
    # Candidate capacity: a surface pressed against another of the same spacing shows about as
    # many of its particles within r_c as a particle sees of its own surface; margin 1.5.
    i, j = pairs_within(xs, rc)
    same = bs[i] == bs[j]
    own = np.bincount(i[same], minlength=len(xs)) if len(xs) else np.zeros(0, int)
    need = int(own.max()) if len(own) else 0
    kc = value(flat, "contact.capacity") or _ceil4(1.5 * need + 4)
    # Cell capacity: two bodies can share a cell; the busiest cell of one body over two grid
    # offsets, doubled, with margin.
    occ = 1
    for shift in (0.0, 0.5):
        for b in np.unique(bs):
            c = np.floor((xs[bs == b] - xs.min(0)) / rc + shift).astype(np.int64)
            _, cnt = np.unique(c, axis=0, return_counts=True)
            occ = max(occ, int(cnt.max()))
    cc = value(flat, "contact.cell_capacity") or _ceil4(2.5 * occ)
    kl = value(flat, "adhesion.capacity") or kc
    return {**adhesion_options(flat), "contact.cutoff": float(rc), "contact.skin": float(skin),
            "contact.rows": pair_rows(bs),
            "contact.capacity": int(kc), "contact.cell_capacity": int(cc),
            "adhesion.capacity": int(kl),
            "contact.rebuild_every": int(value(flat, "contact.rebuild_every")),
            "contact.iterations": int(value(flat, "contact.iterations")),
            "contact.fixed_iterations": bool(value(flat, "contact.fixed_iterations")),
            "contact.active_capacity": int(value(flat, "contact.active_capacity")
                                           or min(len(surf) * (kc + kl), _ceil4(2 * len(surf) + 16))),
            "contact.tolerance": float(value(flat, "contact.tolerance")),
            "contact.solver": str(value(flat, "contact.solver")),
            "contact.warm_start": bool(value(flat, "contact.warm_start"))
            and warm_start_possible(len(surf)),
            "contact.n_surface": int(len(surf))}


# The static adhesion choices (their defaults and allowed values are in keys.py).
ADHESION_CHOICES = ("adhesion.law", "adhesion.work", "adhesion.relink", "adhesion.activation")
# The exponential law's link breaks at delta_max = X_BREAK delta_c, where the traction has fallen to
# exp(-X_BREAK) = 1e-3 sigma_c and all but 1e-3 of G_c S has been consumed.
X_BREAK = math.log(1e3)


def adhesion_options(flat: dict) -> dict:
    """The static adhesion choices with their defaults, checked against each other: the finite
    law needs a finite sigma_c and a positive G_c; `adhesion.work` books the rigid law's Eq. (13)
    (the exponential law books its own exact dissipation); an activation needs its threshold and
    width (`SceneError` naming the key and the allowed values)."""
    out = {k: value(flat, k) for k in ADHESION_CHOICES}
    if not value(flat, "adhesion.enabled"):
        return out
    if out["adhesion.law"] == "exponential":
        sc, gc = value(flat, "adhesion.sigma_c"), value(flat, "adhesion.G_c")
        if not math.isfinite(sc):
            raise SceneError(f"adhesion.sigma_c = {sc!r}: adhesion.law = 'exponential' needs a finite "
                             f"cohesive stress, allowed (0, inf) Pa")
        if not gc > 0:
            raise SceneError(f"adhesion.G_c = {gc!r}: adhesion.law = 'exponential' needs G_c > 0 J/m^2 "
                             f"(delta_c = G_c / sigma_c)")
        if out["adhesion.work"] != "impulse":
            raise SceneError(f"adhesion.work = {out['adhesion.work']!r}: the bookkeeping choice applies "
                             f"to adhesion.law = 'rigid'; the exponential law books its own dissipation "
                             f"(leave adhesion.work at 'impulse')")
    if out["adhesion.activation"] != "none":
        if not value(flat, "material.plastic"):
            raise SceneError(f"adhesion.activation = {out['adhesion.activation']!r} reads the plastic "
                             f"strain or temperature of the Johnson–Cook material: it needs "
                             f"material.plastic = true (or adhesion.activation = 'none')")
        for k in ("adhesion.activation_threshold", "adhesion.activation_width"):
            if k not in flat:
                raise SceneError(f"{k} is missing: adhesion.activation = "
                                 f"{out['adhesion.activation']!r} needs it")
    return out
