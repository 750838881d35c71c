"""The contact solve (jsph.physics.contact.solve._jacobi and the native jsph_jacobi) against an
independent solution of the same complementarity problem, scipy's bounded-variable least squares,
for both solvers (contact.solver "jacobi" and "accelerated"), cold and warm started; and the
contact_unconverged_steps count of a run.

The problem. Velocities v = v* + M^-1 J^T P of n_s particles, one multiplier P_k per constraint
k on u_k = n_k.(v_a - v_b): a contact (P >= 0, u >= ulo, P (u - ulo) = 0) or a held link
(P >= -cap, u = ulo while -cap < P, u <= ulo... a pull capped at cap). With A = J M^-1 J^T
positive definite and b = ulo - J v*, its solution minimises 1/2 P^T A P - b^T P over the box
P >= lb (lb = 0 or -cap), which is the least-squares problem min |C P - y|^2 with C = M^-1/2 J^T
and y = C A^-1 b (C^T y = b, C^T C = A): scipy.optimize.lsq_linear(method="bvls"), an exact
active-set method (Stark & Parker 1995) that shares nothing with the Jacobi sweeps.
"""
import os
import shutil

import numpy as np
import pytest
from scipy.optimize import lsq_linear

import jax
import jax.numpy as jnp

from jsph.physics.contact import solve
from jsph import native

HAVE_CXX = any(shutil.which(c) for c in ("g++", "c++", "clang++")) or "JSPH_CXX" in os.environ


def _problem(seed, ns=10, d=3, n_c=9, n_l=5):
    """A random pile: n_c contacts and n_l held links (ulo >= 0, so the band is the single value
    ulo) on ns particles, sharing particles, plus two empty slots; velocities pressing in."""
    rng = np.random.default_rng(seed)
    k = n_c + n_l
    pairs = set()
    while len(pairs) < k:
        i, j = rng.choice(ns, 2, replace=False)
        pairs.add((min(i, j), max(i, j)))
    pairs = sorted(pairs)
    a = np.array([p[0] for p in pairs] + [ns, ns], np.int32)
    b = np.array([p[1] for p in pairs] + [ns, ns], np.int32)
    ok = np.array([1] * k + [0, 0], np.int32)
    ka = len(a)
    nrm = rng.standard_normal((ka, d))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm[ok == 0] = 0.0
    ims = 1.0 / (0.5 + rng.random(ns))
    vs = rng.standard_normal((ns, d))
    linked = np.zeros(ka, bool)
    linked[rng.choice(k, n_l, replace=False)] = True
    ulo = np.where(linked, 0.2 * rng.random(ka), 0.5 * rng.standard_normal(ka))
    ulo[ok == 0] = 0.0
    uhi = np.where(linked, ulo, np.inf)
    cap = np.where(linked, 0.05 + 0.5 * rng.random(ka), 0.0)
    w, wt = (np.asarray(x) for x in solve.mass_split(a, b, ok, ims))
    return dict(vs=vs, a=a, b=b, nrm=nrm, ulo=ulo, uhi=uhi, cap=cap, w=w, wt=wt, ok=ok, ims=ims,
                vref=np.max(np.abs(vs)), linked=linked)


def _reference(p):
    """(v, P) of the problem by bounded-variable least squares (module docstring)."""
    ns, d = p["vs"].shape
    act = np.flatnonzero(p["ok"])
    J = np.zeros((len(act), ns * d))
    for r, k in enumerate(act):
        J[r, p["a"][k] * d:(p["a"][k] + 1) * d] += p["nrm"][k]
        J[r, p["b"][k] * d:(p["b"][k] + 1) * d] -= p["nrm"][k]
    minv = np.repeat(p["ims"], d)
    A = J @ (minv[:, None] * J.T)
    assert np.linalg.eigvalsh(A).min() > 1e-3 * np.linalg.eigvalsh(A).max()   # well posed
    bvec = p["ulo"][act] - J @ p["vs"].ravel()
    C = np.sqrt(minv)[:, None] * J.T
    y = C @ np.linalg.solve(A, bvec)
    lb = np.where(p["linked"][act], -p["cap"][act], 0.0)
    sol = lsq_linear(C, y, bounds=(lb, np.full(len(act), np.inf)), method="bvls", tol=1e-15)
    P = np.zeros(len(p["a"]))
    P[act] = sol.x
    v = p["vs"].ravel() + minv * (J.T @ sol.x)
    return v.reshape(ns, d), P


def _args(p, P0):
    return (p["vs"], p["a"], p["b"], p["nrm"], p["ulo"], p["uhi"], p["cap"], p["w"], p["wt"],
            p["ok"], p["ims"], p["vref"], P0)


def _solvers():
    out = [("jax", False), ("jax", True)]
    if HAVE_CXX:
        out += [("native", False), ("native", True)]
    return out


def _solve(kind, accel, args, tol=1e-13, iters=20000):
    if kind == "jax":
        return solve._jacobi(*map(jnp.asarray, args), tol=tol, iters=iters, fixed=False,
                               accel=accel)
    shapes = lambda vs, *rest: (jax.ShapeDtypeStruct(vs.shape, vs.dtype),
                                jax.ShapeDtypeStruct((len(args[1]),), vs.dtype),
                                jax.ShapeDtypeStruct((), vs.dtype),
                                jax.ShapeDtypeStruct((), jnp.int32))
    pure = lambda *a, **k: solve._jacobi(*a, fixed=False, accel=accel, **k)
    f = native.wrap("jacobi", lambda *a: pure(*a, tol=tol, iters=iters), shapes,
                    tol=tol, iters=iters, accel=accel)
    return f(*map(jnp.asarray, args))


@pytest.mark.parametrize("kind,accel", _solvers())
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_solve_equals_bounded_least_squares(kind, accel, seed):
    """Converged impulses and velocities equal the BVLS solution to 1e-8 of their scale, cold
    started and warm started from a perturbed feasible guess, with every kind of constraint
    present (pushing contact, free contact, pulling link, capped link)."""
    p = _problem(seed)
    v_ref, P_ref = _reference(p)
    act = p["ok"] > 0
    assert (P_ref[act] > 1e-6).sum() >= 2 and (np.abs(P_ref[act]) < 1e-12).sum() >= 1
    assert np.isclose(P_ref, -p["cap"], rtol=0, atol=1e-10)[p["linked"]].any() or \
        (P_ref[p["linked"]] < 0).any()
    rng = np.random.default_rng(seed + 100)
    warm = np.where(act, np.maximum(P_ref + 0.3 * rng.standard_normal(len(P_ref)), -p["cap"]), 0)
    for P0 in (np.zeros(len(P_ref)), warm):
        vs, P, res, it = _solve(kind, accel, _args(p, P0))
        assert float(res) < 1e-13 and int(it) < 20000
        sP = np.max(np.abs(P_ref))
        assert np.max(np.abs(np.asarray(P) - P_ref)) < 1e-8 * sP
        assert np.max(np.abs(np.asarray(vs) - v_ref)) < 1e-8 * np.max(np.abs(v_ref))


@pytest.mark.skipif(not HAVE_CXX, reason="no C++ compiler")
@pytest.mark.parametrize("accel", [False, True])
def test_native_solve_equals_jax_sweep_for_sweep(accel):
    """The C++ sweeps are the pure-JAX sweeps: same sweep count and the same iterates to
    round-off at a loose tolerance, where the count is sensitive to every operation."""
    p = _problem(3)
    P0 = np.zeros(len(p["a"]))
    j = _solve("jax", accel, _args(p, P0), tol=1e-4, iters=500)
    n = _solve("native", accel, _args(p, P0), tol=1e-4, iters=500)
    assert int(j[3]) == int(n[3])
    for x, y in zip(j[:3], n[:3]):
        assert np.allclose(np.asarray(x), np.asarray(y), rtol=1e-10, atol=1e-12)


def test_accelerated_solve_takes_fewer_sweeps():
    """On a larger pile (200 particles, 400 constraints), the accelerated sweeps reach 1e-8 in
    fewer than half the plain sweeps; both reach the same solution."""
    p = _problem(7, ns=200, n_c=300, n_l=100)
    P0 = np.zeros(len(p["a"]))
    plain = _solve("jax", False, _args(p, P0), tol=1e-8, iters=100000)
    fast = _solve("jax", True, _args(p, P0), tol=1e-8, iters=100000)
    assert float(plain[2]) < 1e-8 and float(fast[2]) < 1e-8
    assert int(fast[3]) < 0.5 * int(plain[3])
    assert np.max(np.abs(np.asarray(fast[0]) - np.asarray(plain[0]))) < 1e-5 * p["vref"]


def test_unconverged_steps_are_counted():
    """contact_unconverged_steps counts the steps whose solve stopped above contact.tolerance: a
    tolerance of 1e-12 is out of float32's reach, so every step with a pressed contact counts,
    and the count equals the recorded residuals above the tolerance (a record per step after the
    initial one); at the default tolerance no step of the same run counts."""
    import jsph
    from jsph.runs import driver
    sets = ["discretization.spacing=5e-6", "geometry.target_size=[30e-6, 30e-6, 15e-6]",
            "run.t_end=3e-8", "contact.tolerance=1e-12", "run.chunk=20", "adhesion.enabled=false",
            "material.plastic=false"]
    sim = jsph.build(jsph.load_scene("sphere", sets))
    r = driver.run(sim, progress=None, throw=False)
    res = np.asarray(r.series["contact_residual"])
    n = r.summary["contact_unconverged_steps"]
    assert len(res) == r.summary["steps"] + 1
    assert n > 10 and n == int(np.sum(res[1:] >= 1e-12))
    assert r.summary["contact_iterations_max"] == 100 and r.summary["error"] is None
    sim = jsph.build(jsph.load_scene("sphere", [s for s in sets if "tolerance" not in s]))
    r = driver.run(sim, progress=None, throw=False)
    assert r.summary["contact_unconverged_steps"] == 0


def test_bad_solver_is_refused():
    import jsph
    with pytest.raises(jsph.SceneError, match="contact.solver"):
        jsph.load_scene("sphere", ['contact.solver="gauss-seidel"'])
