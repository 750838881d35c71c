"""Cubic-spline kernel of Eq. (6): normalisation, symmetry, compact support, gradient.

References are independent of jsph: scipy quadrature of the radial integral, central finite
differences in float64."""
import math

import numpy as np
import pytest
from scipy import integrate

import jax
import jax.numpy as jnp

from jsph.core import kernel

H = 1.3e-6          # any smoothing length: the tests must not depend on the units


@pytest.mark.parametrize("dim", [2, 3])
def test_integral_is_one(dim):
    """Eq. (2): the integral over the support of radius 2h is 1 within 1e-3 (scipy quad of the radial
    integral, split at q = 1 where the polynomial changes)."""
    shell = (lambda r: 2 * math.pi * r) if dim == 2 else (lambda r: 4 * math.pi * r * r)
    f = lambda r: shell(r) * float(kernel.w(np.float64(r), H, dim))
    total = sum(integrate.quad(f, a, b, epsabs=0, epsrel=1e-12)[0] for a, b in [(0, H), (H, 2 * H)])
    assert abs(total - 1.0) < 1e-3
    # and a Cartesian midpoint sum (no radial symmetry assumed), also within 1e-3
    n = 160 if dim == 2 else 60
    ax = (np.arange(n) + 0.5) / n * 4 * H - 2 * H
    g = np.meshgrid(*([ax] * dim), indexing="ij")
    r = np.sqrt(sum(c * c for c in g))
    cell = (4 * H / n) ** dim
    assert abs(float(np.sum(kernel.w(r, H, dim))) * cell - 1.0) < 1e-3


def test_normalisation_constants():
    """C = 1/(pi h^3) in 3D and 10/(7 pi h^2) in 2D (Eq. (6)); other dimensions refused."""
    assert kernel.normalisation(3, H) == pytest.approx(1 / (math.pi * H**3), rel=1e-15)
    assert kernel.normalisation(2, H) == pytest.approx(10 / (7 * math.pi * H**2), rel=1e-15)
    with pytest.raises(ValueError):
        kernel.normalisation(1, H)


@pytest.mark.parametrize("dim", [2, 3])
def test_symmetry_and_compact_support(dim):
    """Eq. (3): W(d) = W(-d), grad W(-d) = -grad W(d); Eq. (5): W = 0 and grad W = 0 for r >= 2h,
    W > 0 inside; W is continuous at q = 1 and decreasing."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, dim)) * H
    r = np.linalg.norm(d, axis=1)
    np.testing.assert_array_equal(kernel.w(r, H, dim), kernel.w(np.linalg.norm(-d, axis=1), H, dim))
    np.testing.assert_allclose(kernel.grad_w(-d, H, dim), -np.asarray(kernel.grad_w(d, H, dim)),
                               rtol=0, atol=0)
    out = np.array([2.0, 2.0 + 1e-12, 2.5, 10.0]) * H
    assert np.all(np.asarray(kernel.w(out, H, dim)) == 0)
    assert np.all(np.asarray(kernel.dw_dr(out, H, dim)) == 0)
    inside = np.linspace(0, 1.999, 400) * H
    wi = np.asarray(kernel.w(inside, H, dim))
    assert np.all(wi > 0) and np.all(np.diff(wi) < 0)
    eps = 1e-9 * H
    assert kernel.w(H - eps, H, dim) == pytest.approx(float(kernel.w(H + eps, H, dim)), rel=1e-7)


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_against_finite_differences(dim):
    """dw/dr and grad W against central differences of w (float64), and grad W = 0 at d = 0
    with a finite JAX gradient there (the double-where)."""
    rng = np.random.default_rng(1)
    r = rng.uniform(0.02, 1.98, 300) * H
    e = 1e-7 * H
    fd = (np.asarray(kernel.w(r + e, H, dim)) - np.asarray(kernel.w(r - e, H, dim))) / (2 * e)
    scale = abs(float(kernel.dw_dr(0.66 * H, H, dim)))
    np.testing.assert_allclose(kernel.dw_dr(r, H, dim), fd, rtol=0, atol=1e-6 * scale)
    d = rng.normal(size=(200, dim)) * 0.8 * H
    g = np.asarray(kernel.grad_w(d, H, dim))
    for a in range(dim):
        dp, dm = d.copy(), d.copy()
        dp[:, a] += e
        dm[:, a] -= e
        fda = (np.asarray(kernel.w(np.linalg.norm(dp, axis=1), H, dim))
               - np.asarray(kernel.w(np.linalg.norm(dm, axis=1), H, dim))) / (2 * e)
        np.testing.assert_allclose(g[:, a], fda, rtol=0, atol=1e-6 * scale)
    z = jnp.zeros((1, dim))
    assert np.all(np.asarray(kernel.grad_w(z, H, dim)) == 0)
    jac = jax.jacfwd(lambda x: kernel.grad_w(x, H, dim))(z)
    assert np.all(np.isfinite(np.asarray(jac)))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_preserved(dtype):
    r = jnp.linspace(0, 2.5, 11, dtype=dtype) * H
    assert kernel.w(r, H, 3).dtype == dtype
    assert kernel.dw_dr(r, H, 3).dtype == dtype
