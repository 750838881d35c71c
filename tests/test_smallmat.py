"""jsph.core.smallmat: the closed-form determinant, inverse and solve of small matrices equal
numpy's LAPACK results, their derivatives equal those of jnp.linalg, and no program of a run
that updates its reference configuration calls LAPACK (whose batched calls can deadlock XLA's
CPU thread pool, see the module's docstring)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsph
from jsph.core import smallmat


@pytest.mark.parametrize("d", [1, 2, 3])
def test_det_inv_solve_equal_lapack(d):
    rng = np.random.default_rng(d)
    A = np.eye(d) + 0.6 * rng.standard_normal((50, d, d))
    assert np.allclose(smallmat.det(jnp.asarray(A)), np.linalg.det(A), rtol=1e-12, atol=1e-13)
    inv = np.asarray(smallmat.inv(jnp.asarray(A)))
    assert np.max(np.abs(inv - np.linalg.inv(A))) <= 1e-10 * np.max(np.abs(np.linalg.inv(A)))
    assert np.allclose(np.asarray(smallmat.adjugate(jnp.asarray(A))),
                       np.linalg.det(A)[:, None, None] * np.linalg.inv(A), rtol=1e-10, atol=1e-12)
    b = rng.standard_normal(d)
    assert np.allclose(np.asarray(smallmat.solve(jnp.asarray(A[0]), jnp.asarray(b))),
                       np.linalg.solve(A[0], b), rtol=1e-11)
    # a micrometre sphere's inertia tensor in float32 (entries ~1e-22, det ~1e-66 underflows)
    tiny = (1e-22 * A[0]).astype(np.float32)
    assert np.allclose(np.asarray(smallmat.solve(jnp.asarray(tiny), jnp.asarray(b, np.float32))),
                       np.linalg.solve(tiny.astype(np.float64), b), rtol=1e-4)
    assert np.allclose(np.asarray(smallmat.inv(jnp.asarray(tiny)[None]))[0],
                       np.linalg.inv(tiny.astype(np.float64)), rtol=1e-4)
    with pytest.raises(ValueError, match="allowed 1, 2, 3"):
        smallmat.det(jnp.zeros((2, 4, 4)))


def test_derivatives_equal_jnp_linalg():
    rng = np.random.default_rng(7)
    A = jnp.asarray(np.eye(3) + 0.3 * rng.standard_normal((20, 3, 3)))
    T = jnp.asarray(rng.standard_normal((20, 3, 3)))
    for ours, ref in ((smallmat.det, jnp.linalg.det), (smallmat.inv, jnp.linalg.inv)):
        a, b = jax.jvp(ours, (A,), (T,))[1], jax.jvp(ref, (A,), (T,))[1]
        assert float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))) < 1e-11


def test_no_lapack_call_in_a_rereferencing_step():
    """The step of a Johnson-Cook scene with its traced reference update (det F, B^-1), its
    forward and its reverse derivative lower to programs without a LAPACK custom call."""
    from jsph.physics import traced_reference
    from jsph.step import make_step
    from tests.test_traced_reference import DISC700
    sim = jsph.build(jsph.load_scene("disc2d", DISC700))
    step = traced_reference.make_step(sim.model, make_step)
    s0 = sim.init(sim.params)
    s0 = s0.replace(terms={**s0.terms, "reference": traced_reference.carried(sim.model)})
    loss = lambda p: jnp.sum(step(p, s0).v ** 2)
    for fn in (loss, jax.grad(loss)):
        text = jax.jit(fn).lower(sim.params).as_text()
        assert "lapack" not in text.lower(), "a LAPACK call remains"
