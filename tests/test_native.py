"""Native C++ loops (jsph.native, option numerics.kernels): the same values as the pure-JAX
pair loops of jsph.physics.sph (which test_sph checks against a direct (n, K) evaluation of the
formulas) and material-point update of jsph.physics.plasticity (which test_plasticity checks
against Eq. (9) and closed forms), the same derivatives (forward and reverse), batching under vmap,
a whole impact step by step, and a clear fallback or error where no compiler is available."""
import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jsph
from jsph.core import geometry
from jsph import native
from jsph.native import library
from jsph.physics import sph
from jsph.runs.driver import simulate
from jsph.physics.model import build_model, with_option

pytestmark = pytest.mark.skipif(
    not any(shutil.which(c) for c in ("g++", "c++", "clang++")) and "JSPH_CXX" not in os.environ,
    reason="no C++ compiler on this machine (the native loops fall back to JAX; see test_fallback)")


def _models(dim, dtype, size=(6e-3, 5e-3, 4e-3)):
    ps = geometry.box(size[:dim], 1e-3, "hcp")
    terms = ("sph", "hourglass", "viscosity")
    a = build_model(ps, 1.2e-3, terms, options={"kernels": "jax"}, dtype=dtype)
    b = with_option(a, "kernels", "native")
    return ps, a, b


def _fields(model, seed=0):
    rng = np.random.default_rng(seed)
    n, d = model.n, model.dim
    dt = model.X.dtype
    x = model.X + jnp.asarray(2e-5 * rng.standard_normal((n, d)), dt)
    v = jnp.asarray(30.0 * rng.standard_normal((n, d)), dt)
    m = jnp.asarray(1e-6 * (1 + rng.random(n)), dt)
    P = jnp.asarray(1e8 * rng.standard_normal((n, d, d)), dt)
    return x, v, m, P


def _terms(model, x, v, m, P):
    F = sph.deformation_gradient(model, x)
    return {"F": F, "force": sph.internal_force(model, P),
            "hourglass": sph.hourglass_force(model, x, F, 7e10, 1.0),
            "hourglass_energy": sph.hourglass_energy_force(model, x, F, 7e10, 1.0),
            "viscosity": sph.viscosity_force(model, x, v, m, 2700.0, 6000.0, 1.0, 2.0),
            **dict(zip(("F_fused", "viscosity_fused"), sph.deformation_gradient_and_viscosity(
                model, x, v, m, 2700.0, 6000.0, 1.0, 2.0)))}


def test_native_builds():
    assert native.available(), native.why_unavailable()


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-12), (jnp.float32, 2e-5)])
def test_native_equals_jax(dim, dtype, tol):
    """Each of the four pair sums: native and pure-JAX agree to rounding (relative to the largest
    entry), in 2D and 3D, float32 and float64."""
    _, a, b = _models(dim, dtype)
    args = _fields(a)
    ra, rb = jax.jit(_terms)(a, *args), jax.jit(_terms)(b, *args)
    for k in ra:
        scale = float(jnp.max(jnp.abs(ra[k])))
        assert scale > 0
        err = float(jnp.max(jnp.abs(rb[k] - ra[k]))) / scale
        assert err < tol, (k, err)


def test_native_packed_rows_equal_jax():
    """float32 in 3-D, where a CPU with AVX2 or AVX-512 runs the packed-row loops of
    native_packed.h (test_packed_path_runs checks that it does): 876
    particles, so several blocks of 256 (split over threads) and a last block whose final group of
    16 lanes is partly empty (876 = 3 * 256 + 6 * 16 + 12)."""
    _, a, b = _models(3, jnp.float32, size=(12e-3, 9e-3, 7e-3))
    assert a.n == 876
    args = _fields(a, seed=1)
    ra, rb = jax.jit(_terms)(a, *args), jax.jit(_terms)(b, *args)
    for k in ra:
        scale = float(jnp.max(jnp.abs(ra[k])))
        assert scale > 0
        err = float(jnp.max(jnp.abs(rb[k] - ra[k]))) / scale
        assert err < 2e-5, (k, err)


def test_native_recomputed_pair_weights_on_an_irregular_reference():
    """The packed loops recompute the pair weights (g, c, hg, dwdr) from X, V and L instead of
    reading the stored ones (native_simd.h, spline16). On a lattice every particle has the same
    volume and nearly the same L, where swapping i and j in V_i V_j or L_j would go unseen; here
    the reference positions are displaced by up to 15 % of the spacing and the volumes vary by
    +-30 %, as after reference updates, and the native sums still equal the pure-JAX ones, which
    read the float64-computed stored weights."""
    import dataclasses
    rng = np.random.default_rng(7)
    ps = geometry.box((12e-3, 9e-3, 7e-3), 1e-3, "hcp")
    ps = dataclasses.replace(ps, x=ps.x + 1.5e-4 * rng.uniform(-1, 1, ps.x.shape),
                             volume=ps.volume * rng.uniform(0.7, 1.3, ps.n))
    a = build_model(ps, 1.2e-3, ("sph", "hourglass", "viscosity"), options={"kernels": "jax"},
                    dtype=jnp.float32)
    b = with_option(a, "kernels", "native")
    L = np.asarray(a.L)
    assert np.ptp(L[:, 0, 0]) > 0.1 * np.abs(L[:, 0, 0]).mean()     # L really varies
    args = _fields(a, seed=2)
    ra, rb = jax.jit(_terms)(a, *args), jax.jit(_terms)(b, *args)
    for k in ra:
        scale = float(jnp.max(jnp.abs(ra[k])))
        err = float(jnp.max(jnp.abs(rb[k] - ra[k]))) / scale
        assert err < 2e-5, (k, err)


def _cpu_best_simd():
    """The best packed variant this CPU should run, from /proc/cpuinfo (not from the library):
    AVX-512 needs the x86-64-v4 set (F, CD, BW, DQ, VL) with AVX2 and FMA, AVX2 needs FMA too."""
    import platform
    flags = set()
    if platform.machine() in ("x86_64", "AMD64") and os.path.exists("/proc/cpuinfo"):
        for line in open("/proc/cpuinfo"):
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    if {"avx2", "fma"} <= flags:
        if {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"} <= flags:
            return "avx512"
        return "avx2"
    return "portable"


def test_simd_path_is_the_best_the_cpu_runs():
    """The packed loops run wherever the CPU has AVX2+FMA or AVX-512, in the best variant it has
    (lowered only by $JSPH_SIMD), whatever CPU the library was built on."""
    best = _cpu_best_simd()
    assert native.simd_supported() == best
    want = os.environ.get("JSPH_SIMD") or best
    order = native.SIMD_PATHS
    assert native.simd_path() == order[min(order.index(want), order.index(best))]
    assert "-march=native" not in native.FLAGS


def test_packed_path_runs():
    """Where simd_path() names a packed variant, the float32 3-D native loops really take it: they
    recompute the pair weights from X, V and L and ignore the stored ones, so doubling every
    stored weight (g, c, gsum, hg, dwdr) leaves the native sums bit-identical while the pure-JAX
    ones, which read them, change. On the portable path both change."""
    import dataclasses
    _, a, b = _models(3, jnp.float32)
    args = _fields(a, seed=3)
    pr = dict(a.pairs)
    pr.update({k: 2 * pr[k] for k in ("g", "c", "gsum", "hg", "dwdr")})
    a2, b2 = dataclasses.replace(a, pairs=pr), dataclasses.replace(b, pairs=pr)
    ra, ra2 = jax.jit(_terms)(a, *args), jax.jit(_terms)(a2, *args)
    rb, rb2 = jax.jit(_terms)(b, *args), jax.jit(_terms)(b2, *args)
    packed = native.simd_path() != "portable"
    for k in ra:
        assert not np.array_equal(np.asarray(ra[k]), np.asarray(ra2[k])), k
        assert np.array_equal(np.asarray(rb[k]), np.asarray(rb2[k])) == packed, (k, packed)


SIMD_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    import jax, jax.numpy as jnp
    sys.path.insert(0, sys.argv[1])
    import test_native as t
    from jsph import native
    _, a, b = t._models(3, jnp.float32, size=(12e-3, 9e-3, 7e-3))
    args = t._fields(a, seed=1)
    ra, rb = jax.jit(t._terms)(a, *args), jax.jit(t._terms)(b, *args)
    err = {k: float(jnp.max(jnp.abs(rb[k] - ra[k])) / jnp.max(jnp.abs(ra[k]))) for k in ra}
    print("RESULT", json.dumps({"path": native.simd_path(), "err": err}))
""")


def _run_simd(tmp_path, value):
    script = tmp_path / "simd.py"
    script.write_text(SIMD_SCRIPT)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JSPH_SIMD": value}
    return subprocess.run([sys.executable, str(script), os.path.dirname(__file__)],
                          capture_output=True, text=True, env=env, timeout=600)


def test_every_simd_path_equals_jax(tmp_path):
    """Each lower variant this CPU runs ($JSPH_SIMD; the best one is what the other tests run), on
    the 876-particle case of test_native_packed_rows_equal_jax: the AVX2 loops on an AVX-512 CPU,
    the portable ones everywhere. Same tolerance."""
    best = native.simd_supported()
    lower = native.SIMD_PATHS[:native.SIMD_PATHS.index(best)]
    assert "portable" in lower or best == "portable"
    for value in lower:
        p = _run_simd(tmp_path, value)
        assert p.returncode == 0, p.stderr[-2000:]
        res = json.loads(p.stdout.split("RESULT", 1)[1])
        assert res["path"] == value
        for k, err in res["err"].items():
            assert err < 2e-5, (value, k, err)


def test_bad_simd_request_is_refused(tmp_path):
    """$JSPH_SIMD naming no variant, or one this CPU cannot run, stops with a message naming the
    variable, the value and the allowed ones (no silent fallback to another variant)."""
    bad = ["sse9"]
    if native.simd_supported() != "avx512":
        bad.append("avx512")
    for value in bad:
        p = _run_simd(tmp_path, value)
        assert p.returncode != 0
        assert "JSPH_SIMD" in p.stderr and repr(value) in p.stderr, p.stderr[-2000:]
        assert "RESULT" not in p.stdout


@pytest.mark.parametrize("dim", [2, 3])
def test_native_reference_data_equals_numpy(dim):
    """The C++ reference update (native.reference_data, used at every reference-configuration
    update) gives the float64 arrays of the numpy `reference_arrays` + `sph.pair_arrays` to
    round-off, on a perturbed lattice with free surfaces (incomplete neighbourhoods) and two
    bodies; a particle with a singular correction matrix is named as the numpy path names it."""
    from jsph.physics.model import reference_arrays
    s = 1e-3
    ps = geometry.box((6e-3, 5e-3, 4e-3)[:dim], s, "hcp")
    rng = np.random.default_rng(3)
    X = ps.x + 0.15 * s * rng.standard_normal(ps.x.shape)
    body = (X[:, 0] > X[:, 0].mean()).astype(np.int32)          # two bodies: no pairs across
    vol = ps.volume * (1.0 + 0.2 * rng.random(ps.n))
    h = 1.2 * s
    nl, gw, L, gws, wref, dwdr = reference_arrays(X, vol, body, h, None)
    ref = {"gw": gw, "L": L, "gw_sum": gws, "w_ref": wref, "dwdr_ref": dwdr,
           **sph.pair_arrays(X, nl.idx, nl.mask, gw, L, vol, wref, dwdr, jnp.float64)}
    got = native.reference_data(X, vol, nl.idx, h)
    assert set(got) == set(ref)
    assert np.array_equal(got["j"], np.asarray(ref["j"]))
    for k in ref:
        a = np.asarray(ref[k])
        assert got[k].shape == a.shape and np.max(np.abs(a)) > 0, k
        err = np.max(np.abs(got[k] - a)) / np.max(np.abs(a))
        assert err < 1e-13, (k, err)
    # two far particles of their own body: one neighbour each, B_i of rank 1
    far = X.max(axis=0) + 10 * s
    X2 = np.concatenate([X, far[None], (far + 0.5 * s)[None]])
    vol2, body2 = np.concatenate([vol, vol[:2]]), np.concatenate([body, [2, 2]]).astype(np.int32)
    far_ones = rf"particle ({ps.n}|{ps.n + 1}) has a singular .* \(too few neighbours: 1\)"
    with pytest.raises(ValueError, match=far_ones):
        reference_arrays(X2, vol2, body2, h, None)
    nl2 = jsph.core.neighbors.build(X2, 2.0 * h * (1 - 1e-9), groups=body2)
    with pytest.raises(ValueError, match=far_ones):
        native.reference_data(X2, vol2, nl2.idx, h)


def test_native_derivatives_equal_jax():
    """jvp and vjp of the sum of all the terms through the native ops (their native tangents and
    transposes, the pure rule where the masses have a tangent) equal those of the pure-JAX
    loops, float64 (op by op on an irregular reference: tests/test_native_tangents.py)."""
    _, a, b = _models(3, jnp.float64)
    args = _fields(a)
    tangents = _fields(a, seed=1)

    def total(model, x, v, m, P):
        r = _terms(model, x, v, m, P)
        return (r["force"] + r["hourglass"] + r["hourglass_energy"] + r["viscosity"]
                + r["F"].sum(axis=-1))

    jvp = lambda M: jax.jit(lambda p, t: jax.jvp(lambda *q: total(M, *q), p, t)[1])
    ja, jb = jvp(a)(args, tangents), jvp(b)(args, tangents)
    assert float(jnp.max(jnp.abs(jb - ja)) / jnp.max(jnp.abs(ja))) < 1e-12
    w = jnp.asarray(np.random.default_rng(2).standard_normal(ja.shape))
    grad = lambda M: jax.jit(jax.grad(lambda *p: jnp.sum(w * total(M, *p)), argnums=(0, 1, 3)))
    ga, gb = grad(a)(*args), grad(b)(*args)
    for u, z in zip(ga, gb):
        assert float(jnp.max(jnp.abs(z - u)) / jnp.max(jnp.abs(u))) < 1e-12


def test_native_vmap():
    """vmap over a batch of configurations gives each member's own result."""
    _, a, b = _models(3, jnp.float64)
    x0, v, m, P = _fields(a)
    xs = jnp.stack([x0, x0 * 1.001, x0 * 0.999])
    batched = jax.vmap(lambda x: _terms(b, x, v, m, P)["hourglass"])(xs)
    for i in range(3):
        one = _terms(a, xs[i], v, m, P)["hourglass"]
        assert float(jnp.max(jnp.abs(batched[i] - one)) / jnp.max(jnp.abs(one))) < 1e-12


def test_impact_native_equals_jax():
    """The whole Johnson-Cook impact with contact and adhesion (quick sphere, 600 m/s, 150 steps,
    float64) follows the same trajectory with both implementations."""
    out = {}
    for k in ("jax", "native"):
        flat = jsph.load_scene("sphere", ["impact.velocity=600.0", "discretization.spacing=5e-06",
                                          "numerics.precision=float64", f"numerics.kernels={k}"])
        sim = jsph.build(flat)
        assert sim.model.option("kernels") == k
        out[k] = simulate(sim, n_steps=150)[0]
        X = sim.model.X
    a, b = out["jax"], out["native"]
    scale = float(jnp.max(jnp.abs(a.x - X)))
    assert scale > 0
    assert float(jnp.max(jnp.abs(b.x - a.x))) < 1e-9 * scale
    assert float(jnp.max(jnp.abs(b.v - a.v)) / jnp.max(jnp.abs(a.v))) < 1e-9
    assert int(b.error) == int(a.error)


def _material_inputs(dim, dtype, seed=0):
    """A batch of Johnson-Cook material points (Table 2 aluminium, the sphere scene's params)
    in mixed states: strain increments from elastic to strongly plastic, prestressed, some already
    hot, with the deformation gradients of a large-distortion step."""
    from jsph.physics import plasticity
    rng = np.random.default_rng(seed)
    n = 600
    params = jsph.build(jsph.load_scene("sphere", ["discretization.spacing=1e-5"])).params
    c = plasticity._pack_constants(params, dtype)
    eye = np.eye(dim)
    Fo = eye + 0.05 * rng.standard_normal((n, dim, dim))
    step = 10.0 ** rng.uniform(-7, -2, n)[:, None, None]         # elastic ... plastic increments
    Fn = Fo + step * rng.standard_normal((n, dim, dim))
    s = 4e7 * rng.standard_normal((n, 3, 3))
    sig = 0.5 * (s + np.swapaxes(s, 1, 2))
    Po = 1e8 * rng.standard_normal((n, dim, dim))
    p = np.abs(rng.standard_normal(n)) * rng.integers(0, 2, n)
    T = 293.0 + 400.0 * rng.random(n)
    J0 = 1.0 + 0.05 * rng.standard_normal(n)
    V = 1e-17 * (1.0 + rng.random(n))
    f = lambda a: jnp.asarray(a, dtype)
    return c, tuple(f(a) for a in (Fo, Fn, sig, Po, p, T, J0, V))


def _material(kernels, eos_index, softening):
    """The material-point op as the step builds it (plasticity.material_op), on the kernels given."""
    from jsph.physics import plasticity
    model = type("M", (), {"option": lambda self, k, d=None: kernels})()
    return plasticity.material_op(model, eos_index, softening)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("eos_index,softening", [(0, 1), (1, 1), (0, 0)])
@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-12), (jnp.float32, 5e-6)])
def test_native_material_equals_jax(dim, eos_index, softening, dtype, tol):
    """The Johnson-Cook material-point update (hypoelastic predictor, radial return with its early
    exit, heating, EOS, P, stress power, plastic work, strain norm): native and pure-JAX agree on
    every output, relative to its largest entry, with both EOS, with and without softening. Each
    case has particles that yield and particles that stay elastic."""
    c, args = _material_inputs(dim, dtype)
    ra = jax.jit(_material("jax", eos_index, softening))(c, *args)
    rb = jax.jit(_material("native", eos_index, softening))(c, *args)
    dp = np.asarray(ra[2] - args[4])
    assert 50 < np.sum(dp > 0) < len(dp) - 50          # both kinds of particle are present
    names = ("sigma", "P", "p", "pdot", "T", "de", "dwp", "strain")
    for name, u, z in zip(names, ra, rb):
        scale = float(jnp.max(jnp.abs(u)))
        assert scale > 0, name
        err = float(jnp.max(jnp.abs(z - u))) / scale
        assert err < tol, (name, err)


def test_native_material_derivatives_equal_jax():
    """Forward and reverse derivatives through the native material update equal the pure-JAX
    ones, with respect to the deformation gradient and to the material constants (G_c-style
    calibration of A, B, ... goes through them), float64."""
    c, args = _material_inputs(3, jnp.float64, seed=3)
    fa, fb = _material("jax", 0, 1), _material("native", 0, 1)
    w = [jnp.asarray(np.random.default_rng(4).standard_normal(o.shape)) for o in fa(c, *args)]

    def loss(f):
        return lambda c, Fn: sum(jnp.sum(wi * o) for wi, o in zip(w, f(c, args[0], Fn, *args[2:])))
    grad = lambda f: jax.jit(jax.grad(loss(f), argnums=(0, 1)))
    ga, gb = grad(fa)(c, args[1]), grad(fb)(c, args[1])
    for u, z in zip(ga, gb):
        assert float(jnp.max(jnp.abs(u))) > 0
        assert float(jnp.max(jnp.abs(z - u)) / jnp.max(jnp.abs(u))) < 1e-12
    tc = jnp.asarray(np.random.default_rng(5).standard_normal(c.shape)) * c
    jvp = lambda f: jax.jit(lambda *p: jax.jvp(loss(f), p, (tc, jnp.zeros_like(args[1])))[1])
    ja, jb = jvp(fa)(c, args[1]), jvp(fb)(c, args[1])
    assert abs(float(jb - ja)) <= 1e-12 * abs(float(ja))


@pytest.mark.parametrize("dim,eos_index,softening", [(3, 1, 1), (2, 0, 0)])
def test_native_material_tangent_loop_equals_the_jax_jvp(dim, eos_index, softening):
    """The material update's native tangent loop (dual numbers, at the value loop's root) equals
    the JVP of the pure-JAX update (the implicit derivative of its converged return) to 1e-10 in
    float64: three directions in every input at once (vmap: one pass), and a two-member sweep
    with its own primal per member. Some points sit at exact ties of the update's max / min
    (undeformed: J = 1 in the equation of state; T = T0 in the thermal factor)."""
    from jsph.physics import plasticity
    c, args = _material_inputs(dim, jnp.float64, seed=7)
    Fo, Fn, sig, Po, p, T, J0, V = args
    rest = jnp.arange(Fn.shape[0]) < 40                     # undeformed, cold points
    eye = jnp.eye(dim, dtype=Fn.dtype)
    Fo = jnp.where(rest[:, None, None], eye, Fo)
    Fn = jnp.where(rest[:, None, None], eye, Fn)
    J0 = jnp.where(rest, 1.0, J0)
    T = jnp.where(rest, c[plasticity.MATERIAL_CONSTANTS.index("material.T0")], T)
    primals = (c, Fo, Fn, sig, Po, p, T, J0, V)
    rng = np.random.default_rng(8)
    dirs = tuple(jnp.asarray(rng.standard_normal((3,) + a.shape))
                 * (jnp.abs(a) + 1e-3 * jnp.max(jnp.abs(a))) for a in primals)
    fa, fb = _material("jax", eos_index, softening), _material("native", eos_index, softening)

    def tangents(f):
        return jax.jit(jax.vmap(lambda *t: jax.jvp(f, primals, t)[1]))
    ta, tb = tangents(fa)(*dirs), tangents(fb)(*dirs)
    assert "jsph_material_jvp" in tangents(fb).lower(*dirs).as_text()
    for name, u, z in zip(("sigma", "P", "p", "pdot", "T", "de", "dwp", "strain"), ta, tb):
        scale = float(jnp.max(jnp.abs(u)))
        assert scale > 0, name
        assert float(jnp.max(jnp.abs(z - u))) <= 1e-10 * scale, name
    assert float(jnp.max(jnp.abs(ta[2]))) > 0              # plastic points in the batch
    # a sweep: two members, each its own primal (F_new scaled) and one direction
    sweep = lambda f: jax.jit(jax.vmap(lambda s, *t: jax.jvp(
        lambda *a: f(a[0], a[1], a[2] * s, *a[3:]), primals, t)[1]))
    s2 = jnp.asarray([1.0, 1.0 + 1e-3])
    one = tuple(d[:2] for d in dirs)
    for u, z in zip(sweep(fa)(s2, *one), sweep(fb)(s2, *one)):
        assert float(jnp.max(jnp.abs(z - u))) <= 1e-10 * float(jnp.max(jnp.abs(u)))


SCRIPT = textwrap.dedent("""
    import json, sys, warnings
    import jsph
    choice = sys.argv[1]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        sim = jsph.build(jsph.load_scene("cylinder", ["discretization.spacing=5e-06",
                                                      f"numerics.kernels={choice}"]))
    print("RESULT", json.dumps({"kernels": sim.model.option("kernels"),
                                "warnings": [str(x.message) for x in w]}))
""")


def _no_compiler_env(tmp_path, **extra):
    env = {k: v for k, v in os.environ.items() if k not in ("JSPH_CXX", "CXX", "JSPH_NATIVE_BUILD")}
    return {**env, "JAX_PLATFORMS": "cpu", "PATH": "/nonexistent",
            "JSPH_CACHE_DIR": str(tmp_path / "cache"), **extra}


def test_installed_library_needs_no_compiler(tmp_path):
    """The library built at install time runs where no C++ compiler is on the PATH: 'native'
    is taken without a warning and nothing is compiled into the (empty) cache."""
    script = tmp_path / "s.py"
    script.write_text(SCRIPT)
    p = subprocess.run([sys.executable, str(script), "native"], capture_output=True, text=True,
                       env=_no_compiler_env(tmp_path), timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.split("RESULT", 1)[1])
    assert res == {"kernels": "native", "warnings": []}, res
    assert not (tmp_path / "cache").exists()


def test_installed_library_matches_its_sources(monkeypatch):
    """The installed library records the hash of the sources it was built from (CMakeLists.txt
    computes it as native.source_hash does), and a library built from other sources is refused
    with the reason, never run: here the sources' hash is made to differ."""
    from jsph.native import _native_build as info
    assert info.SOURCE_HASH == native.source_hash()
    assert native.installed().is_file()
    monkeypatch.setattr(library, "source_hash", lambda: "0" * 64)
    with pytest.raises(native.NativeUnavailable, match="built from other sources"):
        native.installed()


def test_install_build_uses_the_runtime_flags():
    """CMakeLists.txt compiles with native.FLAGS and no build-type flags, so the developer build
    (JSPH_NATIVE_BUILD=runtime) and the installed library are the same code."""
    import re
    cmake = (pathlib.Path(native.__file__).parents[2] / "CMakeLists.txt").read_text()
    opts = re.search(r"target_compile_options\(jsph_native PRIVATE ([^)]*)\)", cmake).group(1)
    assert tuple(opts.split()) == native.FLAGS
    from jsph.native import _native_build as info
    assert tuple(info.FLAGS.split()) == native.FLAGS
    for bt in ("RELEASE", "DEBUG", "RELWITHDEBINFO"):
        assert f'set(CMAKE_CXX_FLAGS_{bt} "")' in cmake


def test_bad_build_mode_is_refused(monkeypatch):
    monkeypatch.setenv("JSPH_NATIVE_BUILD", "sometimes")
    with pytest.raises(ValueError, match="JSPH_NATIVE_BUILD = 'sometimes': must be one of install, runtime"):
        native.library_path()


def test_fallback_without_compiler(tmp_path):
    """The developer build (JSPH_NATIVE_BUILD=runtime) without a compiler: 'auto' falls back to
    the JAX loops with one warning naming the reason; 'native' is refused on the command line
    with exit code 2 and a message naming the key."""
    env = _no_compiler_env(tmp_path, JSPH_NATIVE_BUILD="runtime",
                           JSPH_CXX=str(tmp_path / "no-such-compiler"), CXX="")
    script = tmp_path / "s.py"
    script.write_text(SCRIPT)
    p = subprocess.run([sys.executable, str(script), "auto"], capture_output=True, text=True,
                       env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.split("RESULT", 1)[1])
    assert res["kernels"] == "jax"
    assert any("no C++ compiler" in m for m in res["warnings"]), res
    p = subprocess.run([sys.executable, "-m", "jsph", "run", "cylinder", "--quiet",
                        "--set", "numerics.kernels=native", "--set", "run.t_end=1e-9",
                        "--summary", str(tmp_path / "s.json")],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "numerics.kernels" in p.stderr and "no C++ compiler" in p.stderr
    assert not (tmp_path / "s.json").exists()


def _cpp_bindings():
    """{symbol: (args, attrs, rets)} from the XLA_FFI_DEFINE_HANDLER_SYMBOL bindings of the C++
    source: args/rets as "f" (the run's float type) or "i32", attrs as (name, C type)."""
    import re
    out = {}
    for src in native.SOURCES:
        text = src.read_text()
        for m in re.finditer(r"XLA_FFI_DEFINE_HANDLER_SYMBOL\((Jsph\w+)##SUFFIX,(.*?)\);", text, re.S):
            body = m.group(2)
            args, attrs, rets = [], [], []
            for kind, typ, name in re.findall(
                    r"\.(Arg|Attr|Ret)<([^>]*>?)>(?:\(\"(\w+)\"\))?", body):
                dt = "i32" if "S32" in typ else "f"
                if kind == "Arg":
                    args.append(dt)
                elif kind == "Ret":
                    rets.append(dt)
                else:
                    attrs.append((name, typ))
            out[m.group(1)] = (args, attrs, rets)
    return out


def _cpp_signature(symbol):
    """The parameter names of <Op>Impl (without the thread pool and the attributes' types)."""
    import re
    impl = symbol[len("Jsph"):] + "Impl"
    for src in native.SOURCES:
        m = re.search(rf"ffi::Error {impl}\((.*?)\)\s*\{{", src.read_text(), re.S)
        if m:
            params = [p.strip() for p in m.group(1).split(",")]
            bufs = [p.split()[-1] for p in params if p.startswith("ffi::Buffer")]
            rets = [p.split()[-1] for p in params if p.startswith("ffi::ResultBuffer")]
            return bufs, rets
    raise AssertionError(f"no {impl} in the native sources")


def test_op_table_matches_the_cpp_bindings():
    """native.OP_TABLE is the one declaration of every native op: the handler bindings of the C++
    source have exactly its arrays (count, int32 or float), attributes (names, types, order) and
    outputs, and the implementations name their parameters as the table does."""
    cpp = _cpp_bindings()
    assert sorted(cpp) == sorted(op.symbol for op in native.OP_TABLE.values())
    for op in native.OP_TABLE.values():
        args, attrs, rets = cpp[op.symbol]
        kind = lambda names: ["i32" if n.endswith(":i32") else "f" for n in names]
        assert args == kind(op.args), op.name
        assert rets == kind(op.rets), op.name
        assert attrs == [(n, t) for n, t in op.attrs], op.name
        bufs, outs = _cpp_signature(op.symbol)
        assert bufs == [a.split(":")[0] for a in op.args], op.name
        assert outs == [r.split(":")[0] for r in op.rets], op.name


def test_native_constant_orders_match_the_cpp_enums():
    """The Johnson–Cook constant vector (plasticity.MATERIAL_CONSTANT_SLOTS) follows the enum of
    native_material.cc, the SIMD paths the Isa enum of native_simd.h, and every equation of state
    the key allows has an index in the material loop (native.NATIVE_EOS, not the key's order)."""
    import re
    from jsph.physics import plasticity
    from jsph.core.keys import KEYS
    text = (library._HERE / "native_material.cc").read_text()
    enum = re.search(r"enum \{ (k\w+(?:, k\w+)*) \};", text).group(1).split(", ")
    assert enum[-1] == "kNc"
    assert enum[:-1] == [c for _, c in plasticity.MATERIAL_CONSTANT_SLOTS]
    isa = re.search(r"enum class Isa : int \{([^}]*)\}", (library._HERE /
    "native_simd.h").read_text())
    order = [m.group(1).lower() for m in re.finditer(r"k(\w+) = \d", isa.group(1))]
    assert order == list(native.SIMD_PATHS)
    assert sorted(native.NATIVE_EOS) == sorted(KEYS["material.eos"].choices)
    assert "if (eos == 0) return k.K * mu;" in text      # index 0: the linear EOS, p = K mu


def test_a_call_that_breaks_the_table_is_refused():
    """A native call with an array too few, an int array where a float one belongs, or an
    attribute the table does not declare stops with a message naming the op."""
    x = jnp.zeros((4, 3), jnp.float32)
    shapes = lambda x, *_: jax.ShapeDtypeStruct(x.shape, x.dtype)
    with pytest.raises(TypeError, match="'grad'.*attributes"):
        native.ffi._native_call("grad", shapes, {"h": 1.0, "stored": 0, "k": 2})
    call = native.ffi._native_call("grad", shapes, {"h": 1.0, "stored": 0})
    with pytest.raises(TypeError, match="'grad': 5 arrays"):
        call(x, jnp.zeros((1, 4), jnp.int32), x, x, x)
    with pytest.raises(TypeError, match="argument 'j'"):
        call(x, x, x, x, x, x)
