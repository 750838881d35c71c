"""Velocity sweeps: one vmapped program equals one-at-a-time runs (also with per-member reference
updates); one trace for all members; sharding over two host devices gives the same results as
one device."""
import json
import textwrap

import numpy as np
import pytest

import jsph
from jsph.runs import driver, sweep

COARSE = ["discretization.spacing=5e-6", "run.t_end=4e-9", "numerics.precision=float64",
          "adhesion.enabled=false"]


def coarse_scene(extra=()):
    return jsph.load_scene("cylinder", COARSE + list(extra))


def test_parse_vary():
    assert sweep.parse_vary("impact.velocity=100:400:100") == ("impact.velocity", [100.0, 200.0, 300.0, 400.0])
    assert sweep.parse_vary("adhesion.G_c=0.002,0.01") == ("adhesion.G_c", [0.002, 0.01])
    with pytest.raises(jsph.SceneError, match="STEP > 0"):
        sweep.parse_vary("impact.velocity=100:50:10")


def test_static_key_refused():
    with pytest.raises(jsph.SceneError, match="only differentiable parameters"):
        sweep.sweep(coarse_scene(), {"discretization.spacing": [5e-6, 6e-6]})


def test_sweep_equals_single_runs_and_traces_once(monkeypatch):
    flat = coarse_scene()
    calls = []
    real = driver.make_step
    monkeypatch.setattr(driver, "make_step", lambda m: calls.append(1) or real(m))
    velocities = [20.0, 80.0, 160.0]
    res = sweep.sweep(flat, {"impact.velocity": velocities})
    assert len(calls) == 1, "the sweep must trace the step once for all members"
    monkeypatch.setattr(driver, "make_step", real)
    assert [r["impact.velocity"] for r in res.runs] == velocities
    for r in res.runs:
        single = jsph.run(jsph.build(jsph.load_scene("cylinder", COARSE + [f"impact.velocity={r['impact.velocity']}"])))
        s = single.summary
        assert r["steps"] == s["steps"] and r["dt"] == pytest.approx(s["dt"], rel=1e-12)
        for key in ("rebound_velocity",):
            assert r[key] == pytest.approx(s[key], rel=1e-9, abs=1e-12)
        assert r["energy"]["kinetic"] == pytest.approx(s["energy"]["kinetic"], rel=1e-9)
        assert r["energy"]["internal"] == pytest.approx(s["energy"]["internal"], rel=1e-7, abs=1e-20)


SHARDED = textwrap.dedent("""
    import json, sys
    import jsph
    from jsph.runs import sweep
    flat = jsph.load_scene("cylinder", json.loads(sys.argv[1]))
    out = {}
    for d in (1, 2):
        res = sweep.sweep(flat, {"impact.velocity": [20.0, 80.0, 160.0]}, devices=d)
        out[d] = [[r["rebound_velocity"], r["energy"]["kinetic"], r["energy"]["internal"]] for r in res.runs]
        out[f"batch{d}"] = res.batch
    print("RESULT" + json.dumps(out))
""")


def test_sharded_sweep_matches_single_device(run_script):
    """Three members (not a multiple of two devices) on two forced host devices."""
    out = run_script(SHARDED, json.dumps(COARSE), devices=2)
    assert out["batch2"] == 4          # padded to a multiple of the device count
    np.testing.assert_allclose(np.array(out["1"]), np.array(out["2"]), rtol=1e-10, atol=1e-20)


JC = ["discretization.spacing=5e-6", "geometry.target_size=[40e-6, 40e-6, 20e-6]",
      "numerics.precision=float64", "run.t_end=4e-8", "numerics.rereference_strain=0.1"]


def test_sweep_with_reference_updates_equals_single_runs():
    """Johnson-Cook sweep with reference-configuration updates: every member re-references on
    its own (different numbers of updates at 300 and 700 m/s) and ends where its single driver run
    ends: same updates, steps, plastic strain, temperature and rebound."""
    flat = jsph.load_scene("sphere", JC)
    velocities = [300.0, 700.0]
    res = sweep.sweep(flat, {"impact.velocity": velocities})
    counts = []
    for r in res.runs:
        single = jsph.run(jsph.build(jsph.load_scene(
            "sphere", JC + [f"impact.velocity={r['impact.velocity']}"])), progress=False).summary
        assert r["error"] is None and single["error"] is None
        assert r["rereferences"] == single["rereferences"] > 0
        counts.append(r["rereferences"])
        assert r["steps"] == single["steps"]
        for key in ("max_plastic_strain", "max_temperature", "rebound_velocity"):
            assert r[key] == pytest.approx(single[key], rel=1e-10), key
    assert counts[0] != counts[1], counts     # the members re-referenced at different steps


def test_with_capacity_adds_nothing():
    """Padding a model's neighbour capacity (what a sweep does when one member's reference update
    needs more slots) leaves every force term unchanged."""
    import jax
    import jax.numpy as jnp
    from jsph.physics.model import with_capacity
    from jsph.step import make_step
    sim = jsph.build(jsph.load_scene("sphere", JC + ["impact.velocity=500.0"]))
    big = with_capacity(sim.model, sim.model.capacity + 8)
    assert big.capacity == sim.model.capacity + 8
    s0 = sim.init(sim.params)
    roll = jax.jit(lambda m, s: jax.lax.fori_loop(0, 30, lambda i, s: make_step(m)(sim.params, s), s))
    a, b = roll(sim.model, s0), roll(big, s0)
    assert float(jnp.max(jnp.abs(a.x - sim.model.X))) > 0
    assert float(jnp.max(jnp.abs(b.x - a.x))) <= 1e-12 * float(jnp.max(jnp.abs(a.x - sim.model.X)))


def test_member_cond_branches_only_for_the_members_that_need_it():
    """jsph.core.batching.member_cond under vmap: the branch runs once per member whose predicate
    holds (a plain lax.cond, select-converted, runs it for every member), not at all when none
    holds, also inside an outer batched lax.cond (the driver's guarded step), and every member
    gets what its own lax.cond gives."""
    import jax
    import jax.numpy as jnp
    from jsph.core.batching import member_cond
    ran = []

    def fn(o):
        # one row per member the branch runs for (a batched callback gets all rows at once)
        jax.debug.callback(lambda a: ran.append(np.atleast_2d(np.asarray(a)).shape[0]), o[0])
        return {"x": o[0] * 2.0 + jnp.asarray([1.0, 2.0]), "n": o[1] + 1}

    keep = lambda o: {"x": o[0], "n": o[1]}
    x = jnp.asarray([[1.0, 2.0], [-3.0, 4.0], [0.5, 1.0]])
    plain = jax.jit(jax.vmap(lambda x: jax.lax.cond(x[0] > 0.6, fn, keep, (x, jnp.int32(0)))))
    ours = jax.jit(jax.vmap(lambda x, k: member_cond(x[0] > k, fn, keep, (x, jnp.int32(0))),
                            in_axes=(0, None)))
    jax.block_until_ready(plain(x))
    assert sum(ran) == 3                           # the select runs the branch for all three
    ran.clear()
    got = ours(x, 0.6)
    jax.block_until_ready(got)
    assert sum(ran) == 1                           # only member 0 needs it
    for b in range(3):
        want = jax.lax.cond(x[b, 0] > 0.6, fn, keep, (x[b], jnp.int32(0)))
        np.testing.assert_array_equal(got["x"][b], want["x"])
        assert int(got["n"][b]) == int(want["n"])
    ran.clear()
    jax.block_until_ready(ours(x, 5.0))
    assert ran == []                               # no member needs it: not run at all
    outer = jax.jit(jax.vmap(lambda x, go: jax.lax.cond(
        go, lambda x: member_cond(x[0] > 0.0, fn, keep, (x, jnp.int32(0)))["x"], lambda x: x, x)))
    ran.clear()
    y = outer(x, jnp.asarray([True, True, False]))
    jax.block_until_ready(y)
    assert sum(ran) == 2                           # members 0 and 2 (the select keeps 2's input)
    np.testing.assert_array_equal(y[1], x[1])
    np.testing.assert_array_equal(y[2], x[2])
    np.testing.assert_array_equal(y[0], x[0] * 2.0 + jnp.asarray([1.0, 2.0]))


def test_member_cond_has_the_forward_derivative_of_its_branches():
    """member_cond in forward mode, as the calibration's jacfwd takes it through the batched
    traced reference updates (`gradients.outcomes_batch`): with the members' vmap inside the
    jvp, with a vmap over tangent directions around it, and by jacfwd, the tangents equal the
    analytic derivative of each member's branch (d sin(2x) = 2 cos(2x), d x^3 = 3 x^2)."""
    import jax
    import jax.numpy as jnp
    from jsph.core.batching import member_cond
    x = jnp.asarray([0.3, -1.2, 0.8, 2.0])
    f = lambda x: member_cond(x > 0.5, lambda x: jnp.sin(2.0 * x), lambda x: x ** 3, x)
    want = np.where(np.asarray(x) > 0.5, 2.0 * np.cos(2.0 * np.asarray(x)), 3.0 * np.asarray(x) ** 2)
    inner = jax.jit(lambda t: jax.jvp(jax.vmap(f), (x,), (t,))[1])(jnp.ones(4))
    dirs = jax.jit(jax.vmap(lambda t: jax.jvp(jax.vmap(f), (x,), (t,))[1]))(
        jnp.stack([jnp.ones(4), 2.0 * jnp.ones(4)]))
    jac = jax.jit(jax.jacfwd(lambda s: jax.vmap(f)(x * s)))(1.0)
    for got in (inner, dirs[0], 0.5 * dirs[1], jac / x):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)


def test_vmapped_contact_step_rebuilds_candidates_only_in_a_branch(monkeypatch):
    """The contact candidate rebuild (an argsort of the surface particles) of a vmapped step
    stays inside a branch taken only when a member needs a rebuild: the vmapped step sorts
    unconditionally (outside every branch) exactly as often as a single step does (the warm
    start's key sort), where a select-converted lax.cond would add the rebuild's sort."""
    import jax
    import jax.numpy as jnp
    from jsph.step import make_step
    sim = jsph.build(coarse_scene())
    step = make_step(sim.model)
    P = {k: jnp.stack([v, v]) for k, v in sim.params.items()}
    S = jax.vmap(sim.init)(P)
    top = jax.make_jaxpr(jax.vmap(step))(P, S).jaxpr
    single = jax.make_jaxpr(step)(sim.params, sim.init(sim.params)).jaxpr

    def walk(jaxpr, in_branch=False):
        n = 0
        for eqn in jaxpr.eqns:
            n += eqn.primitive.name == "sort" and not in_branch
            branch = in_branch or eqn.primitive.name == "cond"
            for p in eqn.params.values():
                for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                    inner = getattr(sub, "jaxpr", None)
                    if inner is not None and hasattr(inner, "eqns"):
                        n += walk(inner, branch)
                    elif hasattr(sub, "eqns"):
                        n += walk(sub, branch)
        return n
    assert walk(top) == walk(single)
    # and the check can fail: the same step with the rebuild as a plain lax.cond sorts at the top
    from jsph.physics.contact import candidates
    monkeypatch.setattr(candidates, "member_cond", lambda p, f, k, o: jax.lax.cond(p, f, k, o))
    plain = jax.make_jaxpr(jax.vmap(make_step(sim.model)))(P, S).jaxpr
    assert walk(plain) > walk(single)
