"""The impact outcome (jsph.physics.outcome) and the symmetry of a normal impact, on a coarse
elastic sphere: R = 17 µm at 5 µm spacing (209 particles) onto a 60 x 60 x 25 µm block, 20 m/s. At
this radius over spacing the sphere's lowest point is a single particle, as at the paper's
resolution (R = 12.5 µm at 2.5 µm), so where that particle lands on the target's top layer matters.

- a free elastic bounce is a "bounce"; a huge G_c holds it ("stick", though it swings on its
  links); a run stopped while the bodies are pressed together is "not_separated";
- the relative rebound velocity is the lab velocity minus the substrate patch's velocity, both
  recomputed here from the final state by the definition in jsph.physics.outcome's docstring;
- sticks_paper is stuck_end / stuck_max > 1 % of the recorded stuck_nodes series;
- a normal impact of a body symmetric about its centre of mass, landing over a symmetric point of
  the target (geometry.placement = "symmetric"), keeps its lateral momentum and spin at zero; the
  same body landing 0.43 spacings off a target particle's top ("centred") does not.
"""
import numpy as np
import pytest

import jsph
from jsph.physics import contact
from jsph.runs import driver

SCENE = ["discretization.spacing=5e-6", "geometry.impactor_radius=17e-6",
         "geometry.target_size=[60e-6, 60e-6, 25e-6]", "geometry.gap=0.05",
         "material.plastic=false", "impact.velocity=20", "adhesion.enabled=false"]
R = 17e-6


def run(*sets):
    sim = jsph.build(jsph.load_scene("sphere", SCENE + list(sets)))
    return driver.run(sim, progress=False)


@pytest.fixture(scope="module")
def bounce():
    return run("run.t_end=1.6e-7")


@pytest.fixture(scope="module")
def centred():
    return run("run.t_end=1.6e-7", 'geometry.placement="centred"')


@pytest.fixture(scope="module")
def stick():
    return run("run.t_end=1.6e-7", "adhesion.enabled=true", "adhesion.G_c=1000.0")


def _final_motion(res):
    """(v_c, v_patch, omega) from the final state, by the definitions of jsph.physics.outcome."""
    m = res.sim.model
    x = np.asarray(res.state.x, float)
    v = np.asarray(res.state.v, float)
    mass = float(res.sim.params["material.rho"]) * np.asarray(m.volume, float)
    imp = np.asarray(m.body) == 0
    M = mass[imp].sum()
    c = (mass[imp, None] * x[imp]).sum(0) / M
    vc = (mass[imp, None] * v[imp]).sum(0) / M
    lat2 = ((x[:, :2] - c[:2]) ** 2).sum(1)
    column = ~imp & (lat2 <= lat2[imp].max())
    top = x[column, 2].max()
    patch = column & (x[:, 2] >= top - 2.0 * m.h)
    v_patch = (mass[patch, None] * v[patch]).sum(0) / mass[patch].sum()
    r, u = x[imp] - c, v[imp] - vc
    L = (mass[imp, None] * np.cross(r, u)).sum(0)
    inertia = sum(mk * (rk @ rk * np.eye(3) - np.outer(rk, rk)) for mk, rk in zip(mass[imp], r))
    return vc, v_patch, np.linalg.solve(inertia, L)


def test_free_elastic_impact_bounces(bounce):
    s = bounce.summary
    assert s["outcome"] == "bounce"
    assert s["separating"] and s["links_active"] == 0
    assert s["rebound_velocity_relative"] > 0.0
    assert not s["sticks"] and not s["sticks_paper"]


def test_relative_velocity_is_lab_minus_substrate(bounce, stick):
    for res in (bounce, stick):
        s = res.summary
        vc, v_patch, omega = _final_motion(res)
        np.testing.assert_allclose(s["rebound_vector"], vc, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s["substrate_velocity"], v_patch, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(s["rebound_vector_relative"], vc - v_patch, rtol=1e-4, atol=1e-5)
        assert s["rebound_velocity_relative"] == pytest.approx(vc[2] - v_patch[2], rel=1e-4, abs=1e-5)
        np.testing.assert_allclose(s["impactor_spin"], omega, rtol=1e-3, atol=1e-3 * 20.0 / R)
    # the bounce leaves the substrate moving: the relative and lab rebounds differ
    s = bounce.summary
    assert abs(s["substrate_velocity"][2]) > 0.0


def test_huge_adhesion_energy_sticks(stick):
    s = stick.summary
    assert s["outcome"] == "stick"
    assert s["links_active"] > 0 and s["stuck_nodes_end"] > 0
    assert s["sticks_paper"]
    # held by its links: what is left of its motion relative to the substrate is less than the
    # energy they can still absorb (it swings on them, |u| is not small)
    m = stick.sim.model
    M = float(stick.sim.params["material.rho"]) * float(np.asarray(m.volume)[np.asarray(m.body) == 0].sum())
    assert 0.5 * M * s["rebound_velocity_relative"] ** 2 <= s["adhesion_energy_available"]


def test_stopped_mid_contact_is_not_separated():
    s = run("run.t_end=9e-8").summary
    assert s["outcome"] == "not_separated"
    assert not s["separating"]


def test_sticks_paper_follows_the_series(bounce, stick):
    for res in (bounce, stick):
        s = res.summary
        series = np.asarray(res.series["stuck_nodes"])
        assert s["stuck_nodes"] == series.tolist()
        np.testing.assert_allclose(s["stuck_nodes_t"], np.asarray(res.series["t"]))
        end, most = series[-1], series.max()
        assert s["stuck_nodes_end"] == end and s["stuck_nodes_max"] == most
        assert s["sticks_paper"] == (most > 0 and end / most > 0.01)
    # the two readings of §4.4's 1 % part ways when few nodes stay stuck of many: 1 node of
    # 40 at most is 2.5 % of the most (sticks_paper) but 0.5 % of the 209 impactor nodes
    sim = stick.sim
    fake = dict(stick.series)
    fake["stuck_nodes"] = np.array([0, 5, 40, 12, 1])
    fake["t"] = np.arange(5) * 1e-9
    for k in ("adhesion_consumed", "adhesion_formed", "adhesion_available", "links", "mean_gap",
              "min_gap", "contact_residual", "contact_iterations"):
        fake[k] = np.asarray(stick.series[k])[:5]
    f = contact.summarize(sim, sim.params, stick.state, fake)
    assert f["sticks_paper"] and not f["sticks"]
    assert f["stuck_fraction_of_max"] == pytest.approx(1 / 40)


def test_normal_impact_keeps_lateral_momentum_and_spin_zero(bounce, centred):
    """Reference: symmetry. The sphere (HCP, cut about a lattice site) is symmetric under the
    3-fold rotation about its vertical axis and the x mirror; over a 3-fold hollow of the
    target's top layer the whole HCP stack shares both, so the lateral force and every torque
    about the centre of mass vanish. What breaks it is the target's square outline and float32
    round-off: the bound is 1 % of the normal rebound, for the lateral velocity and for the spin's
    surface speed |omega| R. The centred placement, whose lowest particle lands on the flank of a
    target pinball, exceeds it."""
    s = bounce.summary
    vn = s["rebound_velocity_relative"]
    assert vn > 5.0
    lateral = np.hypot(*s["rebound_vector"][:2])
    assert lateral < 0.01 * vn, s["rebound_vector"]
    assert np.linalg.norm(s["impactor_spin"]) * R < 0.01 * vn, s["impactor_spin"]
    # the lateral momentum through the whole run, not only at the end
    v_lat = np.linalg.norm(np.asarray(bounce.series["com_velocity"])[:, 0, :2], axis=1)
    assert v_lat.max() < 0.01 * vn
    c = centred.summary
    assert np.hypot(*c["rebound_vector"][:2]) > 0.01 * c["rebound_velocity_relative"], c["rebound_vector"]


def test_crater_depth_of_a_known_dent():
    """crater_depth on a constructed final state: a square lattice block (spacing 1) whose
    columns are pushed down by a paraboloid dent 2.4 (1 - r^2/36) around the axis, the whole
    block drifted by -7 along e (a free-based target moves; the depth does not), and an
    impactor above the dent. The axis column reaches one spacing, so its top is the dent at
    r = 1, and the far ring is flat: the depth is 2.4 (1 - 1/36). A target narrower than the
    impactor's axis column gives nan."""
    from types import SimpleNamespace
    from jsph.physics.outcome import crater_depth
    g = np.arange(-20, 21, dtype=float)
    X, Y, Z = np.meshgrid(g, g, np.arange(-10, 1, dtype=float), indexing="ij")
    tgt = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    r2 = tgt[:, 0] ** 2 + tgt[:, 1] ** 2
    dent = np.where(r2 < 36.0, 2.4 * (1.0 - r2 / 36.0), 0.0)
    tgt[:, 2] -= dent + 7.0
    imp = np.array([[0.3, -0.2, -5.0], [-0.3, 0.2, -4.0], [0.0, 0.0, -3.0]])
    x = np.concatenate([tgt, imp])
    is_imp = np.arange(len(x)) >= len(tgt)
    model = SimpleNamespace(spacing=1.0)
    assert crater_depth(model, x, is_imp) == pytest.approx(2.4 * (1.0 - 1.0 / 36.0), rel=1e-12)
    narrow = np.concatenate([tgt[r2 == 0], imp])
    assert np.isnan(crater_depth(model, narrow, np.arange(len(narrow)) >= int((r2 == 0).sum())))
