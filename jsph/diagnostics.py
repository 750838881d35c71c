"""Per-step diagnostics: energies, momenta and centre-of-mass velocities per body.

`make_observe(model)` returns `observe(params, state) -> dict` of small arrays (per body, shape
(n_bodies,) or (n_bodies, d)), cheap enough to record at every step inside the scan:

- ``kinetic``    sum 1/2 m |v|^2 per body [J]
- ``internal``   stored strain energy per body [J] (SVK potential, or the integrated stress power
                 of the plastic material minus its dissipation)
- ``momentum``   sum m v per body [kg m/s]
- ``com_velocity`` momentum / body mass [m/s]
- ``work``       dict of the work done on the system by each non-conservative term [J]
plus whatever the active terms add (``contact``, ``adhesion``, ``plastic`` ...), and for impact
scenes (model option ``impact``) the impactor's motion relative to the substrate beneath it, its
spin and rotational energy (`jsph.physics.outcome.observe`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .physics import terms
from .physics.model import Model, State, masses


def make_observe(model: Model):
    extra = terms.hooks(model, "observe")     # the active terms' records, then the material's

    def observe(params, state: State):
        m = masses(model, params)
        seg = lambda a: jax.ops.segment_sum(a, model.body, num_segments=model.n_bodies)
        ke = seg(0.5 * m * jnp.sum(state.v**2, axis=1))
        mom = seg(m[:, None] * state.v)
        mb = seg(m)
        out = {"t": state.t, "kinetic": ke, "internal": state.terms["sph"]["strain_energy"],
               "momentum": mom, "com_velocity": mom / mb[:, None], "work": dict(state.work)}
        for f in extra:
            out.update(f(model, params, state))
        return out

    return observe


def total_energy(obs) -> jnp.ndarray:
    """Kinetic + stored - work done on the system by non-conservative terms: constant for an
    exact integration (drift measures the integration error). Works on one record or a stacked
    time series."""
    w = sum(obs["work"].values()) if obs["work"] else 0.0
    stored = obs["internal"].sum(-1) + sum(v for k, v in obs.items() if k.startswith("stored_"))
    return obs["kinetic"].sum(-1) + stored - w


def energy_parts(series) -> dict:
    """Where the energy went, from a recorded time series (final values, J), and the balance error:

    kinetic, internal (stored elastic), plastic_dissipation (plastic work; `heat` is the
    Taylor–Quinney share of it), adhesion (consumed by the cohesive links), absorbed (taken out by
    the absorbing boundary, Eq. (22)), dissipated_<term> for the other non-conservative terms
    (artificial viscosity, hourglass control, contact ...), stored_<name> for any other stored
    entry, and

        balance_error = (E_initial - sum of all parts) / E_initial

    with E_initial the total energy of the first record (the impactor's kinetic energy for an
    impact); max_balance_error is the largest |.| over the run."""
    work = {k: np.asarray(v) for k, v in series["work"].items()}
    stored = {k: np.asarray(v) for k, v in series.items() if k.startswith("stored_")}
    ke = np.asarray(series["kinetic"]).sum(-1)
    ie = np.asarray(series["internal"]).sum(-1)
    total = ke + ie + sum(stored.values(), 0.0) - sum(work.values(), 0.0)
    e0 = float(np.asarray(total)[0])
    ref = abs(e0) if e0 != 0 else 1.0
    out = {"kinetic": float(ke[-1]), "internal": float(ie[-1]),
           "plastic_dissipation": float(stored["stored_plastic"][-1]) if "stored_plastic" in stored else 0.0,
           "adhesion": 0.0, "absorbed": 0.0}
    if "heat" in series:
        out["heat"] = float(np.asarray(series["heat"])[-1])
    for k, v in stored.items():
        if k == "stored_plastic":
            continue
        if "adhesion" in k:
            out["adhesion"] += float(v[-1])
        else:
            out[k] = float(v[-1])
    # jsph.physics.contact counts the work of all its impulses (contact and adhesion) in
    # work["contact"] and the energy consumed by the links, sum W of Eq. (13), in the
    # "adhesion_consumed" record.
    adhesion = float(np.asarray(series["adhesion_consumed"])[-1]) if "adhesion_consumed" in series else 0.0
    out["adhesion"] += adhesion
    # What the links' pulls removed without booking it (adhesion.work = 'gap' / 'predicted'): its
    # own part, so that dissipated_contact stays the contact impulses' loss.
    hidden = (float(np.asarray(series["adhesion_hidden_dissipation"])[-1])
              if "adhesion_hidden_dissipation" in series else 0.0)
    if "adhesion_hidden_dissipation" in series:
        out["adhesion_hidden_dissipation"] = hidden
    for k, v in work.items():
        if k == "absorbing":
            out["absorbed"] += float(-v[-1])
        elif k == "contact":
            out["dissipated_contact"] = float(-v[-1]) - adhesion - hidden
        elif "adhesion" in k:
            out["adhesion"] += float(-v[-1])
        else:
            out[f"dissipated_{k}"] = float(-v[-1])
    out["initial"] = e0
    out["balance_error"] = float((e0 - total[-1]) / ref)
    out["max_balance_error"] = float(np.max(np.abs(e0 - total)) / ref)
    return out


def impactor_velocity(com_velocity, impactor: int):
    """The impactor's centre-of-mass velocity along the impact (last) axis, positive away from the
    target (the builders move the impactor along -axis), from `com_velocity` records
    (..., n_bodies, d) [m/s]: (T,) for a series, () for one record. impactor < 0 (no impactor)
    reads body 0. numpy or jnp, so the differentiable outcomes use it too."""
    return com_velocity[..., max(impactor, 0), -1]

