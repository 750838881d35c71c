"""Per-step diagnostics: energies, momenta and centre-of-mass velocities per body.

`make_observe(model)` returns `observe(params, state) -> dict` of small arrays (per body, shape
(n_bodies,) or (n_bodies, d)), cheap enough to record at every step inside the scan:

- ``kinetic``    sum 1/2 m |v|^2 per body [J]
- ``internal``   stored strain energy per body [J] (SVK potential, or the integrated stress power
                 of the plastic material minus its dissipation)
- ``momentum``   sum m v per body [kg m/s]
- ``com_velocity`` momentum / body mass [m/s]
- ``work``       dict of the work done on the system by each non-conservative term [J]
plus whatever the active terms add (``contact``, ``adhesion``, ``plastic`` ...).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .model import Model, State
from .step import masses


def make_observe(model: Model):
    extra = []
    if model.has("contact"):
        from . import contact
        extra.append(contact.observe)
    if model.option("material", "elastic") != "elastic":
        from . import plasticity
        extra.append(plasticity.observe)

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
