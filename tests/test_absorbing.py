"""Absorbing boundary, Eq. (22): a plane pulse in a 2D bar of SPH particles (nu = 0, so the bar is
exactly one-dimensional, c = sqrt(E/rho) and the impedance sqrt(rho E) of Eq. (22) is the exact one
of the plane wave) reflects less than 10 % of its energy from absorbing ends, against nearly all of
it from free or fixed ends.

The initial velocity pulse v_x = v0 exp(-((X - Xc)/w)^2) in the middle of the bar splits into two
halves running to the ends; the run stops once both have reached an end and come back half-way, so
what is left in the bar (kinetic + strain energy) is what the ends reflected.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jsph.physics import boundary
from jsph import diagnostics, step as S
from jsph.core import geometry
from jsph.physics.model import build_model

E, RHO = 70e9, 2700.0
S_LAT = 1e-6
LENGTH, WIDTH = 120 * S_LAT, 4 * S_LAT


def run_bar(ends: str, dtype=jnp.float64):
    ps = geometry.rectangle(LENGTH, WIDTH, S_LAT, "sc", body=0)
    X = ps.x
    tol = 0.5 * S_LAT
    end = (X[:, 0] <= X[:, 0].min() + tol) | (X[:, 0] >= X[:, 0].max() - tol)
    terms = ["sph"]
    extra = {}
    fixed = None
    if ends == "absorbing":
        terms.append("absorbing")
        extra = boundary.static_arrays(ps, {}, mask=end)
    elif ends == "fixed":
        fixed = end
    model = build_model(ps, 1.2 * S_LAT, terms, fixed=fixed, extra=extra, dtype=dtype)
    c = np.sqrt(E / RHO)
    dt = 0.2 * S_LAT / c
    params = {"material.E": jnp.asarray(E, dtype), "material.nu": jnp.asarray(0.0, dtype),
              "material.rho": jnp.asarray(RHO, dtype), "run.dt": jnp.asarray(dt, dtype)}
    xc, w, v0 = 0.5 * (X[:, 0].min() + X[:, 0].max()), 6 * S_LAT, 1.0
    v = np.zeros_like(X)
    v[:, 0] = v0 * np.exp(-(((X[:, 0] - xc) / w) ** 2))
    state = S.initial_state(model, params, jnp.asarray(v, dtype))
    n_steps = int((0.5 * LENGTH + 0.5 * LENGTH) / c / dt)     # out to the end and half-way back
    observe = diagnostics.make_observe(model)
    step = S.make_step(model)
    final, series = jax.jit(lambda s: S.rollout(step, params, s, n_steps, observe=observe))(state)
    e0 = float(diagnostics.total_energy(observe(params, state)))
    left = float(np.sum(series["kinetic"][-1]) + np.sum(series["internal"][-1]))
    absorbed = -float(series["work"]["absorbing"][-1]) if "absorbing" in series["work"] else 0.0
    return left / e0, absorbed / e0, int(final.error)


@pytest.mark.parametrize("ends", ["free", "fixed", "absorbing"])
def test_plane_pulse_reflection(ends):
    left, absorbed, err = run_bar(ends)
    assert err == 0
    if ends == "absorbing":
        assert left < 0.10, left
        # what left the bar went through the boundary (energy balance of the absorbing term)
        assert abs(left + absorbed - 1.0) < 0.02, (left, absorbed)
    else:
        assert left > 0.95, left


def test_absorbing_area_and_flags():
    """S = V^((d-1)/d) on the target's base and side particles only."""
    ps = geometry.concat(geometry.sphere(3e-6, 1e-6, "hcp", 0),
                         geometry.box([10e-6, 10e-6, 5e-6], 1e-6, "sc", 1))
    area = boundary.static_arrays(ps, {})["absorbing_area"]
    flagged = area > 0
    assert not np.any(flagged[ps.body == 0])
    tgt = ps.body == 1
    want = (ps.sets["base"] | ps.sets["sides"]) & tgt
    np.testing.assert_array_equal(flagged, want)
    np.testing.assert_allclose(area[flagged], (1e-6) ** 2, rtol=1e-12)   # SC: s^2 faces
    assert not np.any(flagged & ps.sets["top"] & ~ps.sets["sides"])
