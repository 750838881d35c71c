"""Differentiable sticking outcomes: the soft stuck fraction and its hard limit.

The hard measure of §4.4 counts the impactor's surface nodes that are in at least one active
cohesive link at the end of the run: a step function of every parameter. The relaxation replaces
each active link's indicator by an integrity that falls from 1 to 0 as its consumed work W
approaches its energy E = G_c S:

    phi_k = smoothstep(clip((E_k - W_k) / (tau E_k), 0, 1)),   smoothstep(z) = z^2 (3 - 2 z)

(tau = `adhesion.relaxation`; broken or unused link slots have phi = 0), and a node's indicator
"in at least one active link" by the soft OR 1 - prod_k (1 - phi_k) over the links it belongs to
(the OR for 0/1 indicators; unlike min(1, sum phi) it does not saturate when a node has several
partly consumed links).

    soft_stuck_fraction = sum over impactor surface nodes of the soft OR / impactor nodes

With tau = 0 every active link has phi = 1 and the soft OR is the hard OR, so the soft fraction
equals `stuck_fraction` exactly (tests). The dynamics are not relaxed: the hard model's link
breaking already releases only the energy left (contact/stage.py), so the trajectory is continuous
in G_c and its derivatives exist; the relaxation only makes the *count* smooth. Its limits: a link
that broke has phi = 0 whatever G_c, so a run in which every link broke carries no gradient of
the stuck fraction (use `rebound_velocity`, continuous in G_c, there).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .contact import rows_to_surface
from ..core.keys import param
from .outcome import relative_velocity, sticking_margin


def _smoothstep(z):
    return z * z * (3.0 - 2.0 * z)


def link_integrity(sub: dict, tau):
    """(rows, Kl) integrity of every link slot (0 for broken / empty slots)."""
    E, W, act = sub["link_E"], sub["link_W"], sub["link_active"]
    Es = jnp.where(act & (E > 0), E, 1.0)
    margin = jnp.where(act, (E - W) / Es, 0.0)
    tau_s = jnp.where(tau > 0, tau, 1.0)
    soft = _smoothstep(jnp.clip(margin / tau_s, 0.0, 1.0))
    return jnp.where(act, jnp.where(tau > 0, soft, 1.0), 0.0)


def soft_stuck_nodes(model, sub: dict, tau):
    """(n_s,) soft 'in at least one active link' of every surface particle."""
    ns = int(model.extra["contact_surf"].shape[0])
    phi = link_integrity(sub, tau)
    full = phi >= 1.0
    # prod (1 - phi) as exp(sum log(1 - phi)) (a scatter-product has no JAX derivative); a full
    # link makes the OR exactly 1, handled apart so that log(0) never appears (double where).
    logk = jnp.where(full, 0.0, jnp.log1p(-jnp.where(full, 0.0, phi)))
    j = sub["link_j"].ravel()
    own = lambda a: rows_to_surface(a, ns)          # the row end of each link
    nfull = (own(jnp.sum(full, axis=1).astype(jnp.int32))
             + jnp.zeros(ns + 1, jnp.int32).at[j].add(full.ravel().astype(jnp.int32))[:ns])
    logsum = own(jnp.sum(logk, axis=1)) + jnp.zeros(ns + 1, phi.dtype).at[j].add(logk.ravel())[:ns]
    return jnp.where(nfull > 0, 1.0, -jnp.expm1(logsum))


def outcomes(sim, params, state, series) -> dict:
    """Differentiable contact outcomes (jnp scalars): soft_stuck_fraction, stuck_fraction (hard),
    adhesion_energy_consumed [J], adhesion_energy_consumed_fraction, mean_gap [m]; for impact
    scenes also sticking_margin, bond_reserve [J], rebound_energy [J] and
    rebound_velocity_relative [m/s] (`sticking_margin`)."""
    model = sim.model
    sub = state.terms["contact"]
    body = model.extra["contact_body"]
    n_imp = max(int(np.sum(np.asarray(model.body) == model.impactor)), 1)
    tau = jnp.asarray(param(params, "adhesion.relaxation"), state.x.dtype)
    on_imp = body == model.impactor
    soft = jnp.sum(jnp.where(on_imp, soft_stuck_nodes(model, sub, tau), 0.0)) / n_imp
    hard = jnp.sum(jnp.where(on_imp, soft_stuck_nodes(model, sub, jnp.zeros_like(tau)), 0.0)) / n_imp
    formed = series["adhesion_formed"][-1]
    consumed = series["adhesion_consumed"][-1]
    return {"soft_stuck_fraction": soft, "stuck_fraction": hard,
            "adhesion_energy_consumed": consumed,
            "adhesion_energy_consumed_fraction": consumed / jnp.where(formed > 0, formed, 1.0),
            "mean_gap": series["mean_gap"][-1],
            **_impact_outcomes(model, params, state)}


def _impact_outcomes(model, params, state) -> dict:
    if "impact.velocity" not in params or model.impactor < 0 or model.n_bodies < 2:
        return {}
    margin, B, R = sticking_margin(model, params, state)
    u, _ = relative_velocity(model, params, state)
    return {"sticking_margin": margin, "bond_reserve": B, "rebound_energy": R,
            "rebound_velocity_relative": u[-1]}
