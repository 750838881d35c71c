"""Saint Venant–Kirchhoff hyperelasticity: objective under any rigid rotation (a rotated body has
E = 0, hence zero stress and zero energy), exact strain energy for the energy balance.

    E = (F^T F - I)/2,  S = lambda tr(E) I + 2 mu E,  P = F S,  psi = lambda/2 tr(E)^2 + mu E:E

In 2D the same formulas are plane strain (E_zz = 0). F has shape (n, d, d); P in Pa; psi in J/m^3.
The linearisation is Hooke's law, so small-strain wave speeds are c_L = sqrt((lambda+2mu)/rho)
and, in a slender bar, sqrt(E/rho).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def lame(E, nu):
    """Lamé constants (lambda, mu) [Pa] from Young's modulus E [Pa] and Poisson's ratio nu."""
    return E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), E / (2.0 * (1.0 + nu))


def green_strain(F):
    d = F.shape[-1]
    return 0.5 * (jnp.swapaxes(F, -1, -2) @ F - jnp.eye(d, dtype=F.dtype))


def svk_stress(F, lam, mu):
    """First Piola–Kirchhoff stress P (n, d, d) and energy density psi (n,)."""
    d = F.shape[-1]
    E = green_strain(F)
    trE = jnp.trace(E, axis1=-2, axis2=-1)
    S = lam * trE[..., None, None] * jnp.eye(d, dtype=F.dtype) + 2.0 * mu * E
    psi = 0.5 * lam * trE**2 + mu * jnp.sum(E * E, axis=(-2, -1))
    return F @ S, psi


def wave_speeds(E, nu, rho):
    """(P-wave speed sqrt((lambda+2mu)/rho), bar speed sqrt(E/rho)) [m/s]."""
    lam, mu = lame(E, nu)
    return jnp.sqrt((lam + 2 * mu) / rho), jnp.sqrt(E / rho)


def stress_update(model, params, sub: dict, F, v_half):
    """The material hook of `step.sph_internal` (the same signature as
    `plasticity.stress_update`): (P (n, d, d) [Pa], new sub-state, {error bit: (n,) mask}).
    Hyperelastic, so only F (n, d, d) is read; the sub-state gets the stored strain energy per
    body, strain_energy (n_bodies,) [J] = sum_i V_i psi(F_i)."""
    del v_half
    lam, mu = lame(params["material.E"], params["material.nu"])
    P, psi = svk_stress(F, lam, mu)
    sub["strain_energy"] = jax.ops.segment_sum(model.volume * psi, model.body,
                                               num_segments=model.n_bodies)
    return P, sub, {}


def first_piola(params, F):
    """Host-side P (n, d, d) [Pa] of a snapshot F (numpy), for output (`io.particle_fields`)."""
    lam, mu = lame(float(params["material.E"]), float(params["material.nu"]))
    return svk_stress(F, lam, mu)[0]

