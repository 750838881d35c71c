"""Cohesive links: the adhesion surface S (Eq. (11)), the link capacity G_c S and strength
(Eq. (12)) and the bonding activation that scales them.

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
    the outcome is continuous in G_c. (`adhesion.relaxation`, `jsph.physics.softstick`, smooths the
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
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ...core.keys import param
from ..model import Model, State
from .solve import _pad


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
