"""The two-mass adhesion problem of §3.1 (Eqs. (14)–(21), Table 1) against references computed
here, independently of jsph: the closed form for k = 0 and scipy's solve_ivp with events for the
spring case.

Reference model (the paper's §2.5 read literally): after the elastic impact the masses are linked;
while the gap tends to open the link pulls with the force F_c (Dugdale) and its work F_c * dgap
accumulates until it reaches G_C * S (S = 1) and the link breaks; while the gap tends to close
the link exerts no force. With no cap (Griffith) the link absorbs the relative kinetic energy at
once, so for G_C < mu u^2 / 2 it breaks at t = 0+ with what is left.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jsph
from jsph.runs import driver
from jsph.diagnostics import total_energy

M, m, V0, G = 1.0, 2.0, -1.0, 0.2


def closed_form_k0():
    """Eqs. (14)–(19): momentum and energy give M's velocity after the link has taken G_C."""
    return -1.0 / 3.0 + (2.0 / 3.0) * math.sqrt(1.0 - 2.0 * G * (1.0 / M + 1.0 / m))


def reference(k, Fc, t_end):
    """Piecewise solve_ivp of Eqs. (15)/(20): returns dict(separated, t_break, V_break, gap_max,
    t_gap_max, t_reopen)."""
    V1 = (M - m) / (M + m) * V0
    v1 = 2 * M / (M + m) * V0
    if math.isinf(Fc):   # Griffith: the link absorbs the relative kinetic energy at once
        mu = M * m / (M + m)
        if 0.5 * mu * (V1 - v1) ** 2 > G:
            return {"separated": True, "t_break": 0.0, "V_break": closed_form_k0()}
        raise AssertionError("not used")
    y = np.array([0.0, V1, 0.0, v1, 0.0])   # U, V (M), u, v (m), W
    t, out = 0.0, {"separated": False, "gap_max": 0.0}
    phase = "open"
    opts = dict(rtol=1e-11, atol=1e-12, max_step=0.01)
    while t < t_end:
        if phase == "open":
            def f(t, y):
                return [y[1], -Fc / M, y[3], (Fc - k * y[2]) / m, Fc * (y[1] - y[3])]
            brk = lambda t, y: y[4] - G
            brk.terminal, brk.direction = True, 1
            stop = lambda t, y: y[1] - y[3]
            stop.terminal, stop.direction = True, -1
            s = solve_ivp(f, (t, t_end), y, events=[brk, stop], **opts)
            t, y = s.t[-1], s.y[:, -1]
            out["gap_max"] = max(out["gap_max"], float(np.max(s.y[0] - s.y[2])))
            if s.t_events[0].size:
                out.update(separated=True, t_break=t, V_break=y[1])
                return out
            if s.t_events[1].size:
                out["t_gap_max"] = t
                phase = "free"
            else:
                return out
        else:
            def f(t, y):
                return [y[1], 0.0, y[3], -k * y[2] / m, 0.0]
            reopen = lambda t, y: y[1] - y[3]
            reopen.terminal, reopen.direction = True, 1
            close = lambda t, y: y[0] - y[2]
            close.terminal, close.direction = True, -1
            s = solve_ivp(f, (t, t_end), y, events=[reopen, close], **opts)
            t, y = s.t[-1], s.y[:, -1]
            if s.t_events[1].size:
                out["t_closed"] = t
                return out
            if s.t_events[0].size:
                out["t_reopen"] = t
                phase = "open"
            else:
                return out
    return out


@pytest.fixture(scope="module")
def runs():
    """All cases in one compiled, vmapped rollout: (k, F_c, dt) members, 12000 steps each."""
    flat = jsph.load_scene("two-mass", [("run.t_end", 12.0), ("run.dt", 1e-3)])
    sim = jsph.build(flat)
    cases = [(k, fc, 1e-3) for k in (0.0, 0.5) for fc in (0.05, 0.5, 5.0, math.inf)]
    cases += [(0.5, fc, dt) for fc in (0.5, 5.0) for dt in (2e-3, 5e-4)]
    P = {key: jnp.stack([jnp.asarray(val, jnp.float64)] * len(cases)) for key, val in sim.params.items()}
    P["spring.k"] = jnp.asarray([c[0] for c in cases], jnp.float64)
    P["adhesion.sigma_c"] = jnp.asarray([c[1] for c in cases], jnp.float64)
    P["run.dt"] = jnp.asarray([c[2] for c in cases], jnp.float64)
    series = jax.device_get(jax.jit(jax.vmap(lambda p: driver.simulate(sim, p)[1]))(P))
    out = {}
    for n, c in enumerate(cases):
        ser = jax.tree_util.tree_map(lambda a: np.asarray(a)[n], series)
        out[c] = (sim.summarize(sim, None, None, ser), ser)
    return out


def test_closed_form_matches_notes():
    assert closed_form_k0() == pytest.approx(0.08830, abs=5e-5)


@pytest.mark.parametrize("fc", [0.05, 0.5, 5.0, math.inf])
def test_k0_rebound_independent_of_cap(runs, fc):
    s, ser = runs[(0.0, fc, 1e-3)]
    assert s["separated"]
    assert s["rebound_velocity"] == pytest.approx(closed_form_k0(), rel=1e-2)
    # momentum and energy are exact for free masses: the rebound is exact to round-off
    assert s["rebound_velocity"] == pytest.approx(closed_form_k0(), rel=1e-9)
    assert s["adhesion_energy_consumed"] == pytest.approx(G, rel=1e-9)


@pytest.mark.parametrize("fc", [0.5, 5.0, math.inf])
def test_k05_rebound(runs, fc):
    ref = reference(0.5, fc, 12.0)
    s, _ = runs[(0.5, fc, 1e-3)]
    assert ref["separated"] and s["separated"]
    assert s["rebound_velocity"] == pytest.approx(ref["V_break"], rel=1e-2)
    if not math.isinf(fc):
        # the break is recorded at the end of the step in which it happens
        assert ref["t_break"] <= s["separation_time"] <= ref["t_break"] + 1.5e-3


def test_k05_reference_values():
    """The numbers the project notes quote for k = 0.5: 0.0858 (F_c = 0.5), 0.0883 (F_c = 5)."""
    assert reference(0.5, 0.5, 12.0)["V_break"] == pytest.approx(0.0858, abs=5e-5)
    assert reference(0.5, 5.0, 12.0)["V_break"] == pytest.approx(0.0883, abs=5e-5)


def test_k05_weak_cap_stays_linked(runs):
    """F_c = 0.05: the gap stops opening at 2.05 < gap_c = 4 and M stays linked (Table 1: 0.000)."""
    ref = reference(0.5, 0.05, 12.0)
    s, ser = runs[(0.5, 0.05, 1e-3)]
    assert not ref["separated"] and not s["separated"]
    assert s["rebound_velocity"] == 0.0
    assert s["max_gap"] == pytest.approx(ref["gap_max"], rel=1e-2)
    assert ref["gap_max"] == pytest.approx(2.05, abs=0.01)
    t, gap = ser["t"], ser["mean_gap"]
    assert t[np.argmax(gap)] == pytest.approx(ref["t_gap_max"], rel=1e-2)
    # the free phase ends when the gap tends to open again (the link pulls again from there)
    late = t > ref["t_gap_max"] + 0.5
    assert t[late][np.argmin(gap[late])] == pytest.approx(ref["t_reopen"], rel=1e-2)


@pytest.mark.parametrize("fc", [0.5, 5.0])
def test_error_shrinks_with_dt(runs, fc):
    ref = reference(0.5, fc, 12.0)["V_break"]
    err = [abs(runs[(0.5, fc, dt)][0]["rebound_velocity"] - ref) for dt in (2e-3, 1e-3, 5e-4)]
    assert err[0] > err[1] > err[2]
    assert err[2] < 0.7 * err[0] / 2      # about first order


def test_energy_closes(runs):
    for c, (s, ser) in runs.items():
        tot = np.asarray(total_energy(ser))
        assert np.max(np.abs(tot - tot[0])) < 2e-3 * abs(tot[0]), c


@pytest.mark.parametrize("mode", ["jvp", "grad"])
def test_rebound_gradient_in_G_c(mode):
    """k = 0: dV/dG_C = -(2/3) c / sqrt(1 - 2 G_C c), c = 1/M + 1/m (= -1/sqrt(0.4) here),
    through the breaking step (the partial multiplier makes V continuous and smooth in G_C).
    Reverse mode runs the solve with a fixed trip count here (contact.fixed_iterations, 4
    sweeps), so it checks the derivative through the unrolled sweeps; the early-exit solve's
    implicit derivative in reverse mode: test_gradients.py::
    test_reverse_mode_through_the_early_exit_solve_on_nested_checkpoints."""
    from jsph.step import make_step, rollout
    sets = [("run.t_end", 0.6), ("adhesion.sigma_c", 0.5)]
    if mode == "grad":
        sets += [("contact.fixed_iterations", True), ("contact.iterations", 4)]
    sim = jsph.build(jsph.load_scene("two-mass", sets))
    step = make_step(sim.model)

    def V(G):
        p = {**sim.params, "adhesion.G_c": G}
        return rollout(step, p, sim.init(p), sim.n_steps)[0].v[0, 2]

    G0 = jnp.asarray(G, jnp.float64)
    if mode == "jvp":
        val, d = jax.jit(lambda g: jax.jvp(V, (g,), (jnp.ones_like(g),)))(G0)
    else:
        val, d = jax.jit(jax.value_and_grad(V))(G0)
    c = 1 / M + 1 / m
    exact = -(2 / 3) * c / math.sqrt(1 - 2 * G * c)
    assert float(val) == pytest.approx(closed_form_k0(), rel=1e-9)
    assert float(d) == pytest.approx(exact, rel=1e-6)


def test_diverging_energy_stops_the_run():
    """The central-difference spring integration above its stability limit (spring on m = 2,
    k = 400: omega = 14.1, dt = 0.2 > 2/omega = 0.141; amplitude x 3.7 per step) gains energy
    every step without any NaN: the energy guard stops it within a few steps and names the
    cause (net work of the spring above the initial energy); with the guard off the same run
    goes on past that point, until the contact solver fails at step 3 (chunks of 2 steps, so
    the guard looks before that). (Until December 2026 this test used k = 100, whose dt limit is
    0.283: that run is stable, and the guard stopped it only because the first-order work
    bookkeeping of that time drifted.)"""
    import jsph
    from jsph.runs import driver
    sets = ["spring.k=400.0", "run.dt=0.2", "run.force_dt=true", "run.t_end=40", "run.chunk=2",
            "contact.fixed_iterations=true"]
    with pytest.raises(driver.SimulationError) as exc:
        driver.run(jsph.build(jsph.load_scene("two-mass", sets)), progress=False)
    msg = str(exc.value)
    assert "energy balance diverged" in msg and "numerics.energy_guard = 1" in msg
    assert "energy created" in msg
    assert "largest non-conservative work: spring" in msg
    res = exc.value.result
    assert res.summary["error"] == msg and int(res.state.step) <= 10
    off = driver.run(jsph.build(jsph.load_scene("two-mass", sets + ["numerics.energy_guard=0"])),
                     progress=False, throw=False)
    assert "energy balance" not in (off.summary["error"] or "")
    assert int(off.state.step) > int(res.state.step)
