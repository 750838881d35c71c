"""The impact scene (``scene.kind = "impact"``: sphere.toml, cylinder.toml, disc2d.toml): an
impactor (body 0) moving along the last axis onto a target (body 1), its particle sets, terms,
time step, initial state and summary (the rebound velocity and the contact/plastic fields).
Registered with `jsph.scenes.build.builder` when `jsph/__init__.py` imports this module.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..core import geometry
from ..core.keys import KEYS, value
from ..core.neighbors import pairs_within
from ..diagnostics import energy_parts, impactor_velocity
from ..physics import boundary, contact, terms
from ..physics.eos import STEINBERG_AL
from ..physics.model import Model, State, build_model
from ..physics.plasticity import rereference_simulation
from ..step import initial_state
from .build import (Simulation, builder, choose_dt, elastic_speeds, make_params, set_precision,
                    sph_terms, step_count)
from .scene import SceneError


def impact_dt(flat: dict, spacing: float):
    """(dt, dt_limit) [s] of an impact run: `choose_dt` with the material's c_L and the impact
    velocity (the builder's rule, shared with sweep members)."""
    c_l, _ = elastic_speeds(flat)
    return choose_dt(flat, spacing, c_l, value(flat, "impact.velocity"))


def _body(shape, flat, prefix, spacing, scale, lattice, body, dim):
    inset = value(flat, f"geometry.{prefix}_inset")
    if shape in ("sphere", "disc", "cylinder"):
        r = value(flat, f"geometry.{prefix}_radius") * scale
    if shape == "sphere":
        return geometry.sphere(r, spacing, lattice, body, inset, dim=dim)
    if shape == "disc":
        return geometry.disc(r, spacing, lattice, body, inset)
    if shape == "cylinder":
        return geometry.cylinder(r, value(flat, f"geometry.{prefix}_height") * scale, spacing, lattice, body, inset)
    if shape == "box":
        size = [s * scale for s in value(flat, f"geometry.{prefix}_size")]
        if len(size) != dim:
            raise SceneError(f"geometry.{prefix}_size = {flat[f'geometry.{prefix}_size']}: needs {dim} lengths")
        return geometry.box(size, spacing, lattice, body, inset)
    raise SceneError(f"geometry.{prefix} = {shape!r}: unknown shape")


def symmetric_offset(imp, tgt, lattice: str, spacing: float) -> np.ndarray:
    """(d,) lateral translation [m] that puts the impactor's centre of mass over the nearest
    symmetric point of the target's top layer (`geometry.symmetric_sites`), a hollow where a site
    and a hollow are equally near (a hollow seats the impactor's lowest particle between
    several target particles: a stable position; atop one particle it is an unstable one).

    Why: a body cut from the lattice about a lattice site is symmetric about its centre (a
    sphere of the HCP lattice under the 3-fold rotation and the x mirror), but the target's
    lattice, cut to fit its box, is in general not symmetric about the same axis. A normal impact
    then lands the impactor's lowest particles on the flanks of the target's pinballs, and the
    lateral components of the contact normals push it sideways and spin it (the paper-resolution
    sphere: its lowest particle lands 0.29 spacings off a target particle's top). A body already
    over a symmetric point does not move. The height is left as placed (the lowest particle one
    spacing plus the gap above the top layer), so a particle over a 3-fold hollow of the HCP
    lattice sinks a further (1 - sqrt(2/3)) = 0.18 spacings before its pinball touches the three
    around the hollow."""
    dim = imp.dim
    w = imp.volume
    c = (w[:, None] * imp.x).sum(0) / w.sum()
    ztop = tgt.x[:, -1].max()
    top = tgt.x[tgt.x[:, -1] > ztop - 0.25 * spacing, :-1]
    # sites near the axis are enough (the nearest symmetric point is within a spacing of it)
    near = np.linalg.norm(top - c[:-1], axis=1) < 3.0 * spacing
    pts, hollow = geometry.symmetric_sites(top[near] if near.any() else top, lattice, spacing)
    d = np.linalg.norm(pts - c[:-1], axis=1)
    best = d <= d.min() + 1e-6 * spacing
    k = np.flatnonzero(best & hollow)
    k = int(k[0]) if len(k) else int(np.flatnonzero(best)[0])
    off = np.zeros(dim)
    off[:-1] = pts[k] - c[:-1]
    return off


def check_bodies_apart(ps, min_distance: float):
    """Refuse a start where particles of different bodies are closer than `min_distance` [m]
    (their pinballs would overlap: the contact stage would start with a violated constraint and
    push them apart with a spurious impulse). Raises SceneError naming the pair and the gap."""
    i, j = pairs_within(ps.x, min_distance * (1.0 - 1e-6))
    cross = ps.body[i] != ps.body[j]
    if not np.any(cross):
        return
    i, j = i[cross], j[cross]
    d = np.linalg.norm(ps.x[i] - ps.x[j], axis=1)
    k = int(np.argmin(d))
    a, b = int(i[k]), int(j[k])
    raise SceneError(f"bodies overlap at the start: particle {a} (body {int(ps.body[a])}) and "
                     f"particle {b} (body {int(ps.body[b])}) are {d[k]:.4g} m apart, less than the "
                     f"touching distance {min_distance:.4g} m ({int(cross.sum())} such pairs); "
                     f"move the bodies apart (geometry.gap, in spacings, must be > 0)")


@builder("impact")
def build_impact(flat: dict) -> Simulation:
    """Impactor (body 0) moving along -axis onto a target (body 1) whose top is at axis = 0."""
    dtype = set_precision(flat)
    dim = value(flat, "scene.dim")
    scale = value(flat, "geometry.scale")
    spacing = value(flat, "discretization.spacing") * scale
    lattice = value(flat, "discretization.lattice")
    h = value(flat, "discretization.h_factor") * spacing
    imp = _body(value(flat, "geometry.impactor"), flat, "impactor", spacing, scale, lattice, 0, dim)
    tgt = _body(value(flat, "geometry.target"), flat, "target", spacing, scale, lattice, 1, dim)
    if imp.dim != dim or tgt.dim != dim:
        raise SceneError(f"scene.dim = {dim} does not match the shapes "
                         f"{flat['geometry.impactor']!r}/{flat['geometry.target']!r}")
    # Target top surface at 0; impactor bottom one spacing (touching pinballs) plus the gap above.
    tgt = tgt.translated(np.eye(dim)[-1] * -tgt.x[:, -1].max())
    gap = value(flat, "geometry.gap") * spacing
    imp = imp.translated(np.eye(dim)[-1] * (contact.touching_distance(flat, spacing) + gap
                                            - imp.x[:, -1].min()))
    if value(flat, "geometry.placement") == "symmetric":
        imp = imp.translated(symmetric_offset(imp, tgt, lattice, spacing))
    ps = geometry.concat(imp, tgt)
    check_bodies_apart(ps, contact.touching_distance(flat, spacing))
    term_names = sph_terms(flat)
    contact_on = value(flat, "contact.enabled") or value(flat, "adhesion.enabled")
    if contact_on:
        term_names.append("contact")
    if value(flat, "adhesion.enabled"):
        term_names.append("adhesion")
    if value(flat, "boundary.absorbing"):
        term_names.append("absorbing")
    fixed = np.zeros(ps.n, bool)
    if value(flat, "boundary.base") == "fixed":
        fixed = ps.sets["base"] & (ps.body == 1)
    plastic = value(flat, "material.plastic")
    rereference = plastic and value(flat, "numerics.rereference")
    options = {"material": terms.JOHNSON_COOK.name if plastic else terms.ELASTIC.name,
               "eos": value(flat, "material.eos"),
               "thermal_softening": value(flat, "material.thermal_softening"),
               "kernels": value(flat, "numerics.kernels"),
               "hourglass_form": value(flat, "numerics.hourglass_form"),
               "impact": True}
    extra = {}
    param_defaults = {}
    if plastic:
        param_defaults = _plastic_defaults(flat)
        options["rereference"] = bool(rereference)
        # masses stay rho * initial volume when a reference update replaces model.volume
        extra["volume0"] = jnp.asarray(ps.volume, dtype)
    if contact_on:
        extra.update(contact.static_arrays(ps, flat))
        options.update(contact.static_options(ps, flat))
    if "absorbing" in term_names:
        extra.update(boundary.static_arrays(ps, flat))
    # float static arrays in the run's precision (a float64 numpy array would promote a float32
    # step under jax_enable_x64)
    extra = {k: (jnp.asarray(v, dtype) if np.issubdtype(np.asarray(v).dtype, np.floating) else v)
             for k, v in extra.items()}
    model = build_model(ps, h, term_names, impactor=0, fixed=fixed, options=options,
                        capacity=value(flat, "discretization.neighbor_capacity") or None,
                        extra=extra, dtype=dtype)
    c_l, c_bar = elastic_speeds(flat)
    dt, limit = impact_dt(flat, spacing)
    params = make_params({**param_defaults, **flat, "run.dt": dt}, dtype)
    n_steps = step_count(value(flat, "run.t_end"), dt)

    def init(p) -> State:
        return impact_initial_state(model, p)

    info = {"dt_limit": limit, "c_L": c_l, "c_bar": c_bar, "bodies": {
        "impactor": int((ps.body == 0).sum()), "target": int((ps.body == 1).sum())},
        "spacing": spacing, "h": h, "neighbor_capacity": model.capacity}
    rr = rereference_simulation if rereference else None
    return Simulation(flat, model, params, n_steps, init, summarize_impact, info, rr,
                      time_step=lambda f: impact_dt(f, spacing)[0], init_model=impact_initial_state)


def impact_initial_state(model: Model, p) -> State:
    """An impact scene at t = 0: the impactor (body 0) moving at impact.velocity along -z (the last
    axis), everything else at rest. A function of the model rather than a closure over it, so the
    driver compiles it once for all runs of the same structure (`driver.compiled_init`)."""
    axis = jnp.zeros(model.dim, model.X.dtype).at[-1].set(1.0)
    v = jnp.where((model.body == 0)[:, None], -p["impact.velocity"] * axis, 0.0)
    return initial_state(model, p, v)


JC_KEYS = ("A", "B", "N", "C", "pdot0", "M", "T0", "T_melt", "cp", "taylor_quinney")


def _plastic_defaults(flat) -> dict:
    """Check the Johnson–Cook keys are present (SceneError naming the missing ones) and return the
    defaults of the optional plastic parameters: the re-reference threshold (Green strain 0.5) and
    the Mie–Grüneisen constants of aluminium (Steinberg 1996) when material.eos asks for them."""
    missing = [f"material.{k}" for k in JC_KEYS if f"material.{k}" not in flat]
    if missing:
        raise SceneError(f"material.plastic = true needs {', '.join(missing)} (Johnson–Cook, Eq. (9))")
    out = {"numerics.rereference_strain": KEYS["numerics.rereference_strain"].default}
    if value(flat, "material.eos") == "mie-gruneisen":
        out.update(STEINBERG_AL)
    return out


def summarize_impact(sim: Simulation, params, state: State, series: dict) -> dict:
    """Impact fields: rebound velocity (impactor centre-of-mass velocity along the impact axis,
    positive away from the target), its history extremes, and the contact/plastic fields."""
    com = impactor_velocity(np.asarray(series["com_velocity"]), sim.model.impactor)
    out = {"rebound_velocity": float(com[-1]),
           "impactor_velocity_min": float(com.min()),
           "particles_by_body": sim.info["bodies"]}
    for summarize in terms.hooks(sim.model, "summarize"):   # contact, then the material's
        out.update(summarize(sim, params, state, series))
    for k in ("rereferences", "min_reference_pair_over_spacing"):
        if k in sim.info:
            out[k] = sim.info[k]
    # merged into the driver's summary["energy"] (kinetic, internal, plastic_dissipation, adhesion,
    # absorbed, balance_error ...)
    out["energy"] = energy_parts(series)
    return out
