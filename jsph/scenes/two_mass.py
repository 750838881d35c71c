"""Point-mass scenes: the two-mass adhesion problem of §3.1 (Fig. 3, Table 1).

Scene ``two-mass``: a rigid mass M (body 0) moving down at V0 has just struck a rigid mass m
(body 1) held by a spring of stiffness k. The rigid impact is instantaneous and elastic, so the
scene starts just after it, Eq. (14):

    V1 = (M - m)/(M + m) V0   (M),      v1 = 2M/(M + m) V0   (m),

with the two masses touching (gap 0) and linked by one cohesive link whose adhesion surface is 1:
both pinballs have R = 1/sqrt(pi), so S = pi/2 (R^2 + R^2) = 1, Eq. (11), and `adhesion.G_c` is
the link's energy [J] and `adhesion.sigma_c` its force cap F_c [N] (inf: Griffith). The masses
sit on the z axis (M above), so the gap opens when M moves up relative to m. There is no SPH:
the model's terms are contact, adhesion and spring (`boundary.spring_force`); masses come from
model.extra["mass"].

Units are whatever the user's are (the reference case is dimensionless: M = 1, m = 2, V0 = -1).

Summary: rebound_velocity (M's velocity once separated, positive away from m; 0 when M stays
linked, Table 1's convention), separated, separation_time (the step the link broke), plus
max_gap and gap_closed_time (the first time the gap closes again after opening while linked).
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..physics import contact
from ..physics.boundary import spring_force  # noqa: F401 (the spring term of this scene)
from .build import Simulation, builder, make_params, set_precision, step_count
from ..diagnostics import impactor_velocity
from ..core.geometry import ParticleSet
from ..core.keys import value
from ..physics.model import State, build_model
from .scene import SceneError
from ..step import initial_state


@builder("two-mass")
def build_two_mass(flat: dict) -> Simulation:
    dtype = set_precision(flat)
    M, m_, V0 = (value(flat, "two_mass.M"), value(flat, "two_mass.m"),
                 value(flat, "two_mass.V0"))
    if V0 >= 0:
        raise SceneError(f"two_mass.V0 = {V0!r}: must be negative (M moving toward m)")
    R = 1.0 / math.sqrt(math.pi)                  # S = pi/2 (R^2 + R^2) = 1, Eq. (11)
    x = np.array([[0.0, 0.0, 2.0 * R], [0.0, 0.0, 0.0]])
    ps = ParticleSet(x=x, volume=np.ones(2), body=np.array([0, 1], np.int32),
                     surface=np.ones(2, bool), sets={}, spacing=2.0 * R)
    terms = ["contact", "spring"]
    if value(flat, "adhesion.enabled"):
        terms.insert(1, "adhesion")
    extra = contact.static_arrays(ps, flat, radius=R,
                                  initial_links=[(0, 1)] if "adhesion" in terms else ())
    extra["mass"] = jnp.asarray([M, m_], dtype)
    extra["spring_anchor"] = jnp.asarray([0.0, 1.0], dtype)
    options = contact.static_options(ps, flat, radius=R)
    model = build_model(ps, 0.0, terms, impactor=0, options=options, extra=extra, dtype=dtype)
    dt = value(flat, "run.dt") or 1e-3
    params = make_params({**flat, "run.dt": dt}, dtype)
    for key, val in (("two_mass.M", M), ("two_mass.m", m_), ("two_mass.V0", V0),
                     ("spring.k", value(flat, "spring.k")),
                     ("adhesion.G_c", value(flat, "adhesion.G_c")),
                     ("adhesion.sigma_c", value(flat, "adhesion.sigma_c"))):
        params.setdefault(key, jnp.asarray(val, dtype))
    n_steps = step_count(value(flat, "run.t_end"), dt)
    ez = jnp.asarray([0.0, 0.0, 1.0], dtype)

    def init(p) -> State:
        Mp, mp, V0p = p["two_mass.M"], p["two_mass.m"], p["two_mass.V0"]
        V1 = (Mp - mp) / (Mp + mp) * V0p          # Eq. (14)
        v1 = 2.0 * Mp / (Mp + mp) * V0p
        return initial_state(model, p, jnp.stack([V1 * ez, v1 * ez]))

    info = {"dt_limit": None, "bodies": {"M": 1, "m": 1}, "pinball_radius": R}
    return Simulation(flat, model, params, n_steps, init, summarize_two_mass, info)


def summarize_two_mass(sim: Simulation, params, state: State, series: dict) -> dict:
    """rebound_velocity: M's velocity [m/s] at the first record after its link broke (M is free
    from then on until any later re-contact), positive away from m; 0 when the link still holds at
    the end (Table 1 prints 0.000). separated: the link broke. separation_time: time of the record
    at which it broke. max_gap: largest gap while linked; gap_closed_time: first time the gap is
    back to 0 while still linked after having opened."""
    t = np.asarray(series["t"])
    V = impactor_velocity(np.asarray(series["com_velocity"]), sim.model.impactor)   # M: body 0
    links = np.asarray(series["links"])
    gap = np.asarray(series["mean_gap"])
    if "adhesion" in sim.model.terms:
        broke = np.nonzero(links == 0)[0]
    else:   # no link at all: M is free from the start
        broke = np.zeros(1, int)
    separated = bool(len(broke) > 0)
    i_max = int(np.argmax(gap))
    closed = np.nonzero((np.arange(len(gap)) > i_max) & (gap <= 0.0) & (links > 0))[0]
    return {"rebound_velocity": float(V[broke[0]]) if separated else 0.0,
            "separated": separated,
            "separation_time": float(t[broke[0]]) if separated else None,
            "final_velocity_M": float(V[-1]),
            "max_gap": float(gap.max()),
            "gap_closed_time": float(t[closed[0]]) if len(closed) and gap[i_max] > 0 else None,
            "adhesion_energy_consumed": float(np.asarray(series["adhesion_consumed"])[-1]),
            "contact_residual_max": float(np.max(np.asarray(series["contact_residual"])))}
