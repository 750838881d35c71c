"""The reference-configuration update inside a differentiated rollout
(`jsph.physics.traced_reference`) against the host's update (`plasticity.rereference`: numpy
and a k-d tree, between the driver's compiled chunks), and its derivative against finite
differences of the driver's runs."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsph
from jsph.core.errors import ERR_DISTORTION, ERR_NEIGHBOR_OVERFLOW
from jsph.physics import traced_reference
from jsph.physics.reference import reference_fields
from jsph.runs import driver, gradients
from tests.test_cohesive import DISC

DISC700 = DISC + ["impact.velocity=700"]       # the disc updates its reference once


def _distorted_lattice(dim, seed=0):
    """Two bodies of a jittered, sheared lattice (spacing 1), h = 1.2: an irregular reference."""
    rng = np.random.default_rng(seed)
    side = 7 if dim == 3 else 12
    g = np.stack(np.meshgrid(*[np.arange(side)] * dim, indexing="ij"), -1).reshape(-1, dim)
    X = g + 0.15 * rng.standard_normal(g.shape)
    X[:, 0] += 0.2 * X[:, -1]                                     # shear
    body = (g[:, 0] >= side // 2).astype(np.int32)                # no pair across the cut
    vol = 1.0 + 0.1 * rng.random(len(X))
    return X, vol, body, 1.2


@pytest.mark.parametrize("dim", [2, 3])
def test_traced_neighbours_and_kernel_data_equal_the_host_build(dim):
    """The cell-list neighbours equal the k-d tree's (same slots, same order) and L and the
    pair weights equal the numpy build to 1e-12, on an irregular two-body configuration."""
    X, vol, body, h = _distorted_lattice(dim)
    host = reference_fields(X, vol, body, h, None, jnp.float64, native=False)
    K = host["nbr"].shape[1]
    model_like = type("M", (), {"X": X, "h": h, "capacity": K})()
    sizes = traced_reference.plan(model_like)
    idx, mask, need, cells = traced_reference.neighbor_list(
        jnp.asarray(X), jnp.asarray(body), h, K, sizes["cell_capacity"])
    assert int(need) <= K and int(cells) <= sizes["cell_capacity"]
    np.testing.assert_array_equal(np.asarray(idx), np.asarray(host["nbr"]))
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(host["nbr_mask"]))
    L, pairs, det = traced_reference.kernel_data(jnp.asarray(X), jnp.asarray(vol), idx, mask, h)
    assert float(jnp.min(det)) > 1e-8
    np.testing.assert_allclose(np.asarray(L), np.asarray(host["L"]), rtol=0, atol=1e-12)
    for k in ("g", "c", "gsum", "hg", "dwdr"):
        np.testing.assert_allclose(np.asarray(pairs[k]), np.asarray(host["pairs"][k]),
                                   rtol=1e-12, atol=1e-12 * float(np.abs(host["pairs"][k]).max()))
    np.testing.assert_array_equal(np.asarray(pairs["j"]), np.asarray(host["pairs"]["j"]))


def test_overflow_is_flagged_and_keeps_the_reference():
    """A configuration compressed to 0.6 of its size needs more neighbour slots than the
    model's capacity: the update sets ERR_NEIGHBOR_OVERFLOW, leaves ERR_DISTORTION set and the
    reference data as they were: never a silently truncated list; the outcomes of a rollout
    that went on from there are NaN."""
    sim = jsph.build(jsph.load_scene("disc2d", DISC700))
    state = sim.init(sim.params)
    state = state.replace(x=0.6 * state.x,
                          terms={**state.terms, "reference": traced_reference.carried(sim.model)},
                          error=jnp.asarray(int(ERR_DISTORTION), jnp.int32))
    sizes = traced_reference.plan(sim.model)
    out = jax.jit(lambda s: traced_reference.update(sim.model, s, sizes))(state)
    assert int(out.error) & int(ERR_NEIGHBOR_OVERFLOW) and int(out.error) & int(ERR_DISTORTION)
    np.testing.assert_array_equal(np.asarray(out.terms["reference"]["L"]), np.asarray(sim.model.L))
    assert "neighbour slots" in driver.describe_error(sim, out)
    # a rollout that went on from the kept reference marks its outcomes NaN (callers then stop)
    assert np.isnan(float(gradients._failed_update(out, {"m": jnp.asarray(1.0)})["m"]))


def test_rollout_follows_the_driver_through_its_reference_update_and_differentiates_it():
    """The disc at 700 m/s updates its reference once. The differentiated rollout (one scan,
    traced update) gives the driver's outcomes (host update between chunks) to 1e-9 (without
    the update its margin is 0.36 lower), and its forward derivative of the sticking margin in
    G_c equals a central difference of two driver runs. (The batched rollout of a calibration,
    `outcomes_batch`, is checked against the driver in
    test_cohesive.py::test_calibration_fits_the_scene_model_with_its_reference_updates.)"""
    flat = jsph.load_scene("disc2d", DISC700)
    sim = jsph.build(flat)
    r = driver.run(sim, progress=False)
    assert r.summary["rereferences"] == 1
    out = jax.jit(lambda p: gradients.outcomes(sim, p))(sim.params)
    for k in ("sticking_margin", "rebound_velocity", "max_plastic_strain"):
        assert float(out[k]) == pytest.approx(r.summary[k], rel=1e-9, abs=1e-12), k
    g0 = float(flat["adhesion.G_c"])
    f = lambda x: gradients.outcomes(sim, {**sim.params, "adhesion.G_c": x})["sticking_margin"]
    _, ad = jax.jit(lambda x: jax.jvp(f, (x,), (jnp.ones_like(x),)))(sim.params["adhesion.G_c"])
    step = 1e-4 * g0
    hard = [driver.run(jsph.build({**flat, "adhesion.G_c": g0 + s}), progress=False)
            .summary["sticking_margin"] for s in (step, -step)]
    assert float(ad) == pytest.approx((hard[0] - hard[1]) / (2 * step), rel=1e-4)
