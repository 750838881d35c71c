"""Cohesive laws and the bookkeeping of Eq. (13) on the two-mass problem of §3.1, against
references computed here, independently of jsph (closed forms and scipy's solve_ivp):

- adhesion.law = "exponential" (initially rigid, t = sigma_c exp(-delta_max/delta_c),
  G_c = sigma_c delta_c): a pull-off takes G_c S out of the bodies at dt and dt/4; the rebound and
  the breaking time match a scipy solution of the same law; a link held at half its strength for
  10^5 steps consumes nothing;
- adhesion.work = "predicted" / "gap" with a finite cap reproduce the Dugdale reference; "gap"
  with no cap is a weld whose loss goes to adhesion_hidden_dissipation (closed form);
- adhesion.relink: a broken pair back in contact links again;
- impact.temperature and the activation keys: what they set, and their errors.
"""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jsph
import jsph.physics.model
from jsph.runs import calibrate, driver
from jsph.physics import contact
from jsph.diagnostics import make_observe
from jsph.scenes.scene import SceneError
from jsph.step import make_step, rollout

M, m, V0 = 1.0, 2.0, -1.0
V1, v1 = (M - m) / (M + m) * V0, 2 * M / (M + m) * V0      # Eq. (14): just after the impact
MU = M * m / (M + m)
X_BREAK = math.log(1e3)    # the law's documented break opening, in units of delta_c


def exponential_reference(G, Fc, k, t_end=12.0):
    """solve_ivp of the opening phase under the initially rigid exponential law: while the gap
    opens the link pulls with F = Fc exp(-gap/delta_c) (S = 1), delta_c = G/Fc; it breaks at
    gap = X_BREAK delta_c; if the gap stops opening first, the result says so."""
    dc = G / Fc

    def f(t, y):
        U, V, u, v = y
        F = Fc * math.exp(-(U - u) / dc)
        return [V, -F / M, v, (F - k * u) / m]
    brk = lambda t, y: (y[0] - y[2]) - X_BREAK * dc
    brk.terminal, brk.direction = True, 1
    stop = lambda t, y: y[1] - y[3]
    stop.terminal, stop.direction = True, -1
    s = solve_ivp(f, (0.0, t_end), [0.0, V1, 0.0, v1], events=[brk, stop], rtol=1e-11, atol=1e-12,
                  max_step=1e-3)
    y = s.y[:, -1]
    return {"separated": bool(s.t_events[0].size), "t": float(s.t[-1]), "V": float(y[1]),
            "gap": float(y[0] - y[2])}


def two_mass(sets, dt=1e-3, t_end=12.0):
    flat = jsph.load_scene("two-mass", [("run.t_end", t_end), ("run.dt", dt)] + list(sets))
    sim = jsph.build(flat)
    return driver.run(sim, progress=False)


@pytest.mark.parametrize("dt", [1e-3, 2.5e-4])
def test_exponential_pull_off_takes_G_c_S(dt):
    """k = 0, F_c = 0.5, G_c = 0.2 < the relative kinetic energy 1/3: the link breaks. The energy
    taken out of the two masses (their kinetic energy before minus after, measured on the
    velocities, not on the link's own books) is G_c S (1 - 1e-3, the tail past the break)."""
    G = 0.2
    r = two_mass([("adhesion.law", "exponential"), ("adhesion.sigma_c", 0.5), ("adhesion.G_c", G)],
                 dt=dt)
    s = r.summary
    assert s["separated"]
    v = np.asarray(r.state.v)[:, 2]
    lost = 0.5 * M * V1**2 + 0.5 * m * v1**2 - (0.5 * M * v[0] ** 2 + 0.5 * m * v[1] ** 2)
    assert lost == pytest.approx(G * (1 - 1e-3), rel=0.02)
    assert s["adhesion_energy_consumed"] == pytest.approx(G * (1 - 1e-3), rel=0.02)


@pytest.mark.parametrize("k, Fc", [(0.0, 0.5), (0.5, 1.0)])
def test_exponential_two_mass_matches_scipy(k, Fc):
    G = 0.2
    ref = exponential_reference(G, Fc, k)
    assert ref["separated"]
    r = two_mass([("adhesion.law", "exponential"), ("adhesion.sigma_c", Fc), ("adhesion.G_c", G),
                  ("spring.k", k)])
    s = r.summary
    assert s["separated"]
    assert s["rebound_velocity"] == pytest.approx(ref["V"], rel=2e-2)
    assert ref["t"] <= s["separation_time"] + 1e-9 <= ref["t"] + 0.02 * ref["t"]
    if k > 0.0:
        # The strength lags the opening by one step: first order in dt. Halving dt halves the
        # error, and the Richardson extrapolation 2 V(dt/2) - V(dt) meets the reference.
        s2 = two_mass([("adhesion.law", "exponential"), ("adhesion.sigma_c", Fc),
                       ("adhesion.G_c", G), ("spring.k", k)], dt=5e-4).summary
        e1, e2 = s["rebound_velocity"] - ref["V"], s2["rebound_velocity"] - ref["V"]
        assert 1.8 < e1 / e2 < 2.2
        assert 2 * s2["rebound_velocity"] - s["rebound_velocity"] == pytest.approx(ref["V"], rel=1e-3)
    if k == 0.0:   # free masses: momentum and energy give the closed form of Eqs. (14)-(19)
        c = 1 / M + 1 / m
        closed = -1 / 3 + (2 / 3) * math.sqrt(1 - 2 * G * (1 - 1e-3) * c)
        assert ref["V"] == pytest.approx(closed, rel=1e-6)


def test_exponential_opening_stopped_by_the_spring_matches_scipy():
    """k = 0.5, F_c = 0.5: the spring stops the opening before the break (scipy: gap 1.49 at
    t = 3.25); the largest gap and its time agree."""
    ref = exponential_reference(0.2, 0.5, 0.5)
    assert not ref["separated"]
    r = two_mass([("adhesion.law", "exponential"), ("adhesion.sigma_c", 0.5), ("spring.k", 0.5)],
                 t_end=ref["t"] + 0.5)
    assert r.summary["max_gap"] == pytest.approx(ref["gap"], rel=1e-2)
    t, gap = np.asarray(r.series["t"]), np.asarray(r.series["mean_gap"])
    assert t[np.argmax(gap)] == pytest.approx(ref["t"], rel=1e-2)


def test_exponential_link_that_stops_the_opening_holds():
    """G_c = 0.4 > 1/3: the law stops the pair at gap = -delta_c ln(1 - (1/3)/G_c) (energy) and
    holds it; M then moves with m at the common velocity (M V1 + m v1)/(M + m) = -1/3."""
    G, Fc = 0.4, 0.5
    r = two_mass([("adhesion.law", "exponential"), ("adhesion.sigma_c", Fc), ("adhesion.G_c", G)])
    s = r.summary
    assert not s["separated"]
    dc = G / Fc
    gap_stop = -dc * math.log(1 - (0.5 * MU * (V1 - v1) ** 2) / G)
    assert s["max_gap"] == pytest.approx(gap_stop, rel=1e-2)
    assert s["final_velocity_M"] == pytest.approx(-1 / 3, rel=1e-6)
    assert s["adhesion_energy_consumed"] == pytest.approx(0.5 * MU * (V1 - v1) ** 2, rel=1e-2)


def _held_link_run(law_sets, n_steps, load_fraction=0.5):
    """Two point masses at rest, touching and linked, pulled apart by a constant force equal to
    load_fraction * F_c on each (the spring term with a tiny k anchored far away, so that
    -k (x - X) stays constant to 1e-9). Returns (state, observations)."""
    Fc = 0.5
    sets = [("run.t_end", 1.0), ("adhesion.sigma_c", Fc), ("adhesion.G_c", 0.2), ("spring.k", 1e-9)]
    sim = jsph.build(jsph.load_scene("two-mass", sets + list(law_sets)))
    model = sim.model
    x0 = model.X
    off = load_fraction * Fc / 1e-9
    X = x0.at[0, 2].add(off).at[1, 2].add(-off)        # M pulled up, m pulled down
    model = dataclasses.replace(model, X=X,
                                extra={**model.extra, "spring_anchor": jnp.ones(2, x0.dtype)})
    from jsph.step import initial_state
    p = {**sim.params, "two_mass.V0": jnp.asarray(-1.0, x0.dtype)}
    s0 = initial_state(model, p, jnp.zeros_like(x0)).replace(x=x0)
    step, observe = make_step(model), make_observe(model)
    s, obs = jax.jit(lambda s: rollout(step, p, s, n_steps, observe=observe))(s0)
    return s, jax.device_get(obs)


def test_link_held_at_half_strength_consumes_nothing():
    """A link of the exponential law held shut under half its strength for 10^5 steps books less
    than 1e-3 G_c S: it consumes only while delta_max grows, and the held gap does not open."""
    s, obs = _held_link_run([("adhesion.law", "exponential")], 100_000)
    assert bool(s.terms["contact"]["link_active"].any())
    assert float(obs["adhesion_consumed"][-1]) < 1e-3 * 0.2
    assert float(np.max(obs["mean_gap"])) < 1e-9     # no opening beyond round-off


@pytest.mark.parametrize("rule", ["impulse", "gap"])
def test_rigid_link_held_leaks_at_order_dt(rule):
    """The same hold with the rigid (Dugdale) link: every step the kicks predict an opening
    u = F w dt (F = 0.25 on each mass, w = 1/M + 1/m) that the link cancels, removing u^2/(2 w).
    Booked on the impulse this is Eq. (13)'s consumption, N F^2 w dt^2 / 2 after N steps (O(dt) per
    unit time: the rigid link's numerical breaking); booked on the actual gap change it is 0 and
    the same amount goes to adhesion_hidden_dissipation."""
    n, F, w, dt = 100_000, 0.25, 1 / M + 1 / m, 1e-3
    leak = n * F**2 * w * dt**2 / 2
    s, obs = _held_link_run([("adhesion.work", rule)], n)
    sub = s.terms["contact"]
    assert bool(sub["link_active"].any())
    booked, hidden = float(obs["adhesion_consumed"][-1]), float(sub["link_hidden"].sum())
    if rule == "impulse":
        assert booked == pytest.approx(leak, rel=1e-3)
        assert abs(hidden) < 1e-6 * leak
    else:
        assert booked < 1e-6 * leak
        assert hidden == pytest.approx(leak, rel=1e-3)


def test_exponential_link_above_strength_opens():
    """Control for the test above: at 1.5 x the strength the same link opens and breaks."""
    s, obs = _held_link_run([("adhesion.law", "exponential")], 20_000, load_fraction=1.5)
    assert not bool(s.terms["contact"]["link_active"].any())
    assert float(obs["adhesion_consumed"][-1]) == pytest.approx(0.2 * (1 - 1e-3), rel=0.02)


# ---- adhesion.work -----------------------------------------------------------------------------
def dugdale_reference_k05():
    """The Dugdale two-mass reference of tests/test_two_mass.py (k = 0.5, F_c = 0.5): 0.0858."""
    from test_two_mass import reference
    return reference(0.5, 0.5, 12.0)


@pytest.mark.parametrize("rule", ["predicted", "gap"])
def test_literal_bookings_reproduce_dugdale(rule):
    """With a cap the held gap opens at the cap, so 1/2 (Lambda^n + Lambda^n+1) dgap (predicted or
    actual) is F_c dgap, the reference's W: the same rebound as the scipy reference."""
    ref = dugdale_reference_k05()
    r = two_mass([("adhesion.work", rule), ("adhesion.sigma_c", 0.5), ("spring.k", 0.5)])
    s = r.summary
    assert ref["separated"] and s["separated"]
    assert s["rebound_velocity"] == pytest.approx(ref["V_break"], rel=1e-2)


def test_gap_booking_without_cap_is_a_weld():
    """Griffith (no cap) and the actual-gap booking: the link cancels the opening in one step, the
    gap does not change, Eq. (13) books 0 and the link holds; the relative kinetic energy
    1/2 mu (V1 - v1)^2 = 1/3 goes to adhesion_hidden_dissipation, and M moves on at -1/3."""
    r = two_mass([("adhesion.work", "gap")], t_end=1.0)
    sub = r.state.terms["contact"]
    assert bool(sub["link_active"].any())
    assert float(sub["link_W"].sum()) < 1e-12
    assert float(sub["link_hidden"].sum()) == pytest.approx(0.5 * MU * (V1 - v1) ** 2, rel=1e-9)
    assert float(r.state.v[0, 2]) == pytest.approx(-1 / 3, rel=1e-9)


def test_impulse_booking_has_no_hidden_dissipation():
    r = two_mass([("adhesion.sigma_c", 0.5), ("spring.k", 0.5)])
    assert abs(float(r.state.terms["contact"]["link_hidden"].sum())) < 1e-9


# ---- adhesion.relink ---------------------------------------------------------------------------
def test_broken_pair_relinks_when_asked():
    """The re-contact case of tests/test_contact.py with adhesion.relink = true: M thrown back onto
    m touches it (perfectly inelastic: common velocity from momentum) and links again, with a
    fresh link (W = 0, energy G_c S = 0.2)."""
    sim = jsph.build(jsph.load_scene("two-mass", [("run.t_end", 1.0), ("adhesion.relink", True)]))
    step, observe = make_step(sim.model), make_observe(sim.model)
    advance = jax.jit(lambda p, s: rollout(step, p, s, 600, observe=observe))
    s, _ = jax.jit(lambda p, s: rollout(step, p, s, 20, observe=observe))(sim.params, sim.init(sim.params))
    assert not bool(s.terms["contact"]["link_active"].any())
    v = np.asarray(s.v).copy()
    v[0, 2] = -1.0
    s = s.replace(v=jnp.asarray(v))
    v_common = (M * v[0, 2] + m * v[1, 2]) / (M + m)
    s, obs = advance(sim.params, s)
    sub = s.terms["contact"]
    assert int(np.asarray(obs["links"])[-1]) == 1
    assert bool(sub["link_active"].any()) and not bool(sub["link_broken"].any())
    assert float(sub["link_W"].sum()) == pytest.approx(0.0, abs=1e-12)
    assert float(sub["link_E"].sum()) == pytest.approx(0.2, rel=1e-12)
    assert float(s.v[0, 2]) == pytest.approx(v_common, rel=1e-9)


# ---- keys: impact.temperature, activation, errors ----------------------------------------------
COARSE = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]"]


def test_impact_temperature_sets_the_impactor_only():
    sim = jsph.build(jsph.load_scene("sphere", COARSE + ["impact.temperature=500"]))
    T = np.asarray(sim.init(sim.params).terms["sph"]["T"])
    body = np.asarray(sim.model.body)
    assert np.all(T[body == 0] == 500.0) and np.all(T[body == 1] == 300.0)


def test_activation_scales_the_bond_capacity():
    """A pair's capacity is G_c S / (1 + exp(-(phi - threshold)/width)): at phi = 0 (no plastic
    strain yet) and threshold = width ln 3 it is G_c S / 4."""
    sim = jsph.build(jsph.load_scene("sphere", COARSE + [
        "adhesion.activation='plastic_strain'", f"adhesion.activation_threshold={0.1 * math.log(3)}",
        "adhesion.activation_width=0.1"]))
    state = sim.init(sim.params)
    ns = int(sim.model.extra["contact_surf"].shape[0])
    rows = jnp.zeros((1, 1), jnp.int32)
    partner = jnp.full((1, 1), ns - 1, jnp.int32)
    E = float(contact.link_capacity(sim.model, sim.params, state, rows, partner)[0, 0])
    R = np.asarray(sim.model.extra["contact_radius"])
    S = 0.5 * math.pi * (R[0] ** 2 + R[ns - 1] ** 2)
    assert E == pytest.approx(0.02 * S / 4, rel=1e-6)


@pytest.mark.parametrize("sets, words", [
    (["adhesion.law='exponential'"], ["adhesion.sigma_c", "finite"]),
    (["adhesion.law='exponential'", "adhesion.sigma_c=1e8", "adhesion.work='gap'"],
     ["adhesion.work", "rigid"]),
    (["adhesion.activation='temperature'"], ["adhesion.activation_threshold", "missing"]),
    (["adhesion.law='bilinear'"], ["adhesion.law", "'rigid'", "'exponential'"]),
    (["adhesion.activation_width=0"], ["adhesion.activation_width", "(0, inf]"]),
    (["impact.temperature=-3"], ["impact.temperature", "(0, inf]"]),
])
def test_bad_adhesion_keys_are_named(sets, words):
    with pytest.raises(SceneError) as e:
        jsph.build(jsph.load_scene("sphere", COARSE + sets))
    for w in words:
        assert w in str(e.value), (w, str(e.value))


# ---- the sticking margin and the window calibration --------------------------------------------
DISC = ["discretization.spacing=5e-6", "run.t_end=8e-8", "numerics.precision=float64",
        "adhesion.law='exponential'", "adhesion.sigma_c=3e8", "adhesion.G_c=20", "impact.velocity=400"]


def test_sticking_margin_is_its_formula_of_the_final_state():
    """The summary's margin, recomputed here with numpy from the final state: log(B + eps) -
    log(R + eps), B = sum over active links of E - W, R = 1/2 M max(u_n, 0)^2 with u_n the normal
    velocity of the impactor's centre of mass minus that of the substrate patch (target particles
    within the impactor's footprint about its axis and 2h of the column's top), eps = 1e-6 of
    1/2 M v^2; and its sign agrees with a stick or bounce outcome."""
    r = driver.run(jsph.build(jsph.load_scene("disc2d", DISC)), progress=False)
    s, st, model = r.summary, r.state, r.sim.model
    body = np.asarray(model.body)
    m = np.asarray(jsph.physics.model.masses(model, r.sim.params))
    x, v = np.asarray(st.x), np.asarray(st.v)
    imp = body == 0
    c = (m[imp, None] * x[imp]).sum(0) / m[imp].sum()
    rho2 = ((x - c)[:, :-1] ** 2).sum(1)
    column = (~imp) & (rho2 <= rho2[imp].max())
    top = x[column, -1].max()
    patch = column & (x[:, -1] >= top - 2 * model.h)
    u = (m[imp, None] * v[imp]).sum(0) / m[imp].sum() - (m[patch, None] * v[patch]).sum(0) / m[patch].sum()
    sub = st.terms["contact"]
    act = np.asarray(sub["link_active"])
    B = float(np.sum(np.where(act, np.asarray(sub["link_E"]) - np.asarray(sub["link_W"]), 0.0)))
    M_ = m[imp].sum()
    R = 0.5 * M_ * max(u[-1], 0.0) ** 2
    eps = 1e-6 * 0.5 * M_ * 400.0**2
    assert s["bond_reserve"] == pytest.approx(B, rel=1e-9, abs=1e-30)
    assert s["rebound_energy"] == pytest.approx(R, rel=1e-9, abs=1e-30)
    assert s["sticking_margin"] == pytest.approx(math.log(B + eps) - math.log(R + eps), rel=1e-9)
    # a stuck impactor's links can absorb what it carries away; a bounced one has no link left
    if s["outcome"] == "stick":
        assert s["sticking_margin"] > 0
    if s["outcome"] == "bounce":
        assert s["sticking_margin"] < 0


def test_sticking_margin_gradient_matches_finite_differences():
    """d margin / d G_c by forward-mode AD through the whole impact (exponential law) against a
    central difference, float64."""
    from jsph.runs import gradients
    sim = jsph.build(jsph.load_scene("disc2d", DISC))
    out = gradients.check(sim, "sticking_margin", "adhesion.G_c", mode="forward", rel_step=1e-5)
    assert abs(out["ad"]) > 0
    assert out["relative_error"] < 1e-4, out


def test_sticking_margin_gradient_at_first_yield_matches_finite_differences():
    """At 300 m/s the disc's target particles make first plastic steps of dp ~ pdot0 dt, next to
    the kink of the rate factor max(pdot/pdot0, 1). The radial return must converge there: an
    unresolved root took the implicit tangent's slope from the wrong side of the kink, and the
    forward-mode d margin / d G_c departed from central differences by 1.4e-2. float64."""
    from jsph.runs import gradients
    sets = [d for d in DISC if not d.startswith("impact.velocity")]
    sim = jsph.build(jsph.load_scene("disc2d", sets + ["impact.velocity=300"]))
    out = gradients.check(sim, "sticking_margin", "adhesion.G_c", mode="forward", rel_step=1e-5)
    assert abs(out["ad"]) > 0
    assert out["relative_error"] < 1e-4, out


def test_window_loss_is_the_documented_logistic_mean():
    """loss = mean softplus(-y m / width), y = +1 inside the window (HI = inf allowed), -1 outside,
    recomputed from the margins the loss function returns; its gradient, from the same
    forward-mode pass (`calibrate.iteration`), against central differences of the loss in
    theta = log value, float64."""
    flat = jsph.load_scene("disc2d", DISC)
    vj, theta0, info = calibrate.loss_function(flat, [300.0, 700.0], window=(650.0, math.inf),
                                               width=0.5, fit=["adhesion.G_c", "adhesion.sigma_c"])
    (loss, s), g = vj(theta0)
    s, g = np.asarray(s), np.asarray(g)
    y = np.array([-1.0, 1.0])
    assert float(loss) == pytest.approx(np.mean(np.logaddexp(0.0, -y * s / 0.5)), rel=1e-12)
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 0)
    h = 1e-5
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        fd = (float(vj(theta0 + e)[0][0]) - float(vj(theta0 - e)[0][0])) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-4), (i, g, fd)


def test_calibration_fits_the_scene_model_with_its_reference_updates():
    """The fit's differentiable rollout makes the scene's reference updates inside the scan
    (`jsph.physics.traced_reference`): on a Johnson–Cook scene that re-references (the disc at
    700 m/s updates once), the summary says so, and the hard check, run by the host driver with
    its own update (numpy, k-d tree, between compiled chunks), reproduces the fit's margins at
    every velocity. Two code paths give the same numbers."""
    flat = jsph.load_scene("disc2d", DISC)
    out = calibrate.calibrate(flat, [300.0, 700.0], window=(650.0, math.inf),
                              fit=["adhesion.G_c"], iterations=0, log=None)
    assert out["scene_rereference"] is True and out["fit_rereference"] is True
    hard = [r["sticking_margin"] for r in out["hard_check"]]
    assert hard == pytest.approx(out["final_sticking_margin"], rel=1e-6, abs=1e-6)
    assert "hard_check_as_fitted" not in out


@pytest.mark.parametrize("argv, words", [
    (["--window", "700:600"], ["--window", "LO < HI"]),
    (["--window", "fast"], ["--window", "LO:HI"]),
    (["--window", "650:inf", "--param", "adhesion.relaxation"], ["--param", "adhesion.G_c"]),
    (["--window", "650:inf", "--width", "0"], ["--width", "> 0"]),
])
def test_calibrate_cli_bad_input(argv, words, capsys):
    from jsph.cli import cli
    code = cli.main(["calibrate", "disc2d", "--velocities", "300,700", *argv])
    err = capsys.readouterr().err
    assert code != 0
    for w in words:
        assert w in err, (w, err)
