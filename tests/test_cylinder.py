"""Coarse cylinder impact (§3.3) at 5 um spacing (the paper: 1.25 um): scale invariance without
adhesion, no interpenetration, energy closure, the size effect with adhesion, and the candidate
list rebuild frequency not changing the result."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsph
from jsph.runs import driver
from jsph.diagnostics import total_energy

BASE = [("discretization.spacing", 5e-6), ("numerics.precision", "float64"),
        ("geometry.gap", 0.01)]
# At 5 um the interface holds ~21 links instead of the paper's few hundred and every link is
# 16x larger, so G_c = 0.02 J/m^2 is far too weak to hold the impactor in a CI-sized run. The
# adhesion tests raise G_c to 3 J/m^2; by the scaling argument of §3.2 (kinetic ~ L^3, adhesion
# ~ G_c L^2) this is the same problem as a 150x smaller cylinder with G_c = 0.02.
G_STRONG = 3.0


def run(scale, adhesion, t_end, extra=(), G_c=None):
    flat = jsph.load_scene("cylinder", BASE + [("geometry.scale", scale),
                                               ("adhesion.enabled", adhesion),
                                               ("run.t_end", t_end * scale)] + list(extra))
    sim = jsph.build(flat)
    p = dict(sim.params)
    if G_c is not None:
        p["adhesion.G_c"] = jnp.asarray(G_c, jnp.float64)
    res = driver.run(sim, p, progress=False)
    return sim, res


@pytest.fixture(scope="module")
def elastic():
    return {s: run(s, False, 4e-8) for s in (1.0, 10.0)}


@pytest.fixture(scope="module")
def sticky():
    out = {s: run(s, True, 6e-8, [("contact.rebuild_every", 20)], G_STRONG) for s in (1.0, 10.0)}
    out["every_step"] = run(1.0, True, 6e-8, [("contact.rebuild_every", 1)], G_STRONG)
    return out


def test_rebound_scale_free_without_adhesion(elastic):
    v1 = elastic[1.0][1].summary["rebound_velocity"]
    v10 = elastic[10.0][1].summary["rebound_velocity"]
    assert v1 > 5.0                                   # it did rebound (paper: 12 m/s)
    assert v10 == pytest.approx(v1, rel=1e-2)


def test_no_interpenetration(elastic):
    for scale, (sim, res) in elastic.items():
        assert res.summary["min_gap_over_spacing"] > -0.01
        assert res.series["contacts"].max() > 0


def test_energy_closes(elastic):
    for scale, (sim, res) in elastic.items():
        tot = np.asarray(total_energy(res.series))
        assert np.max(np.abs(tot - tot[0])) < 0.02 * tot[0]


def test_size_effect_with_adhesion(sticky):
    s1, s10 = sticky[1.0][1].summary, sticky[10.0][1].summary
    assert s1["stuck_nodes_end"] > s10["stuck_nodes_end"]
    assert s1["sticks"] and not s10["sticks"]
    assert s1["rebound_velocity"] < s10["rebound_velocity"]
    assert s1["adhesion_energy_consumed_fraction"] < s10["adhesion_energy_consumed_fraction"]
    for s in (s1, s10):
        assert 0.0 <= s["stuck_fraction_of_max"] <= 1.0
        f = s["adhesion_energy_consumed"] / s["adhesion_energy_formed"]
        assert f == pytest.approx(s["adhesion_energy_consumed_fraction"])


def test_rebuild_frequency_does_not_change_links(sticky):
    (_, a), (_, b) = sticky[1.0], sticky["every_step"]
    ca, cb = a.state.terms["contact"], b.state.terms["contact"]
    assert int(cb["rebuilds"]) > 5 * int(ca["rebuilds"])
    for key in ("link_j", "link_active", "link_broken"):
        np.testing.assert_array_equal(np.asarray(ca[key]), np.asarray(cb[key]))
    np.testing.assert_allclose(a.series["adhesion_consumed"], b.series["adhesion_consumed"],
                               rtol=1e-9, atol=1e-25)
    np.testing.assert_array_equal(a.series["stuck_nodes"], b.series["stuck_nodes"])
    assert a.summary["rebound_velocity"] == pytest.approx(b.summary["rebound_velocity"], rel=1e-9)
