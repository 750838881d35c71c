"""Cubic-spline SPH kernel, Eq. (6) of Profizi et al. 2016 (doi:10.1016/j.crme.2016.02.001).

    w(r, h) = C * { 3/2 [2/3 - q^2 + q^3/2]   0 <= q <= 1
                  { 1/4 (2 - q)^3             1 <  q <  2
                  { 0                         otherwise,       q = r / h

with C = 1/(pi h^3) in 3D and 10/(7 pi h^2) in 2D, so that the kernel integrates to one over
its support of radius 2h.

Every function works on numpy and jax arrays alike (it only uses `xp`-agnostic operators through
`jnp`), is elementwise in `r`, and returns the same dtype as `r`.
"""
from __future__ import annotations

import math

import jax.numpy as jnp


def normalisation(dim: int, h: float) -> float:
    """The constant C of Eq. (6) for a 2D (plane) or 3D kernel of smoothing length h."""
    if dim == 3:
        return 1.0 / (math.pi * h**3)
    if dim == 2:
        return 10.0 / (7.0 * math.pi * h**2)
    raise ValueError(f"kernel dimension must be 2 or 3, got {dim}")


def w(r, h: float, dim: int):
    """Kernel value w(r, h) of Eq. (6); r >= 0 in metres, result in 1/m^dim."""
    q = r / h
    inner = 1.5 * (2.0 / 3.0 - q**2 + 0.5 * q**3)
    outer = 0.25 * jnp.clip(2.0 - q, 0.0, None) ** 3
    return normalisation(dim, h) * jnp.where(q <= 1.0, inner, outer)


def dw_dr(r, h: float, dim: int):
    """Radial derivative dw/dr of Eq. (6), in 1/m^(dim+1); zero at r = 0 and beyond 2h."""
    q = r / h
    inner = 1.5 * (-2.0 * q + 1.5 * q**2)
    outer = -0.75 * jnp.clip(2.0 - q, 0.0, None) ** 2
    return normalisation(dim, h) / h * jnp.where(q <= 1.0, inner, outer)


def grad_w(d, h: float, dim: int):
    """Gradient of w(|d|) with respect to d, shape (..., dim). Safe (zero) at d = 0."""
    r2 = jnp.sum(d * d, axis=-1, keepdims=True)
    safe = r2 > 0
    r = jnp.sqrt(jnp.where(safe, r2, 1.0))
    return jnp.where(safe, dw_dr(r, h, dim) * d / r, 0.0)
