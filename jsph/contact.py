"""Contact and adhesion between bodies: pinballs, a Verlet candidate list, Lagrange-multiplier
impulses and cohesive links (Profizi, Combescure & Ogawa 2016, §2.3–2.5, Eqs. (10)–(13);
pinballs after Belytschko & Neal 1991, doi:10.1002/nme.1620310305).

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

Cohesive links (§2.5, Eqs. (11)–(13))
    A pair whose contact impulse is active forms a link of surface S = pi/2 (R_i^2 + R_j^2),
    Eq. (11), and energy G_c S. While active the link bounds the pair's opening velocity from
    above: u <= 0 (no opening over the step), with a pulling multiplier q in [0, sigma_c S dt]
    (Griffith / JKR-like for sigma_c = inf, Dugdale plateau otherwise, Eq. (12): gap_c =
    G_c/sigma_c). One multiplier per pair carries both constraints: P in [-cap, inf) with the
    band -g0/dt <= u <= 0. The link's energy consumption, Eq. (13), is evaluated as the exact work
    of its impulse, dW = q (u_a + u_post)/2 = q (u_post + q w/2), with u_a = u_post + q w the
    opening velocity the link cancels (w = 1/m_i + 1/m_j): the trapezoidal rule of Eq. (13) taken
    in the velocity across the impulse instead of across the time step (the same as Eq. (13) to
    O(dt), equal to it on the first step of a link, and exactly the kinetic energy the link
    removes, so the energy balance closes to round-off). The link breaks when W >= G_c S; at the
    breaking step only the part q' of the multiplier that consumes exactly what is left is
    applied, q' = (u_a - sqrt(u_a^2 - 2 w (G_c S - W)))/w, so energy is conserved to the step and
    the outcome is continuous in G_c. (`adhesion.relaxation`, `jsph.softstick`, smooths the
    stuck count built on this switch; its zero limit is this hard model.)

    Other readings of Eq. (13) (`adhesion.work`): "gap" books 1/2 (Lambda^n + Lambda^{n+1})
    times the actual gap change over the step after the multiplier acted, "predicted" times the
    predicted opening dt u_a. A held rigid link hardly opens, so under "gap" it books almost
    nothing and acts as a weld; what its pull removes from the kinetic energy beyond what it
    booked is kept per link as adhesion_hidden_dissipation, so the energy balance still closes.
    With sigma_c = inf the rigid link encloses no area in Fig. 2: what it consumes under
    "impulse" is the kinetic energy its hold cancels, O(dt) per unit time for a held pair
    (tests/test_cohesive.py measures N F^2 w dt^2 / 2), a discretisation quantity.

    Cohesive laws (`adhesion.law`): "rigid" is the paper's link above. "exponential" is an
    initially rigid law with exponential softening, t = sigma_c exp(-delta_max/delta_c),
    G_c = sigma_c delta_c (Camacho & Ortiz 1996, doi:10.1016/0020-7683(95)00255-3, with the
    exponential softening of Ortiz & Pandolfi 1999, doi:10.1002/(SICI)1097-0207(19990330)44:9
    <1267::AID-NME486>3.0.CO;2-7): the link is held shut by its multiplier while the pull stays
    below S t(delta_max) (the same capped constraint as Dugdale's, so it is stable at any dt) and
    opens with that pull past it; the strength falls as delta_max grows and never recovers (no
    healing); unloading is rigid. Its consumption is the law's exact dissipation,
    S G_c (exp(-x_old) - exp(-x_new)), x = delta_max/delta_c, so a pull-off takes G_c S whatever
    the time step; the link breaks at delta_max = ln(1000) delta_c (all but 1e-3 of G_c S
    consumed). The initially rigid form is chosen over the intrinsic t = e sigma_c (delta/delta_c)
    exp(-delta/delta_c): the intrinsic law's initial stiffness e^2 sigma_c^2 / G_c per unit area
    (about 7e16 Pa/m for sigma_c = 100 MPa, G_c = 1 J/m^2) puts a linked pair's frequency at
    0.4-3 / dt at jsph's time step, which an explicit step cannot run.

    Bonding activation (`adhesion.activation`): a pair's capacity G_c S and strength sigma_c are
    scaled every step by a = 1/(1 + exp(-(phi - threshold)/width)), phi the pair's mean equivalent
    plastic strain or temperature (the paper's "local sticking activation criterion", §5).

    Links are keyed by the particle pair, not by a candidate slot: a table (n_s, Kl) per surface
    particle (the lower index of the pair) of partner, active/broken flags, consumed work W and
    last multiplier Lambda [N], which no rebuild of the candidate list touches. A full table sets
    ERR_LINK_OVERFLOW.

    Re-contact of a broken pair (the paper is silent): by default the pair keeps full
    frictionless contact but never links again. Its cohesive energy G_c S was spent creating the
    two free surfaces; healing would let every rebound of a vibrating interface draw a fresh
    G_c S, so the energy an interface can absorb would grow with the number of touches (dt- and
    resolution-dependent) instead of being the material's G_c per unit area. Tested in
    tests/test_contact.py. `adhesion.relink = true` lets such a pair link again, with fresh
    surfaces (W = 0), when it is pushed back into contact (tests/test_cohesive.py).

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
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import native
from .errors import ERR_CONTACT_OVERFLOW, ERR_CONTACT_SOLVE, ERR_LINK_OVERFLOW, flag_error
from .keys import param, value
from .model import Model, State, masses
from .neighbors import pairs_within
from .scene import SceneError

# A cell grid of at most GRID cells per axis keeps the flat cell key below 2^30 (int32).
GRID = {1: 1 << 30, 2: 1 << 15, 3: 1 << 10}
# A constraint counts in the mass splitting when its pair is this close to touching (in units of
# R_i + R_j) or is linked: the pairs that can take an impulse during the step.
ENGAGE = 0.25
# A final relative residual above this means the iterations failed, not merely stopped early.
SOLVE_FAIL = 1e-2
# The paper's sticking rule (§4.4, Table 3): a particle sticks when more than 1 % of its nodes
# are still linked at the end of the run.
STICK_FRACTION = 0.01


def sticks(stuck_fraction) -> bool:
    """The paper's rule on a stuck fraction (linked impactor nodes / impactor nodes)."""
    return bool(stuck_fraction > STICK_FRACTION)


# ---------------------------------------------------------------------------------------------
# Host side: pinballs, capacities, static options
# ---------------------------------------------------------------------------------------------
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


def activation(model: Model, params, state: State, a_surf, b_surf):
    """Bonding activation of the pairs (a_surf, b_surf) of surface indices (sentinel n_s allowed):
    a = 1 / (1 + exp(-(phi - threshold)/width)), phi the mean over the pair's two ends of the
    equivalent plastic strain or the temperature (the paper's "local sticking activation
    criterion", §5). Smooth, so the bond capacity stays differentiable in the threshold."""
    kind = model.option("adhesion.activation")
    if kind == "none":
        return None
    field = state.terms["sph"]["p" if kind == "plastic_strain" else "T"]
    phi = _pad(field[model.extra["contact_surf"]])
    mean = 0.5 * (phi[a_surf] + phi[b_surf])
    z = (mean - params["adhesion.activation_threshold"]) / params["adhesion.activation_width"]
    return jax.nn.sigmoid(z)


# ---------------------------------------------------------------------------------------------
# Candidate list (traced)
# ---------------------------------------------------------------------------------------------
def build_candidates(model: Model, xs):
    """Candidate pairs of surface particles of different bodies closer than r_c.

    xs: (n_s, d) surface positions [m]. Returns (cand (rows, Kc) int32 partner surface index with
    sentinel n_s, in the row of the lower index (rows = `pair_rows`: only those rows can hold a
    pair, so only they query the grid); need_rows () int32 longest row; need_cells () int32
    busiest cell). Integer work only: no gradient flows through it."""
    xs = jax.lax.stop_gradient(xs)
    ns, d = xs.shape
    rc = model.option("contact.cutoff")
    cc = model.option("contact.cell_capacity")
    kc = model.option("contact.capacity")
    nr = model.option("contact.rows", ns)
    G = GRID[d]
    body = model.extra["contact_body"]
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


# ---------------------------------------------------------------------------------------------
# Sub-state
# ---------------------------------------------------------------------------------------------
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


def initial_work(model: Model) -> dict:
    return {"contact": jnp.zeros((), model.X.dtype)}


# ---------------------------------------------------------------------------------------------
# The contact stage
# ---------------------------------------------------------------------------------------------
def _maybe_rebuild(model: Model, sub: dict, xs, xs_pred, step):
    skin = model.option("contact.skin")
    every = model.option("contact.rebuild_every")
    disp2 = jnp.maximum(jnp.sum((xs - sub["x_build"]) ** 2, axis=1),
                        jnp.sum((xs_pred - sub["x_build"]) ** 2, axis=1))
    need = (jnp.max(disp2) > (0.5 * skin) ** 2) | (step - sub["build_step"] >= every)

    def rebuild(s):
        cand, nr, ncell = build_candidates(model, xs)
        return {**s, "cand": cand, "x_build": jax.lax.stop_gradient(xs), "build_step": step,
                "rebuilds": s["rebuilds"] + 1, "need_rows": nr, "need_cells": ncell}
    return jax.lax.cond(need, rebuild, lambda s: s, sub)


def adhesion_surface(Ra, Rb, dim: int):
    """Adhesion surface of a linked pair, Eq. (11): S = pi/2 (R_a^2 + R_b^2) [m^2] in 3D, i.e. half
    the summed cross-sections of the two pinballs. In 2D plane strain every extensive quantity is
    per unit thickness, so the analogue is half the summed cross-section lengths per unit
    thickness, S = R_a + R_b [m^2/m]; G_c S is then in J/m like the kinetic energy."""
    if dim == 2:
        return Ra + Rb
    return 0.5 * jnp.pi * (Ra**2 + Rb**2)


def link_capacity(model: Model, params, state: State, rows, link_j):
    """Energy E = G_c S a [J] of the link slots (rows (r, 1), link_j (r, Kl) surface indices,
    sentinel n_s -> 0): Eq. (11)'s surface, the activation a of the pair (1 without one)."""
    ns = int(model.extra["contact_surf"].shape[0])
    R = model.extra["contact_radius"]
    S = adhesion_surface(R[rows], _pad(R)[link_j], model.dim)                          # Eq. (11)
    E = param(params, "adhesion.G_c") * S
    if model.has("adhesion"):
        a = activation(model, params, state, jnp.broadcast_to(rows, link_j.shape), link_j)
        E = E if a is None else E * a
    return jnp.where(link_j < ns, E, 0.0).astype(R.dtype)


def _safe_norm(d, valid):
    """|d| of a list of d (N,) component columns, 1 where not `valid`."""
    r2 = sum(c * c for c in d)
    r2s = jnp.where(valid, r2, 1.0)        # double where: no NaN gradient for empty slots
    r = jnp.sqrt(r2s)
    return jnp.where(valid, r, 1.0)


# Per-pair vectors are handled as lists of (N,) component columns: XLA's CPU code for an
# elementwise op followed by a reduction over a trailing axis of size 3 runs about 10x slower than
# the same arithmetic on columns (measured here, as in jsph.sph).
def _cols(a):
    return [a[..., c] for c in range(a.shape[-1])]


def _pad(a, value=0):
    """a with one extra row of `value` appended, so the sentinel index reads it."""
    return jnp.concatenate([a, jnp.full((1,) + a.shape[1:], value, a.dtype)])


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


def _jacobi_tangent(primals, tangents, out, *, iters, accel=False):
    """Tangent of the converged solve of `_jacobi` (its implicit derivative), from its optimality
    conditions instead of its sweeps. At the fixed point each constraint k is in one of three
    states: P_k > 0 (pushing: u_k = ulo_k), P_k < 0 below the cap (pulling: u_k = uhi_k), capped
    (P_k = -cap_k) or free (P_k = 0), with u_k = n_k.(v_a - v_b) of the solved velocities
    vs + ims J^T P. Holding that active set, dP is zero on free constraints, -dcap on capped
    ones, and on the equality set E solves the linear system (J M^-1 J^T)_EE dP_E = dtarget_E -
    (the change of u_E with P held), solved by the same mass-split Jacobi sweeps as the primal
    (`iters` of them, a static trip count: transposable, so reverse mode works through it with
    the primal's early exit); with `accel`, Nesterov's extrapolation on its fixed schedule (no
    restart, so the sweeps stay linear in the right-hand side and transposable). The split weights w, wt and vref only steer the iteration: they
    do not move the fixed point and have no tangent here. Returns the tangents of (vs, P, res,
    sweeps). The warm start P0 only steers the iteration too: no tangent."""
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

    betas = jnp.asarray(_nesterov_betas(iters) if accel else np.zeros(iters), P.dtype)

    def sweep(k, c):
        x, x_prev = c
        y = x + betas[k] * (x - x_prev)
        du = rel_u(_apply(zero_v, ims, y, nrm, a, b), nrm)         # (J M^-1 J^T) y
        return jnp.where(eq, y + (rhs - du) / w, 0.0), x
    dPe = jax.lax.fori_loop(0, iters, sweep, (jnp.zeros_like(P), jnp.zeros_like(P)))[0]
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
        return out, _jacobi_tangent(primals, tangents, out, iters=iters, accel=accel)
    return solve(*arrays)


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
                          jvp=lambda p, t, out: _jacobi_tangent(p, t, out, iters=iters,
                                                                accel=accel))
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


# ---------------------------------------------------------------------------------------------
# Diagnostics and summary
# ---------------------------------------------------------------------------------------------
def rows_to_surface(a, ns: int):
    """A per-row value of the pair tables (rows,) as a per-surface-particle array (n_s,): the
    tables hold the first rows <= n_s surface indices (`pair_rows`), the others get zero."""
    return jnp.zeros(ns, a.dtype).at[:a.shape[0]].set(a)


def stuck_mask(model: Model, sub: dict):
    """(n_s,) bool: surface particle in at least one active link (either end of the pair)."""
    ns = int(model.extra["contact_surf"].shape[0])
    act = sub["link_active"]                                  # (rows, Kl)
    as_row = rows_to_surface(jnp.any(act, axis=1), ns)
    as_partner = jnp.zeros(ns + 1, jnp.int32).at[sub["link_j"]].max(act.astype(jnp.int32))[:ns]
    return as_row | (as_partner > 0)


def observe(model: Model, params, state: State) -> dict:
    """Per-step contact and adhesion diagnostics (scalars):

    contact_residual (relative), contact_iterations, contacts (active contact impulses), links
    (active), stuck_nodes (impactor particles in an active link), adhesion_consumed [J] (sum of W
    over all links ever formed), adhesion_available [J] (sum of G_c S - W over active links),
    adhesion_formed [J] (sum of G_c S over all links ever formed), adhesion_hidden_dissipation [J]
    (kinetic energy the links' pulls removed beyond what they booked: 0 for adhesion.work =
    'impulse', the held links' loss for 'gap' / 'predicted'), mean_gap [m] (active links, at
    the end of the step), min_gap [m] (all listed pairs; negative = interpenetration),
    contact_rebuilds."""
    sub = state.terms["contact"]
    body = model.extra["contact_body"]
    stuck = stuck_mask(model, sub) & (body == model.impactor)
    act = sub["link_active"]
    return {"contact_residual": sub["residual"], "contact_iterations": sub["iterations"],
            "contacts": sub["n_contacts"], "links": jnp.sum(act).astype(jnp.int32),
            "stuck_nodes": jnp.sum(stuck).astype(jnp.int32),
            "adhesion_consumed": jnp.sum(sub["link_W"]),
            "adhesion_available": jnp.sum(jnp.where(act, sub["link_E"] - sub["link_W"], 0.0)),
            "adhesion_formed": jnp.sum(sub["link_E"]),
            "adhesion_hidden_dissipation": jnp.sum(sub["link_hidden"]),
            "mean_gap": sub["mean_gap"], "min_gap": sub["min_gap"],
            "contact_rebuilds": sub["rebuilds"]}


def summarize(sim, params, state: State, series: dict) -> dict:
    """Sticking and energy fields (§3.3, §4.4): stuck_nodes (the per-record count of impactor nodes
    in an active link) at the record times stuck_nodes_t [s], so that the stuck share can be read
    at any end time; stuck_nodes_end and stuck_nodes_max (its last and largest values);
    stuck_fraction (stuck_nodes_end / impactor nodes) and sticks (stuck_fraction > 1 %: §4.4's
    1 % read as a share of the impactor's nodes); stuck_fraction_of_max (stuck_nodes_end /
    stuck_nodes_max) and sticks_paper (stuck_fraction_of_max > 1 %: §4.4's rule read as "more
    than 1 % of the most nodes ever stuck are still stuck at the end", the reading under which
    Table 3's percentages fit the impactor's surface); adhesion energies [J] and the consumed
    fraction of the energy of every link that formed, plus solver and capacity figures."""
    model = sim.model
    n_imp = int(np.sum(np.asarray(model.body) == model.impactor)) if model.impactor >= 0 else 0
    stuck = np.asarray(series["stuck_nodes"])
    s_end = float(stuck[-1]) if len(stuck) else 0.0
    s_max = float(stuck.max()) if len(stuck) else 0.0
    consumed = float(np.asarray(series["adhesion_consumed"])[-1])
    formed = float(np.asarray(series["adhesion_formed"])[-1])
    frac = s_end / n_imp if n_imp else 0.0
    sub = state.terms["contact"]
    of_max = s_end / s_max if s_max > 0 else 0.0
    return {"stuck_nodes": stuck.astype(int).tolist(),
            "stuck_nodes_t": np.asarray(series["t"], float).tolist(),
            "stuck_nodes_end": int(s_end), "stuck_nodes_max": int(s_max),
            "stuck_fraction": frac, "stuck_fraction_of_max": of_max,
            "sticks": bool(frac > 0.01), "sticks_paper": bool(of_max > 0.01),
            "adhesion_energy_consumed": consumed,
            "adhesion_energy_available": float(np.asarray(series["adhesion_available"])[-1]),
            "adhesion_energy_formed": formed,
            "adhesion_energy_consumed_fraction": consumed / formed if formed > 0 else 0.0,
            "adhesion_hidden_dissipation": float(np.asarray(series["adhesion_hidden_dissipation"])[-1]),
            "links_active": int(np.asarray(series["links"])[-1]),
            "mean_gap": float(np.asarray(series["mean_gap"])[-1]),
            "min_gap_over_spacing": float(np.min(np.asarray(series["min_gap"]))) / model.spacing,
            "contact_residual_max": float(np.max(np.asarray(series["contact_residual"]))),
            "contact_iterations_max": int(np.max(np.asarray(series["contact_iterations"]))),
            "contact_iterations_mean": float(np.mean(np.asarray(series["contact_iterations"]))),
            "contact_unconverged_steps": int(sub["unconverged"]),
            "contact_rebuilds": int(sub["rebuilds"]),
            "contact_capacity": model.option("contact.capacity"),
            "contact_capacity_needed": int(sub["need_rows"]),
            "contact_active_capacity": model.option("contact.active_capacity"),
            "contact_active_needed": int(sub["need_active"]),
            "link_capacity": model.option("adhesion.capacity"),
            "link_capacity_needed": int(sub["need_links"])}


def describe_overflow(model: Model, state: State) -> str:
    """Host message naming the capacities a contact overflow needs."""
    sub = state.terms["contact"]
    out = []
    if int(state.error) & ERR_CONTACT_OVERFLOW:
        nr, nc = int(sub["need_rows"]), int(sub["need_cells"])
        if nr > model.option("contact.capacity"):
            out.append(f"contact candidate list needs {nr} slots per surface particle, has "
                       f"{model.option('contact.capacity')}: set contact.capacity >= {_ceil4(1.25 * nr)}")
        if nc > model.option("contact.cell_capacity"):
            out.append(f"contact cell grid needs {nc} particles per cell, has "
                       f"{model.option('contact.cell_capacity')}: set contact.cell_capacity >= {_ceil4(1.25 * nc)}")
        na = int(sub["need_active"])
        if na > model.option("contact.active_capacity"):
            out.append(f"{na} engaged contact constraints in one step, capacity "
                       f"{model.option('contact.active_capacity')}: set contact.active_capacity >= "
                       f"{_ceil4(1.25 * na)}")
    if int(state.error) & ERR_LINK_OVERFLOW:
        nl = int(sub["need_links"])
        out.append(f"adhesion link table needs {nl} links per surface particle, has "
                   f"{model.option('adhesion.capacity')}: set adhesion.capacity >= {_ceil4(1.25 * nl)}")
    return "; ".join(out)
