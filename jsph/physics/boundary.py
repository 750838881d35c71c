"""Boundary forces: the absorbing (impedance) boundary of the substrate and the elastic support
of a point mass (the spring of the two-mass problem, §3.1).

Absorbing boundary, Eq. (22) of Profizi et al. (2016):

    F_i = -v_i sqrt(rho E) S_i

on the flagged particles (the bottom and the vertical sides of the target), a dashpot to a fixed
frame that stands for the semi-infinite medium beyond the block (§4.2).

- S_i, the particle's share of the boundary face, is taken as V_i^((d-1)/d): V^(2/3) in 3D (for the
  HCP lattice s^3/sqrt 2 -> 0.794 s^2; s^2 for the simple cubic lattice, whose faces tile the
  boundary exactly), V^(1/2) per unit thickness in 2D.
- sqrt(rho E) = rho c_bar is the paper's choice. A plane P wave at normal incidence carries
  sigma = rho c_L v, so the exact impedance would be rho c_L; with nu = 0.3 the mismatch
  (c_L - c_bar)/(c_L + c_bar) = 7.4 % in amplitude reflects 0.55 % of the energy. The force acts on
  the whole velocity (shear components too), as Eq. (22) says.
- The force uses v^{n+1/2} (explicit dashpot). Its work is accumulated by the step in
  state.work['absorbing'] (negative: energy leaving the system); `absorbed(series)` is its opposite.
  The explicit dashpot is stable while c dt / m < 2, i.e. about 1.1 c_bar dt / s, ~0.2 here.

Spring (term 'spring'): a linear spring from each particle of ``spring_anchor`` to its reference
position, f = -k (x - X) with k = params['spring.k'] [N/m]; its work goes to state.work['spring'].

Static arrays (model.extra): ``absorbing_area`` (n,) S_i on the flagged particles, 0 elsewhere;
``spring_anchor`` (n,) 1 on the particles the spring holds, 0 elsewhere.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .model import Model, State


def flagged(ps, target_body: int = 1) -> np.ndarray:
    """Bottom and side particles of the target body (n,) bool (boundary sets of `geometry`)."""
    sets = ps.sets
    edge = np.zeros(ps.n, bool)
    for name in ("base", "sides"):
        if name in sets:
            edge |= np.asarray(sets[name], bool)
    return edge & (np.asarray(ps.body) == target_body)


def static_arrays(ps, flat, mask=None) -> dict:
    """{'absorbing_area': (n,) S_i [m^(d-1)]} on `mask` (default: `flagged(ps)`), zero elsewhere."""
    mask = flagged(ps) if mask is None else np.asarray(mask, bool)
    d = ps.dim
    area = np.where(mask, np.asarray(ps.volume, np.float64) ** ((d - 1.0) / d), 0.0)
    return {"absorbing_area": area}


def absorbing_force(model: Model, params, state: State, v_half, m, local=None):
    """Eq. (22): (force (n, d) [N], state unchanged)."""
    z = jnp.sqrt(params["material.rho"] * params["material.E"])      # impedance [kg/(m^2 s)]
    S = jnp.asarray(model.extra["absorbing_area"], v_half.dtype)
    return -(z * S)[:, None] * v_half, state


def spring_force(model: Model, params, state: State, v_half, m, local=None):
    """Linear spring to the reference position on the particles of model.extra["spring_anchor"]
    (n,) (1 = attached): f = -k (x - X) [N], shape (n, d). Its work goes to state.work["spring"]."""
    k = params["spring.k"]
    anchor = model.extra["spring_anchor"]
    return -k * anchor[:, None] * (state.x - model.X), state


def absorbed(series) -> float:
    """Energy taken out by the absorbing boundary up to the last record [J]."""
    w = series["work"].get("absorbing")
    return 0.0 if w is None else float(-np.asarray(w)[-1])
