"""Johnson–Cook material point (Eq. (9)) driven directly with a prescribed F(t), against closed forms
solved here with scipy; objectivity; adiabatic heating; gradient safety; the Mie–Grüneisen EOS
against the Rankine–Hugoniot relation.

The homogeneous "uniaxial" path is the isochoric stretch F = diag(lam, lam^-1/2, lam^-1/2),
lam = exp(eps): J = 1, so the pressure is zero and sigma_xx - sigma_yy = q (von Mises). After yield
the flow stress obeys q = sigma_Y(p, pdot, T) with p = eps - q/(3G) (the elastic part of the
logarithmic strain is q/(3G)) and pdot -> eps_dot; the reference solves that scalar equation with
brentq, independently of the engine's return map.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from jsph.physics import eos, plasticity

TABLE2 = dict(E=70e9, nu=0.3, rho=2700.0, A=148.4e6, B=345.5e6, N=0.183, C=0.001, pdot0=1.0,
              M=0.9, T0=300.0, T_melt=916.0, cp=904.0, taylor_quinney=0.9)


def params(**over):
    d = dict(TABLE2, **over)
    return {f"material.{k}": jnp.asarray(v, jnp.float64) for k, v in d.items()}


def jc_closed_form(c, p, pdot, T):
    """Eq. (9) written out independently of jsph (plain floats)."""
    rate = 1.0 + c["C"] * math.log(max(pdot / c["pdot0"], 1.0))
    theta = min(max((T - c["T0"]) / (c["T_melt"] - c["T0"]), 0.0), 1.0)
    return (c["A"] + c["B"] * max(p, 0.0) ** c["N"]) * rate * (1.0 - theta ** c["M"])


def uniaxial(e):
    lam = np.exp(e)
    return np.diag([lam, lam**-0.5, lam**-0.5])


def drive(p, Fs, dt, T_init=300.0, **kw):
    """Run the material point through the deformation gradients Fs (m+1, 3, 3)."""
    Fs = jnp.asarray(Fs)

    def body(c, i):
        sig, pp, T = c
        o = plasticity.material_update(p, Fs[i - 1][None], Fs[i][None], sig, pp, T,
                                       jnp.ones(1), dt, **kw)
        return (o["sigma"], o["p"], o["T"]), {k: o[k][0] for k in ("q", "p", "pdot", "T", "sigma")}

    c0 = (jnp.zeros((1, 3, 3)), jnp.zeros(1), jnp.full(1, T_init))
    _, hist = jax.jit(lambda: jax.lax.scan(body, c0, jnp.arange(1, Fs.shape[0])))()
    return {k: np.asarray(v) for k, v in hist.items()}


def uniaxial_run(rate, eps_end=0.5, n=1000, T_init=300.0, **over):
    p = params(**over)
    eps = np.linspace(0.0, eps_end, n + 1)
    Fs = np.stack([uniaxial(e) for e in eps])
    return eps[1:], drive(p, Fs, eps_end / rate / n, T_init), p


def reference_q(c, eps, rate, T):
    G = c["E"] / (2 * (1 + c["nu"]))
    f = lambda q: q - jc_closed_form(c, eps - q / (3 * G), rate, T)
    return brentq(f, 1.0, 3 * G * eps)


@pytest.mark.parametrize("case", ["hardening", "rate", "rate_below_pdot0", "temperature"])
def test_uniaxial_flow_stress_matches_eq9(case):
    over, rate, T_init = dict(taylor_quinney=0.0), 1e3, 300.0
    if case == "rate":
        over["C"], rate = 0.1, 1e5        # exaggerated C so the rate factor (2.15) is far above 1 %
    if case == "rate_below_pdot0":
        over["C"], rate = 0.1, 0.2        # below pdot0: the log is guarded, factor exactly 1
    if case == "temperature":
        T_init = 650.0                    # held (no heating): thermal factor 1 - (350/616)^0.9
    eps, h, _ = uniaxial_run(rate, T_init=T_init, **over)
    c = dict(TABLE2, **over)
    G = c["E"] / (2 * (1 + c["nu"]))
    q_first_yield = c["A"] * (1 - min(max((T_init - 300) / 616, 0), 1) ** 0.9)
    sel = eps > 2 * q_first_yield / (3 * G) + 0.01     # well past yield
    errs = [abs(h["q"][k] / reference_q(c, eps[k], rate, T_init) - 1.0) for k in np.nonzero(sel)[0][::25]]
    assert max(errs) < 0.01, (case, max(errs))
    assert np.all(np.abs(h["sigma"][:, 0, 0] - h["sigma"][:, 1, 1] - h["q"]) < 1e-6 * h["q"].max())
    if case == "rate":
        # pdot = eps_dot (1 - (dq/deps) / 3G), the slope taken from the reference curve
        for k in np.nonzero(sel)[0][::50]:
            de = 1e-4
            slope = (reference_q(c, eps[k] + de, rate, T_init)
                     - reference_q(c, eps[k] - de, rate, T_init)) / (2 * de)
            expect = rate * (1.0 - slope / (3 * G))
            assert abs(h["pdot"][k] / expect - 1.0) < 0.01, (eps[k], h["pdot"][k], expect)


def test_thermal_softening_acts():
    """Same strain path: a higher temperature gives a lower flow stress, by the factor of Eq. (9);
    at T_melt the material carries no deviatoric stress."""
    _, cold, _ = uniaxial_run(1e3, taylor_quinney=0.0)
    _, hot, _ = uniaxial_run(1e3, T_init=600.0, taylor_quinney=0.0)
    _, melt, _ = uniaxial_run(1e3, T_init=916.0, taylor_quinney=0.0)
    assert hot["q"][-1] < cold["q"][-1]
    # at equal plastic strain the ratio is the thermal factor (same hardening, same rate)
    factor = 1.0 - (300.0 / 616.0) ** 0.9
    k_cold = np.searchsorted(cold["p"], 0.3)
    k_hot = np.searchsorted(hot["p"], 0.3)
    ratio = (hot["q"][k_hot] / cold["q"][k_cold])
    assert abs(ratio / factor - 1.0) < 0.01, ratio
    assert melt["q"].max() < 1e-6 * cold["q"].max()


def test_thermal_softening_switch_off():
    eps, on, p = uniaxial_run(1e3, T_init=600.0, taylor_quinney=0.0)
    Fs = np.stack([uniaxial(e) for e in np.linspace(0, 0.5, 1001)])
    off = drive(p, Fs, 0.5 / 1e3 / 1000, 600.0, thermal_softening=False)
    _, cold, _ = uniaxial_run(1e3, taylor_quinney=0.0)
    np.testing.assert_allclose(off["q"], cold["q"], rtol=1e-9)
    assert on["q"][-1] < 0.8 * off["q"][-1]


def test_adiabatic_heating():
    """dT = 0.9 W_p / (rho c_p) within 1 %, W_p = stress work - stored elastic energy computed by
    the test from the stress history and the prescribed strain (trapezoid)."""
    rate, n, eps_end = 1e4, 2000, 1.0
    eps, h, _ = uniaxial_run(rate, eps_end=eps_end, n=n)
    c = TABLE2
    G = c["E"] / (2 * (1 + c["nu"]))
    # isochoric: sigma : D dt = (sigma_xx - sigma_yy) d eps = q d eps
    q = np.concatenate([[0.0], h["q"]])
    work = np.sum(0.5 * (q[1:] + q[:-1]) * np.diff(np.concatenate([[0.0], eps])))
    elastic = q[-1] ** 2 / (6 * G)
    W_p = work - elastic
    dT = h["T"][-1] - 300.0
    expect = 0.9 * W_p / (c["rho"] * c["cp"])
    assert dT > 50.0
    assert abs(dT / expect - 1.0) < 0.01, (dT, expect)
    # and the heat softened the material against the isothermal run
    _, iso, _ = uniaxial_run(rate, eps_end=eps_end, n=n, taylor_quinney=0.0)
    assert h["q"][-1] < iso["q"][-1]


def _rot(th):
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_objectivity_superposed_rotation():
    """F = R(t) U(t): the same von Mises stress and plastic strain as U(t) alone, and the stress
    is the rotated one, sigma = R sigma_U R^T (Hughes–Winget is incrementally objective)."""
    n, eps_end, rate = 1000, 0.4, 1e3
    eps = np.linspace(0, eps_end, n + 1)
    p = params(taylor_quinney=0.0)
    dt = eps_end / rate / n
    U = drive(p, np.stack([uniaxial(e) for e in eps]), dt)
    RU = drive(p, np.stack([_rot(4.0 * e) @ uniaxial(e) for e in eps]), dt)
    np.testing.assert_allclose(RU["q"], U["q"], rtol=1e-6, atol=1e-3)
    # the rotated path's increments are not exactly those of U (Hughes–Winget is second order in
    # the non-commuting stretch and spin): a few 1e-9 of plastic strain at the onset of yield
    np.testing.assert_allclose(RU["p"], U["p"], rtol=1e-6, atol=1e-7)
    R = _rot(4.0 * eps_end)
    rotated = R @ U["sigma"][-1] @ R.T
    assert np.max(np.abs(RU["sigma"][-1] - rotated)) < 2e-3 * U["q"][-1]


def test_rigid_rotation_of_prestressed_state():
    """A pure rigid rotation after loading rotates the stress exactly (Cayley increment is an exact
    rotation) and produces no plastic strain."""
    p = params(taylor_quinney=0.0)
    e0 = 0.0015                             # elastic preload: q = 3G e0 = 121 MPa < A
    Fload = uniaxial(e0)
    Fs = [np.eye(3), Fload] + [_rot(th) @ Fload for th in np.linspace(0, 2.0, 201)[1:]]
    h = drive(p, np.stack(Fs), 1e-7)
    R = _rot(2.0)
    rot = R @ h["sigma"][0] @ R.T
    np.testing.assert_allclose(h["sigma"][-1], rot, atol=1e-9 * abs(h["sigma"][0]).max() + 1.0)
    assert h["p"].max() == 0.0


def test_gradients_finite_at_zero_stress_and_match_fd():
    p = params()
    F0 = jnp.eye(3)[None]

    def P_sum(F, A):
        q = dict(p, **{"material.A": A})
        o = plasticity.material_update(q, F0, F, jnp.zeros((1, 3, 3)), jnp.zeros(1),
                                       jnp.full(1, 300.0), jnp.ones(1), 1e-9)
        return jnp.sum(o["P"] ** 2) + jnp.sum(o["T"]) + jnp.sum(o["p"])
    gF, gA = jax.jit(jax.grad(P_sum, argnums=(0, 1)))(F0, p["material.A"])
    assert np.all(np.isfinite(np.asarray(gF))) and np.isfinite(float(gA))
    # a yielding step: AD through the return map against central differences in A
    F1 = jnp.asarray(uniaxial(0.02))[None]

    def q_of(A):
        q = dict(p, **{"material.A": A})
        o = plasticity.material_update(q, F0, F1, jnp.zeros((1, 3, 3)), jnp.zeros(1),
                                       jnp.full(1, 300.0), jnp.ones(1), 1e-6)
        return o["q"][0] + 1e3 * o["T"][0]
    A = p["material.A"]
    ad = float(jax.jit(jax.grad(q_of))(A))
    hA = 1e3
    qj = jax.jit(q_of)
    fd = float((qj(A + hA) - qj(A - hA)) / (2 * hA))
    assert np.isfinite(ad) and abs(ad - fd) < 1e-4 * abs(fd), (ad, fd)


def test_radial_return_implicit_derivative_equals_finite_differences_of_an_independent_root():
    """plasticity.radial_return is differentiated implicitly (g(dp; theta) = 0 at the root). Its
    JVP in every input (trial stress, plastic strain, temperature, G, dt and the constants A, B,
    N, C) equals central differences of the root found by scipy's brentq on Eq. (9) written out
    independently, at yielding points (slow and fast rates, cold and hot, p = 0 and p > 0), and
    is zero at points that stay elastic; reverse mode gives the same numbers. float64."""
    c = dict(TABLE2)
    G = c["E"] / (2 * (1 + c["nu"]))
    pts = [(4e8, 0.0, 300.0, 1e-9), (3e8, 0.2, 500.0, 1e-7), (6e8, 0.05, 350.0, 1e-5),
           (2.5e8, 0.4, 800.0, 1e-9), (1e8, 0.3, 300.0, 1e-9)]    # the last stays elastic
    # First plastic steps of an impact (p = 0.238, dt = 1.6e-10 s): the trial stress just over
    # yield, the root at 0.5 and 0.86 of pdot0 dt (rate factor 1) and just past it (rate factor
    # > 1, where the root moves four orders of magnitude slower with the trial stress)
    dt_k, p_k, T_k = 1.6109e-10, 0.2378, 331.76
    H = c["B"] * c["N"] * p_k ** (c["N"] - 1) * (1 - ((T_k - c["T0"]) / (c["T_melt"] - c["T0"])) ** c["M"])
    pts += [(jc_closed_form(c, p_k, 0.0, T_k) + (3 * G + H) * f * c["pdot0"] * dt_k, p_k, T_k, dt_k)
            for f in (0.5, 0.856, 2.0)]

    def root(q, p0, T, dt, G=G, **k):
        cc = dict(c, **k)
        f = lambda x: q - 3 * G * x - jc_closed_form(cc, p0 + x, x / dt, T)
        return brentq(f, 0.0, q / (3 * G), xtol=1e-30, rtol=1e-15) if f(0.0) > 0 else 0.0

    names = ("q", "p", "T", "G", "dt", "A", "B", "N", "C")

    def jsph_root(z, pt):
        q, p0, T, dt = pt
        th = dict(zip(names, (q, p0, T, G, dt, c["A"], c["B"], c["N"], c["C"])))
        th = {k: v * (1 + z[i]) for i, (k, v) in enumerate(th.items())}
        pr = params(A=th["A"], B=th["B"], N=th["N"], C=th["C"])
        one = lambda a: jnp.asarray([a], jnp.float64)
        return plasticity.radial_return(pr, one(th["q"]), one(th["p"]), one(th["T"]), th["G"],
                                        th["dt"])[0]

    z0 = jnp.zeros(len(names))
    for pt in pts:
        jac = np.asarray(jax.jit(jax.jacfwd(lambda z: jsph_root(z, pt)))(z0))
        rev = np.asarray(jax.jit(jax.grad(lambda z: jsph_root(z, pt)))(z0))
        np.testing.assert_allclose(rev, jac, rtol=1e-12, atol=1e-30)
        q, p0, T, dt = pt
        base = dict(zip(names, (q, p0, T, G, dt, c["A"], c["B"], c["N"], c["C"])))
        x0 = root(q, p0, T, dt)
        if x0 == 0.0:
            assert np.all(jac == 0.0)
            continue
        assert float(jsph_root(z0, pt)) == pytest.approx(x0, rel=1e-8), pt
        for i, k in enumerate(names):
            if (k == "p" and p0 == 0.0) or (k == "T" and T == c["T0"]):
                continue              # p = 0 and T = T0 are kinks (p^N and the clipped theta^M)
            # a step far inside the few pascals over which a first step's root changes slope
            h = 1e-9 if dt == dt_k else 1e-6
            up = {kk: v * (1 + h) if kk == k else v for kk, v in base.items()}
            dn = {kk: v * (1 - h) if kk == k else v for kk, v in base.items()}
            args = lambda b: (b["q"], b["p"], b["T"], b["dt"])
            kw = lambda b: {"G": b["G"], "A": b["A"], "B": b["B"], "N": b["N"], "C": b["C"]}
            fd = (root(*args(up), **kw(up)) - root(*args(dn), **kw(dn))) / (2 * h)
            # at first yield, the differences' own error: brentq's root is exact to the rounding
            # of g, ~ eps q, over the slope 3G (about 1e-6 of fd at h = 1e-9)
            noise = 4 * np.finfo(float).eps * q / (3 * G) / (2 * h) if dt == dt_k else 0.0
            assert abs(jac[i] - fd) <= 1e-6 * abs(x0) + 1e-7 * abs(fd) + noise, (pt, k, jac[i], fd)


def test_linear_eos_and_mie_gruneisen_hugoniot():
    """Linear: p = K mu. Mie–Grüneisen: with the heat equal to the Hugoniot energy
    e_H = p_H eta / 2 (per reference volume, Rankine–Hugoniot, eta = 1 - rho0/rho), p equals the
    shock pressure p_H = rho0 c0^2 eta / (1 - s eta)^2 of the linear U_s-u_p Hugoniot."""
    p = params()
    p.update({k: jnp.asarray(v, jnp.float64) for k, v in eos.STEINBERG_AL.items()})
    J = jnp.asarray([0.98, 0.9, 0.8])
    K = 70e9 / (3 * (1 - 0.6))
    np.testing.assert_allclose(eos.pressure("linear", p, J, jnp.zeros(3)), K * (1 / J - 1), rtol=1e-12)
    rho0, c0, s = 2700.0, 5386.0, 1.339
    eta = 1.0 - np.asarray(J)
    pH = rho0 * c0**2 * eta / (1 - s * eta) ** 2
    eH = 0.5 * pH * eta
    np.testing.assert_allclose(eos.pressure("mie-gruneisen", p, J, jnp.asarray(eH)), pH, rtol=1e-10)
    # weak compression: both options reduce to a linear bulk response
    mu = 1e-5
    pm = float(eos.pressure("mie-gruneisen", p, jnp.asarray([1 / (1 + mu)]), jnp.zeros(1))[0])
    assert abs(pm / (rho0 * c0**2 * mu) - 1) < 1e-4


def test_plane_strain_matches_3d_embedding():
    """A 2D (plane strain) F gives the same stress as the 3D F with F_zz = 1, including the
    out-of-plane stress that J2 sees."""
    p = params(taylor_quinney=0.0)
    eps = np.linspace(0, -0.1, 201)                  # uniaxial compression strain (J < 1)
    F3 = np.stack([np.diag([np.exp(e), 1.0, 1.0]) for e in eps])
    dt = 0.1 / 1e3 / 200
    h3 = drive(p, F3, dt)
    Fs = jnp.asarray(F3[:, :2, :2])

    def body(c, i):
        sig, pp, T = c
        o = plasticity.material_update(p, Fs[i - 1][None], Fs[i][None], sig, pp, T, jnp.ones(1), dt)
        return (o["sigma"], o["p"], o["T"]), (o["q"][0], o["P"][0])
    _, (q2, P2) = jax.lax.scan(body, (jnp.zeros((1, 3, 3)), jnp.zeros(1), jnp.full(1, 300.0)),
                               jnp.arange(1, len(eps)))
    np.testing.assert_allclose(np.asarray(q2), h3["q"], rtol=1e-10, atol=1e-3)
    assert h3["p"][-1] > 0.05                        # yielded
    assert abs(h3["sigma"][-1, 2, 2]) > 1e8          # the out-of-plane stress is really there


def test_sph_step_gradient_finite():
    """d(kinetic energy after a few Johnson–Cook SPH steps)/dA is finite and matches central
    differences (the return map, the safe powers and the rate guard are all differentiable)."""
    from jsph import diagnostics, step as S
    from jsph.core import geometry
    from jsph.physics.model import build_model
    s = 1e-6
    ps = geometry.box([4e-6, 4e-6, 4e-6], s, "sc", 0, 0.5)
    model = build_model(ps, 1.2 * s, ["sph"], options={"material": "johnson_cook", "eos": "linear"},
                        extra={"volume0": jnp.asarray(ps.volume)}, dtype=jnp.float64)
    p = params()
    p["run.dt"] = jnp.asarray(0.2 * s / 5908.0)
    X = np.asarray(model.X)
    v0 = jnp.asarray(400.0 * (X - X.mean(0)) / 2e-6 * np.array([1.0, -1.0, 0.0]))
    step = S.make_step(model)
    obs = diagnostics.make_observe(model)

    def ke(A):
        q = dict(p, **{"material.A": A})
        st = S.initial_state(model, q, v0)
        st, _ = S.rollout(step, q, st, 10)
        return jnp.sum(obs(q, st)["kinetic"])
    A = p["material.A"]
    # forward mode: one compiled program gives the value (for the differences) and the tangent
    both = jax.jit(lambda a: jax.jvp(ke, (a,), (jnp.ones_like(a),)))
    _, g = both(A)
    fd = (float(both(A * 1.001)[0]) - float(both(A * 0.999)[0])) / (0.002 * float(A))
    assert np.isfinite(float(g)) and abs(float(g) - fd) < 0.02 * abs(fd), (float(g), fd)
