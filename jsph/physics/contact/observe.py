"""What the contact term records and reports: per-step observations, the run's summary
(stuck fraction and the paper's 1 % sticking rule, §4.4), overflow messages.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ...core.errors import ERR_CONTACT_OVERFLOW, ERR_LINK_OVERFLOW
from ..model import Model, State
from .pinballs import _ceil4


# The paper's sticking rule (§4.4, Table 3): a particle sticks when more than 1 % of its nodes
# are still linked at the end of the run.
STICK_FRACTION = 0.01


def sticks(stuck_fraction) -> bool:
    """The paper's rule on a stuck fraction (linked impactor nodes / impactor nodes)."""
    return bool(stuck_fraction > STICK_FRACTION)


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
