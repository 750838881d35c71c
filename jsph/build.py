"""From a validated flat scene to a `Simulation`: the Model, the Params, the initial State and the
scene-specific summary.

Builders are registered by ``scene.kind``. Each turns the scene's keys into a particle set, the
list of active physics terms, the fixed/absorbing masks and the initial velocity field, and
decides the time step (run.dt = 0: run.cfl * spacing / c_L; an explicit run.dt above the
stability limit spacing / c_L is refused unless run.force_dt = true).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import boundary, contact, geometry, terms
from .diagnostics import energy_parts, impactor_velocity
from .eos import STEINBERG_AL
from .keys import KEYS, value
from .model import Model, State, build_model
from .neighbors import pairs_within
from .plasticity import rereference_simulation
from .scene import SceneError, params_of
from .step import initial_state


@dataclasses.dataclass
class Simulation:
    scene: dict                     # flat resolved scene
    model: Model
    params: dict                    # dotted name -> jnp scalar (differentiable leaves)
    n_steps: int
    init: Callable                  # params -> State (differentiable in params)
    summarize: Callable             # (sim, params, final State, series dict) -> dict of extra fields
    info: dict = dataclasses.field(default_factory=dict)   # dt_limit, wave speeds, counts ...
    # Host hook (sim, params, state) -> (sim, state) called by the driver when a chunk stops on
    # ERR_DISTORTION alone: the reference-configuration update of plasticity.rereference_simulation.
    rereference: Callable | None = None
    # flat -> dt [s] that a single run of the scene `flat` (same particles, other Params values,
    # e.g. another impact velocity or E) would use; a sweep gives each member this dt. None: the
    # builder's dt does not depend on Params (run.dt fixed).
    time_step: Callable | None = None
    # (model, params) -> State, the same as init but with the model as an argument (no arrays
    # baked in as constants), so that `driver.compiled_init` compiles it once per structure.
    init_model: Callable | None = None

    @property
    def dtype(self):
        return self.model.X.dtype


BUILDERS: dict[str, Callable] = {}


def builder(kind):
    def deco(fn):
        BUILDERS[kind] = fn
        return fn
    return deco


def build(flat: dict) -> Simulation:
    """The Simulation of a validated flat scene, by the builder registered for its scene.kind
    (builders in their own modules, `jsph.pointmass` and `jsph.testscenes`, register when the
    package is imported: `jsph/__init__.py`)."""
    kind = value(flat, "scene.kind")
    if kind not in BUILDERS:
        raise SceneError(f"scene.kind = {kind!r}: allowed {', '.join(sorted(BUILDERS))}")
    return BUILDERS[kind](flat)


def set_precision(flat: dict):
    """float64 needs JAX's x64 switch before any array is made; float32 is the default."""
    prec = value(flat, "numerics.precision")
    if prec == "float64":
        jax.config.update("jax_enable_x64", True)
        return jnp.float64
    return jnp.float32


def make_params(flat: dict, dtype, **extra) -> dict:
    p = {k: jnp.asarray(v, dtype) for k, v in params_of(flat).items()}
    p.update({k: jnp.asarray(v, dtype) for k, v in extra.items()})
    return p


def choose_dt(flat: dict, spacing: float, c_l: float, v_max: float = 0.0):
    """(dt, dt_limit): the stability limit is min(spacing, 0.85 h) / (c_L + v_max); run.dt = 0
    picks run.cfl times it; a larger explicit dt is refused unless run.force_dt.

    Evidence (power iteration on the linearised SPH force operator, benchmarks/throughput.py): the
    central-difference limit 2/omega_max of an HCP block is 0.74, 0.76, 0.83, 0.97, 1.22, 1.54 and
    2.06 spacing/c_L for h = 0.7, 0.8, 0.9, 1.0, 1.2, 1.5 and 2.0 spacings (2D and SC lattices are
    higher). spacing/c_L alone is above the true limit when h < 1.0 spacing; 0.85 h keeps a margin
    there and leaves the default h = 1.2 spacing at spacing/c_L (0.82 of the measured limit)."""
    h = value(flat, "discretization.h_factor") * spacing
    limit = min(spacing, 0.85 * h) / (c_l + v_max)
    dt = value(flat, "run.dt")
    if dt == 0.0:
        return value(flat, "run.cfl") * limit, limit
    if dt > limit and not value(flat, "run.force_dt"):
        raise SceneError(f"run.dt = {dt:g} s is above the stability limit {limit:.4g} s "
                         f"(min(spacing, 0.85 h) / (c_L + v) with c_L = {c_l:.5g} m/s); lower it, set run.dt = 0 "
                         f"for {value(flat, 'run.cfl'):g} x the limit, or set run.force_dt = true")
    return dt, limit


def step_count(t_end: float, dt: float) -> int:
    """Steps of a run to t_end [s] at dt [s]: the first step count whose end time reaches t_end
    (the 1e-9 absorbs the round-off of t_end / dt when t_end is a multiple of dt)."""
    return int(math.ceil(t_end / dt - 1e-9))


def impact_dt(flat: dict, spacing: float):
    """(dt, dt_limit) [s] of an impact run: `choose_dt` with the material's c_L and the impact
    velocity (the builder's rule, shared with sweep members)."""
    c_l, _ = elastic_speeds(flat)
    return choose_dt(flat, spacing, c_l, value(flat, "impact.velocity"))


def elastic_speeds(flat):
    E, nu, rho = value(flat, "material.E"), value(flat, "material.nu"), value(flat, "material.rho")
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    return math.sqrt((lam + 2 * mu) / rho), math.sqrt(E / rho)


def sph_terms(flat) -> list:
    terms = ["sph"]
    if value(flat, "numerics.hourglass") > 0:
        terms.append("hourglass")
    if value(flat, "numerics.visc_alpha") > 0 or value(flat, "numerics.visc_beta") > 0:
        terms.append("viscosity")
    return terms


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
