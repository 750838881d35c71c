"""What an impact did: the impactor's motion relative to the substrate beneath it, its spin and
energy split, and the outcome ``"bounce"``, ``"stick"`` or ``"not_separated"``.

An impact scene (the impactor, body ``model.impactor``, moving along -e onto the other bodies, e
the last axis) records per step, besides the per-body energies and momenta of `diagnostics`:

- ``substrate_velocity`` (d,) [m/s]: the mass-weighted velocity of the *substrate patch*, the
  target material directly beneath the impactor (below);
- ``substrate_gap`` [m]: the lowest impactor particle minus the top of the patch's column along e
  (centre to centre; the pinballs touch at one spacing);
- ``impactor_spin`` (3,) [rad/s]: the impactor's angular velocity about its centre of mass,
  omega = I^-1 L with L = sum m (x - c) x (v - v_c) and I = sum m (|r|^2 1 - r r^T) (2D: the
  out-of-plane component L_z / I_z, as (0, 0, omega_z));
- ``impactor_kinetic_rotational`` [J]: 1/2 omega . L, the kinetic energy of that rigid spin.

The substrate patch
    The target particles whose distance from the impactor's axis (the line through its centre of
    mass along e) is at most the impactor's own largest distance from that axis (its footprint),
    and which lie within one kernel support 2h below the top of that column. These are the
    particles the contact impulses push on and whose kernel neighbourhoods contain the contact
    surface: a stuck impactor moves with them, and a rebound is seen relative to them. A
    free-based, absorbing target drifts as a whole after the impact (it takes the impactor's
    momentum), and its surface springs back, so the lab-frame velocity alone says neither whether
    the impactor left the surface nor how fast. Deeper material carries the compressive wave away
    and would dilute the patch's velocity with motion the impactor does not see.

The outcome (`decide`), at the last record, with u = (v_c - v_patch) . e the relative normal
velocity (positive away from the target), `links` the active adhesion links and `contacts` the
active contact impulses:

- ``"bounce"``: no link and no contact impulse at the last record nor at the one before, the
  smallest gap between the bodies larger at the end than at the first record after the last touch
  (or no pair within the contact list's cutoff at all), and u > 0: the bodies move apart with
  nothing holding them;
- ``"stick"``: at least one active link at the end, and either 1/2 M u^2 <= the energy the active
  links can still absorb (sum of G_c S - W over them, Eq. (13): the links can stop what is left of
  the impactor's motion relative to the substrate) or |u| <= STICK_TOLERANCE * v_impact (it moves
  with the substrate). An elastic impactor held by a few rigid links keeps swinging on them
  with |u| of the order of the impact speed, yet is held: the velocity alone cannot say it;
- ``"not_separated"``: anything else (still in contact, still pressing in, links active but the
  impactor still moving relative to the substrate, or a run stopped before the bodies parted).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..core import smallmat
from .model import Model, State, masses

OUTCOMES = ("bounce", "stick", "not_separated")
# |u| / v_impact at or below which a linked impactor counts as moving with the substrate.
STICK_TOLERANCE = 0.02


def _impactor_frame(model: Model, params, state: State):
    """(m, imp, c, v_c, M) of the impactor: masses (n,), mask (n,), centre of mass (d,), its
    velocity (d,) and its mass."""
    m = masses(model, params)
    imp = model.body == model.impactor
    mi = jnp.where(imp, m, 0.0)
    M = jnp.sum(mi)
    c = jnp.sum(mi[:, None] * state.x, axis=0) / M
    vc = jnp.sum(mi[:, None] * state.v, axis=0) / M
    return m, imp, c, vc, M


def substrate_patch(model: Model, x, imp, c):
    """(n,) bool: the substrate patch beneath the impactor (module docstring) and the top of its
    column along the impact axis [m] (-inf where the column is empty). x (n, d) positions [m],
    imp (n,) impactor mask, c (d,) impactor centre of mass. Squared distances only, so no norm
    of a zero vector enters a gradient."""
    r = x - c
    rho2 = jnp.sum(r[:, :-1] ** 2, axis=1)                 # squared distance from the axis
    a2 = jnp.max(jnp.where(imp, rho2, 0.0))               # the footprint, squared
    column = ~imp & (rho2 <= a2)
    z = x[:, -1]
    top = jnp.max(jnp.where(column, z, -jnp.inf))
    return column & (z >= top - 2.0 * model.h), top


def relative_velocity(model: Model, params, state: State):
    """((d,) velocity [m/s] of the impactor's centre of mass relative to the substrate patch, the
    impactor's mass [kg]) of one state, differentiable in the velocities (the patch itself is a
    set of particles: no derivative through it)."""
    m, imp, c, vc, M = _impactor_frame(model, params, state)
    patch, _ = substrate_patch(model, state.x, imp, c)
    w = jnp.where(patch, m, 0.0)
    W = jnp.sum(w)
    v_sub = jnp.where(W > 0, jnp.sum(w[:, None] * state.v, axis=0) / jnp.where(W > 0, W, 1.0), 0.0)
    return vc - v_sub, M


def sticking_margin(model: Model, params, state: State):
    """Signed, continuous sticking margin (dimensionless) of a finished impact, the smooth
    counterpart of the "stick" test of `decide`:

        margin = log(B + eps) - log(R + eps)

    B [J]: bond reserve, sum over active links of G_c S - W (what the links can still absorb,
    Eq. (13)); R [J]: rebound energy 1/2 M max(u, 0)^2, u the impactor's normal velocity relative
    to the substrate patch (positive away); eps = 1e-6 of the impact energy 1/2 M v^2. Positive:
    the links can absorb more than the impactor carries away; negative: it leaves. It does not
    saturate on either side: a bounced impactor (B = 0) keeps the derivative of its rebound
    energy, a held one (R = 0) that of its reserve. Returns (margin, B, R)."""
    sub = state.terms["contact"]
    act = sub["link_active"]
    B = jnp.sum(jnp.where(act, sub["link_E"] - sub["link_W"], 0.0))
    u, M = relative_velocity(model, params, state)
    R = 0.5 * M * jnp.maximum(u[-1], 0.0) ** 2
    eps = 1e-6 * 0.5 * M * params["impact.velocity"] ** 2
    return jnp.log(B + eps) - jnp.log(R + eps), B, R


# One program for the summary's margin: op by op its few dozen reductions each compile alone.
_sticking_margin_compiled = jax.jit(sticking_margin)


def observe(model: Model, params, state: State) -> dict:
    """Per-step impact diagnostics (module docstring): substrate_velocity (d,), substrate_gap,
    impactor_spin (3,), impactor_kinetic_rotational. O(n) reductions."""
    m, imp, c, vc, M = _impactor_frame(model, params, state)
    patch, top = substrate_patch(model, state.x, imp, c)
    w = jnp.where(patch, m, 0.0)
    W = jnp.sum(w)
    v_sub = jnp.where(W > 0, jnp.sum(w[:, None] * state.v, axis=0) / jnp.where(W > 0, W, 1.0), 0.0)
    low = jnp.min(jnp.where(imp, state.x[:, -1], jnp.inf))
    gap = jnp.where(jnp.isfinite(top), low - top, jnp.inf)
    mi = jnp.where(imp, m, 0.0)
    r = jnp.where(imp[:, None], state.x - c, 0.0)
    u = jnp.where(imp[:, None], state.v - vc, 0.0)
    if model.dim == 3:
        L = jnp.sum(mi[:, None] * jnp.cross(r, u), axis=0)
        r2 = jnp.sum(r**2, axis=1)
        inertia = (jnp.sum(mi * r2) * jnp.eye(3, dtype=r.dtype)
                   - jnp.einsum("n,ni,nj->ij", mi, r, r))
        omega = smallmat.solve(inertia, L)
        e_rot = 0.5 * jnp.dot(omega, L)
    else:
        Lz = jnp.sum(mi * (r[:, 0] * u[:, 1] - r[:, 1] * u[:, 0]))
        Iz = jnp.sum(mi * jnp.sum(r**2, axis=1))
        wz = Lz / Iz
        omega = jnp.stack([jnp.zeros_like(wz), jnp.zeros_like(wz), wz])
        e_rot = 0.5 * wz * Lz
    return {"substrate_velocity": v_sub, "substrate_gap": gap, "impactor_spin": omega,
            "impactor_kinetic_rotational": e_rot}


def gap_opening(min_gap, touching) -> bool:
    """True when the bodies move apart: no touch (contact impulse or link) at the last two
    records, and the smallest gap at the end larger than at the first record after the last
    touch (inf at the end: no pair is even listed). min_gap, touching: (T,) per record."""
    g = np.asarray(min_gap, float)
    t = np.asarray(touching, bool)
    if len(g) < 2 or t[-1] or t[-2]:
        return False
    hit = np.flatnonzero(t)
    k = int(hit[-1]) + 1 if len(hit) else 0
    if np.isinf(g[-1]) and g[-1] > 0:
        return True
    return bool(g[-1] > g[k])


def decide(u_rel: float, links_end: int, opening: bool, v_impact: float, mass: float = 0.0,
           available: float = 0.0) -> str:
    """The outcome (module docstring) from the relative normal velocity u_rel [m/s] (positive
    away), the active links at the end, whether the gap is opening, the impact speed [m/s], the
    impactor's mass [kg] and the energy its active links can still absorb [J]."""
    if links_end > 0:
        held = 0.5 * mass * u_rel**2 <= available or abs(u_rel) <= STICK_TOLERANCE * abs(v_impact)
        return "stick" if held else "not_separated"
    if opening and u_rel > 0.0:
        return "bounce"
    return "not_separated"


def crater_depth(model: Model, x, imp) -> float:
    """Crater depth [m] of the final positions x (n, d) (numpy): the top of the undisturbed
    target surface minus the top of the target on the impactor's axis. The undisturbed surface
    is the highest target particle in the far ring, 0.75 to 0.95 of the target's smallest
    half-width from the axis (beyond the crater and its rim, inside the side boundaries); the
    axis column holds the target particles within one spacing of it. Both tops are taken at the
    same time, so the drift of a free-based target cancels. The axis is the impactor's centre of
    mass along e. nan where the target's half-width is not beyond the axis column or either
    set is empty."""
    x = np.asarray(x, float)
    tgt = ~np.asarray(imp, bool)
    c = x[np.asarray(imp, bool)].mean(axis=0)
    rho = np.sqrt(np.sum((x[:, :-1] - c[:-1]) ** 2, axis=1))
    xt = x[tgt]
    half = np.min(0.5 * (xt[:, :-1].max(axis=0) - xt[:, :-1].min(axis=0)))
    ring = tgt & (rho >= 0.75 * half) & (rho <= 0.95 * half)
    axis = tgt & (rho <= model.spacing)
    if 0.75 * half <= model.spacing or not ring.any() or not axis.any():
        return float("nan")
    return float(x[ring, -1].max() - x[axis, -1].max())


def summarize(sim, params, state: State, series: dict) -> dict:
    """Summary fields of an impact (the last record is the final state):

    rebound_vector (d,) lab-frame centre-of-mass velocity of the impactor [m/s];
    rebound_vector_relative (d,) the same minus the substrate patch's velocity;
    rebound_velocity_relative its component along the impact axis, positive away [m/s];
    substrate_velocity (d,); impactor_spin (3,) [rad/s];
    impactor_kinetic_translational 1/2 M |v_c|^2, impactor_kinetic_rotational 1/2 omega . L,
    impactor_kinetic_other (kinetic energy not in the centre-of-mass motion: spin and ringing),
    impactor_internal (stored strain energy) [J]; crater_depth [m] (`crater_depth`);
    separating (the gap test of `gap_opening`), outcome, and with contact sticking_margin,
    bond_reserve and rebound_energy [J] (`sticking_margin`)."""
    model = sim.model
    b = model.impactor
    vc = np.asarray(series["com_velocity"])[-1, b].astype(float)
    v_sub = np.asarray(series["substrate_velocity"])[-1].astype(float)
    rel = vc - v_sub
    m = np.asarray(masses(model, params), float)
    M = float(m[np.asarray(model.body) == b].sum())
    ke = float(np.asarray(series["kinetic"])[-1, b])
    ke_t = 0.5 * M * float(vc @ vc)
    if "min_gap" in series:
        g = np.asarray(series["min_gap"])
        touching = (np.asarray(series["contacts"]) > 0) | (np.asarray(series["links"]) > 0)
        links_end = int(np.asarray(series["links"])[-1])
        available = float(np.asarray(series["adhesion_available"])[-1])
    else:                           # no contact term: the axial gap, nothing can hold
        g = np.asarray(series["substrate_gap"]) - model.spacing
        touching = g <= 0.0
        links_end, available = 0, 0.0
    opening = gap_opening(g, touching)
    v0 = float(params["impact.velocity"]) if "impact.velocity" in params else 0.0
    margin = {}
    if "contact" in state.terms:
        mg, B, R = _sticking_margin_compiled(model, params, state)
        margin = {"sticking_margin": float(mg), "bond_reserve": float(B), "rebound_energy": float(R)}
    return {**margin, "rebound_vector": vc.tolist(), "rebound_vector_relative": rel.tolist(),
            "rebound_velocity_relative": float(rel[-1]),
            "substrate_velocity": v_sub.tolist(),
            "impactor_spin": np.asarray(series["impactor_spin"])[-1].astype(float).tolist(),
            "impactor_kinetic_translational": ke_t,
            "impactor_kinetic_rotational": float(np.asarray(series["impactor_kinetic_rotational"])[-1]),
            "impactor_kinetic_other": ke - ke_t,
            "impactor_internal": float(np.asarray(series["internal"])[-1, b]),
            "crater_depth": crater_depth(model, state.x, np.asarray(model.body) == b),
            "separating": opening,
            "outcome": decide(float(rel[-1]), links_end, opening, v0, M, available)}
