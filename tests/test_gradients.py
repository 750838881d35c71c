"""Differentiability (issue 5): AD against central finite differences on a small impact scene,
the relaxation's zero limit, finite gradients through contact, breaking and plasticity. The
synthetic recovery of G_c by gradient calibration is notebooks/calibrate_gc.ipynb's assertion
(executed by test_notebook.py with the same disc, velocities and start).

The small scene is the plane-strain disc (jsph/scenes/disc2d.toml) at a coarse 5 um spacing:
an elastic disc at 60 m/s whose cohesive links hold part of the interface (G_c = 40 J/m^2 per unit
area is large because in 2D the link energy is per unit thickness; it is a test configuration,
not a material value)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jsph
from jsph.runs import gradients

SMALL = ["discretization.spacing=5e-6", "run.t_end=1.0e-7", "numerics.precision=float64",
         "material.plastic=false", "boundary.absorbing=false", "impact.velocity=60",
         "adhesion.G_c=40.0", "adhesion.sigma_c=300e6", "adhesion.relaxation=1.0"]


@pytest.fixture(scope="module")
def small():
    return jsph.build(jsph.load_scene("disc2d", SMALL))


@pytest.fixture(scope="module")
def small_reverse():
    return jsph.build(jsph.load_scene("disc2d", SMALL + ["contact.fixed_iterations=true"]))


@pytest.mark.parametrize("wrt", ["adhesion.G_c", "adhesion.sigma_c"])
def test_forward_ad_matches_finite_differences(small, wrt):
    out = gradients.check(small, "soft_stuck_fraction", wrt, mode="forward", rel_step=1e-5)
    assert 0.0 < out["value"] < 1.0
    assert np.isfinite(out["ad"]) and out["ad"] != 0.0
    assert out["relative_error"] < 1e-3, out


@pytest.mark.parametrize("wrt", ["adhesion.G_c", "adhesion.sigma_c"])
def test_reverse_ad_matches_finite_differences(small_reverse, wrt):
    out = gradients.check(small_reverse, "soft_stuck_fraction", wrt, mode="reverse", rel_step=1e-5)
    assert out["relative_error"] < 1e-3, out


def test_forward_several_directions_in_one_pass(small):
    """Two parameters pushed through one forward run (a leading direction axis on the tangents):
    each derivative matches its central finite difference, and the batched pass gives the
    single-direction jvp's derivative to round-off. The timings of each part are reported."""
    keys = ["adhesion.G_c", "adhesion.sigma_c"]
    out = gradients.check(small, "soft_stuck_fraction", keys, mode="forward", rel_step=1e-5)
    assert out["directions"] == 2 and sorted(out["ad"]) == keys
    for k in keys:
        assert out["ad"][k] != 0.0 and out["relative_error"][k] < 1e-3, out
    _, one = gradients.value_and_derivative(small, "soft_stuck_fraction", "adhesion.sigma_c")
    assert out["ad"]["adhesion.sigma_c"] == pytest.approx(one, rel=1e-10)
    for field in ("forward_seconds", "ad_seconds", "fd_seconds", "compile_seconds"):
        assert out[field] > 0, field


def test_reverse_mode_through_the_early_exit_solve_on_nested_checkpoints():
    """The contact solve's early exit (a while_loop) has no reverse-mode derivative of its own;
    its implicit derivative (contact.solve._jacobi_tangent) makes reverse mode work without
    contact.fixed_iterations. Two-mass link (k = 0, F_c = 0.5) over 1,500 steps: dV/dG_c equals
    the closed form -(2/3) c / sqrt(1 - 2 G_c c), c = 1/M + 1/m, and the forward-mode value, on
    one checkpoint level (a plain scan), two (the default here) and three
    (`gradients.rollout_checkpointed`), each further level with less compiled temporary memory."""
    import math
    sim = jsph.build(jsph.load_scene("two-mass", ["run.t_end=1.5", "adhesion.sigma_c=0.5"]))
    assert not sim.model.option("contact.fixed_iterations")
    assert sim.n_steps == 1500 and gradients.checkpoint_levels(sim, sim.n_steps) == 2
    _, fwd = gradients.value_and_derivative(sim, "rebound_velocity", "adhesion.G_c", "forward")
    c = 1.0 / 1.0 + 1.0 / 2.0
    exact = -(2 / 3) * c / math.sqrt(1 - 2 * 0.2 * c)
    assert fwd == pytest.approx(exact, rel=1e-8)
    xs = {"adhesion.G_c": sim.params["adhesion.G_c"]}
    temp = []
    for levels in (1, 2, 3):
        fn = gradients.derivative_fn(sim, "rebound_velocity", ["adhesion.G_c"], "reverse",
                                     levels=levels)
        comp = jax.jit(fn).lower(xs).compile()
        rev = float(comp(xs)[1]["adhesion.G_c"])
        assert rev == pytest.approx(fwd, rel=1e-10), levels
        temp.append(comp.memory_analysis().temp_size_in_bytes)
    assert temp[0] > temp[1] > temp[2], temp


def test_checkpoint_lengths_cover_the_run_with_balanced_levels():
    """The nested scans' lengths, outermost first: their product covers n and one outermost
    segment fewer would not, each is within one of n^(1/L), and two levels are the sqrt(n)
    scheme (ceil(sqrt(n)) steps per segment)."""
    import math
    for n in (1, 2, 7, 100, 200, 1139, 1750, 2278, 4096):
        assert gradients.checkpoint_lengths(n, 1) == (n,)
        assert gradients.checkpoint_lengths(n, 2) == (math.ceil(n / math.ceil(math.sqrt(n))),
                                                      math.ceil(math.sqrt(n)))
        for levels in (2, 3, 4):
            ls = gradients.checkpoint_lengths(n, levels)
            assert len(ls) == levels and math.prod(ls) >= n
            assert math.prod(ls[1:]) * (ls[0] - 1) < n            # no idle outermost segment
            assert all(abs(m - n ** (1 / levels)) <= 1.0 + 1e-9 for m in ls), (n, levels, ls)
    with pytest.raises(ValueError, match="levels 0"):
        gradients.checkpoint_lengths(10, 0)


def test_rebound_velocity_gradient(small):
    out = gradients.check(small, "rebound_velocity", "adhesion.G_c", rel_step=1e-5)
    assert out["relative_error"] < 1e-3, out


def test_relaxation_off_is_the_hard_model():
    """tau = 0: the soft stuck fraction equals the hard one, and the run's summary (which knows
    nothing of the relaxation) is unchanged by the relaxation value: it only shapes the count."""
    sets = [s for s in SMALL if not s.startswith("adhesion.relaxation")]
    hard = jsph.build(jsph.load_scene("disc2d", sets + ["adhesion.relaxation=0.0"]))
    o = jax.jit(lambda p: gradients.outcomes(hard, p))(hard.params)
    assert float(o["soft_stuck_fraction"]) == float(o["stuck_fraction"])
    r0 = jsph.run(hard).summary
    assert float(o["stuck_fraction"]) == pytest.approx(r0["stuck_fraction"], abs=0)
    soft = jsph.build(jsph.load_scene("disc2d", sets + ["adhesion.relaxation=0.5"]))
    r1 = jsph.run(soft).summary
    assert r1["rebound_velocity"] == r0["rebound_velocity"]
    assert r1["stuck_fraction"] == r0["stuck_fraction"]


def test_gradients_finite_through_plasticity_and_breaking():
    sim = jsph.build(jsph.load_scene("disc2d", [
        "discretization.spacing=5e-6", "run.t_end=4e-8", "numerics.precision=float64",
        "impact.velocity=300", "adhesion.relaxation=0.5"]))
    def f(p):
        o = gradients.outcomes(sim, p)
        return jnp.stack([o["rebound_velocity"], o["soft_stuck_fraction"], o["max_plastic_strain"]])
    jvp = jax.jit(lambda p, t: jax.jvp(f, (p,), (t,)))      # one program for the three tangents
    for key in ("adhesion.G_c", "material.A", "impact.velocity"):
        tangent = {k: jnp.zeros_like(v) for k, v in sim.params.items()}
        tangent[key] = jnp.ones_like(tangent[key])
        _, d = jvp(sim.params, tangent)
        assert np.all(np.isfinite(np.asarray(d))), (key, d)


