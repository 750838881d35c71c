"""Total-Lagrangian SPH with normalized kernel gradients (§2.1; Vignjevic & Campbell 2009,
doi:10.1007/978-0-387-84878-0_12; Ganzenmüller 2015, doi:10.1016/j.cma.2014.12.005).

With gw_ij = V_j grad W(X_i - X_j) and the correction L_i = B_i^{-T} of `model.reference_arrays`:

    F_i = sum_j (x_j - x_i) (x) L_i gw_ij                           deformation gradient
    f_i = V_i sum_j (P_i L_i + P_j L_j) gw_ij                        internal force

The force is minus the derivative of the discrete strain energy sum_i V_i psi(F_i) with respect to
x_i (symmetric neighbour lists), so a pair's contributions are equal and opposite and a
frame-invariant energy conserves linear and angular momentum.

Shapes: n particles, K neighbour slots, d = dim. Every function is pure and jit/vmap/grad-safe.
"""
from __future__ import annotations

import jax.numpy as jnp

from .model import Model, gather


def deformation_gradient(model: Model, x):
    """F (n, d, d) from current positions x (n, d)."""
    dx = gather(x, model.nbr) - x[:, None, :]                     # x_j - x_i, (n, K, d)
    G = jnp.einsum("ika,ikb->iab", dx, model.gw)                  # sum (x_j - x_i) (x) gw_ij
    return G @ jnp.swapaxes(model.L, 1, 2)


def velocity_gradient_rate(model: Model, v):
    """dF/dt (n, d, d) from velocities v (n, d): the same corrected gradient applied to v."""
    return deformation_gradient(model, v)


def internal_force(model: Model, P):
    """Nodal internal forces (n, d) from the first Piola–Kirchhoff stress P (n, d, d) [Pa]."""
    A = P @ model.L                                                # (n, d, d) P_i L_i
    Aj = gather(A, model.nbr)                                      # (n, K, d, d)
    own = jnp.einsum("iab,ib->ia", A, model.gw_sum)
    nb = jnp.einsum("ikab,ikb->ia", Aj, model.gw)
    return model.volume[:, None] * (own + nb)


def _unit(d):
    r2 = jnp.sum(d * d, axis=-1, keepdims=True)
    ok = r2 > 0
    r = jnp.sqrt(jnp.where(ok, r2, 1.0))
    return jnp.where(ok, d / r, 0.0), jnp.where(ok, r, 0.0)[..., 0]


def hourglass_force(model: Model, x, F, E, alpha):
    """Ganzenmüller (2015) hourglass control: penalises the part of each pair's separation that the
    particle's own F does not predict,

        f_i = sum_j 1/2 alpha E V_i V_j W_ij / |X_ij|^2 * ((F_i + F_j) X_ij - 2 x_ij) . x^_ij  (-x^_ij)

    with X_ij = X_j - X_i, x_ij = x_j - x_i. Zero for any affine motion; central and pairwise
    antisymmetric, so momentum (linear and angular) is conserved. alpha is dimensionless."""
    Xij = gather(model.X, model.nbr) - model.X[:, None, :]
    xij = gather(x, model.nbr) - x[:, None, :]
    Fj = gather(F, model.nbr)
    pred = jnp.einsum("ikab,ikb->ika", F[:, None] + Fj, Xij)
    e, _ = _unit(xij)
    delta = jnp.sum((pred - 2.0 * xij) * e, axis=-1)              # (n, K), delta_i + delta_j
    R2 = jnp.where(model.nbr_mask, jnp.sum(Xij * Xij, axis=-1), 1.0)
    Vj = gather(model.volume, model.nbr)
    c = 0.5 * alpha * E * model.volume[:, None] * Vj * model.w_ref / R2
    c = jnp.where(model.nbr_mask, c, 0.0)
    return -jnp.sum((c * delta)[..., None] * e, axis=1)


def viscosity_force(model: Model, x, v, mass, rho, c0, alpha, beta):
    """Monaghan artificial viscosity on approaching pairs, evaluated with the reference kernel
    slope along the current pair direction (as in LAMMPS SMD's TLSPH):

        mu_ij = h v_ij.x_ij / (|x_ij|^2 + 0.01 h^2),  Pi_ij = (-alpha c0 mu_ij + beta mu_ij^2)/rho
        f_i = -sum_j m_i m_j Pi_ij dW/dr(R_ij) x^_ij,   only where v_ij.x_ij < 0

    x_ij = x_i - x_j, v_ij = v_i - v_j. Central and antisymmetric in the pair."""
    h = model.h
    xij = x[:, None, :] - gather(x, model.nbr)
    vij = v[:, None, :] - gather(v, model.nbr)
    e, r = _unit(xij)
    vr = jnp.sum(vij * xij, axis=-1)
    mu = h * vr / (r * r + 0.01 * h * h)
    pi = jnp.where((vr < 0) & model.nbr_mask, (-alpha * c0 * mu + beta * mu * mu) / rho, 0.0)
    mj = gather(mass, model.nbr)
    return -jnp.sum((mass[:, None] * mj * pi * model.dwdr_ref)[..., None] * e, axis=1)
