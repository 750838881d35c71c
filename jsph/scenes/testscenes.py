"""Validation scenes of the elastic core: a free bar (longitudinal waves and modes) and a clamped
2D plate (cantilever bending), registered as builders ``bar`` and ``plate`` (`scene.kind`).

bar    A free body along x: a rectangle ``geometry.length`` x ``geometry.width`` (scene.dim = 2, plane
       strain) or a square-section box (scene.dim = 3). ``excitation.shape = "mode"`` starts it in the
       first free-free longitudinal mode, v_x = A cos(pi (x - x_0) / L_b); ``"pulse"`` with a Gaussian
       axial velocity pulse of standard deviation ``excitation.width`` at its centre, which splits into
       two pulses running at the long-wave speed. L_b is the length of the body's material (particle
       span + one spacing), A = ``excitation.velocity``.
       Long-wave speeds: sqrt(E/rho) for a slender 3D bar, sqrt(E/((1 - nu^2) rho)) for a plane-strain
       strip (its lateral faces are free, its out-of-plane strain is zero).
plate  A plane-strain cantilever (scene.dim = 2): a root of length ``geometry.clamp`` with zero
       displacement, then the free span ``geometry.length`` of thickness ``geometry.width``, started
       in the first Euler–Bernoulli bending mode phi(xi) = cosh b xi - cos b xi - s (sinh b xi - sin b xi),
       b = 1.8751, xi = (x - x_clamp) / L, tip velocity A along y. Euler–Bernoulli:
       omega_1 = b^2 sqrt(E' I / (rho A L^4)) = b^2 (H / L^2) sqrt(E' / (12 rho)), E' = E / (1 - nu^2).

Both use the SPH terms of the scene (hourglass, viscosity when their coefficients are > 0) and the
time step rule of `build.choose_dt`. `sim.info` carries the geometry measured on the particle set
(material length, thickness, clamp plane) that the analytic references need.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..core import geometry
from .build import (Simulation, builder, choose_dt, elastic_speeds, make_params, set_precision,
                    sph_terms, step_count)
from ..core.keys import given, value
from ..physics.model import build_model
from .scene import SceneError
from ..step import initial_state

BETA1 = 1.875104068711961        # first root of cos b cosh b = -1 (clamped-free beam)


def _common(flat):
    dtype = set_precision(flat)
    spacing = value(flat, "discretization.spacing")
    lattice = value(flat, "discretization.lattice")
    h = value(flat, "discretization.h_factor") * spacing
    return dtype, spacing, lattice, h


def _finish(flat, ps, h, dtype, fixed, velocity_fn, info, kind):
    terms = sph_terms(flat)
    options = {"material": "elastic", "kernels": value(flat, "numerics.kernels"),
               "hourglass_form": value(flat, "numerics.hourglass_form")}
    model = build_model(ps, h, terms, impactor=0, fixed=fixed, options=options,
                        capacity=value(flat, "discretization.neighbor_capacity") or None,
                        dtype=dtype)
    c_l, c_bar = elastic_speeds(flat)
    amp = value(flat, "excitation.velocity")
    dt, limit = choose_dt(flat, ps.spacing, c_l, amp)
    params = make_params({**flat, "run.dt": dt, "excitation.velocity": amp}, dtype)
    n_steps = step_count(value(flat, "run.t_end"), dt)
    shape = jnp.asarray(velocity_fn(ps.x), dtype)           # (n, d) per unit amplitude

    def init(p):
        return initial_state(model, p, p["excitation.velocity"] * shape)

    E, nu, rho = value(flat, "material.E"), value(flat, "material.nu"), value(flat, "material.rho")
    info.update({"dt_limit": limit, "c_L": c_l, "c_bar": c_bar,
                 "c_plane_strain": math.sqrt(E / ((1.0 - nu * nu) * rho)), "spacing": ps.spacing,
                 "h": h, "neighbor_capacity": model.capacity, "particles": ps.n})

    def summarize(sim, params, state, series):
        return {kind: {k: v for k, v in sim.info.items() if isinstance(v, (int, float))}}
    return Simulation(flat, model, params, n_steps, init, summarize, info, time_step=lambda f:
                      choose_dt(f, ps.spacing, elastic_speeds(f)[0], value(f, "excitation.velocity"))[0])


@builder("bar")
def build_bar(flat: dict) -> Simulation:
    dtype, s, lattice, h = _common(flat)
    dim = value(flat, "scene.dim")
    length, width = value(flat, "geometry.length"), value(flat, "geometry.width")
    size = (length, width) if dim == 2 else (length, width, width)
    ps = geometry.box(size, s, lattice, 0, inset=0.5)
    x = ps.x[:, 0]
    x0, x1 = x.min() - 0.5 * s, x.max() + 0.5 * s           # faces of the body's material
    Lb = x1 - x0
    shape = value(flat, "excitation.shape")
    e = np.eye(dim)[0]
    if shape == "mode":
        fn = lambda X: np.cos(math.pi * (X[:, :1] - x0) / Lb) * e
    else:
        w = given(flat, "excitation.width") or 0.05 * Lb
        xc = 0.5 * (x0 + x1)
        fn = lambda X: np.exp(-0.5 * ((X[:, :1] - xc) / w) ** 2) * e
    info = {"length": Lb, "x0": x0, "x1": x1, "width": float(np.ptp(ps.x[:, 1]) + _pitch(ps, lattice))}
    return _finish(flat, ps, h, dtype, None, fn, info, "bar")


def _pitch(ps, lattice):
    """Row pitch of the lattice across y (the thickness one row of particles stands for)."""
    s = ps.spacing
    if lattice == "sc":
        return s
    return s * math.sqrt(3.0) / 2.0


@builder("plate")
def build_plate(flat: dict) -> Simulation:
    dtype, s, lattice, h = _common(flat)
    if value(flat, "scene.dim") != 2:
        raise SceneError(f"scene.dim = {flat.get('scene.dim')}: the plate scene is 2D (plane strain)")
    L, H = value(flat, "geometry.length"), value(flat, "geometry.width")
    clamp = given(flat, "geometry.clamp") or 2.0 * 2.0 * h
    total = L + clamp
    ps = geometry.box((total, H), s, lattice, 0, inset=0.5)
    x = ps.x[:, 0]
    x0 = x.min() - 0.5 * s
    xc = x0 + clamp                                           # clamp plane
    fixed = x < xc
    if fixed.sum() == 0:
        raise SceneError(f"geometry.clamp = {clamp:g} m holds no particle: make it >= one spacing")
    # free length measured on the particles: from the clamp plane to the tip face
    L_free = (x.max() + 0.5 * s) - xc
    sig = (math.cosh(BETA1) + math.cos(BETA1)) / (math.sinh(BETA1) + math.sin(BETA1))

    def phi(xi):
        b = BETA1 * xi
        return np.cosh(b) - np.cos(b) - sig * (np.sinh(b) - np.sin(b))

    def fn(X):
        xi = np.clip((X[:, 0] - xc) / L_free, 0.0, None)
        return (phi(xi) / phi(1.0))[:, None] * np.eye(2)[1]
    thick = float(np.ptp(ps.x[:, 1]) + _pitch(ps, lattice))
    info = {"length": L_free, "clamp_plane": xc, "thickness": thick,
            "fixed_particles": int(fixed.sum())}
    return _finish(flat, ps, h, dtype, fixed, fn, info, "plate")
