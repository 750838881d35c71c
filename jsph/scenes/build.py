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
from typing import Callable

import jax
import jax.numpy as jnp

from ..core.keys import value
from ..physics.model import Model
from .scene import SceneError, params_of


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
    (builders in their own modules beside their TOML, `jsph.scenes.impact`, `jsph.scenes.two_mass`
    and `jsph.scenes.testscenes`, register when the package is imported: `jsph/__init__.py`)."""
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
