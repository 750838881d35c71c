"""Johnson–Cook thermo-visco-plasticity for the TLSPH core (§2.2, Eq. (9)), with adiabatic heating,
an equation of state for the pressure (`jsph.physics.eos`) and the reference-configuration update
that keeps the total-Lagrangian neighbourhoods usable at plastic strains of 5 and more.

Flow stress, Eq. (9):

    sigma_Y = (A + B p^N) (1 + C ln max(pdot/pdot0, 1)) (1 - theta^M),
    theta = clip((T - T0) / (T_melt - T0), 0, 1)

The logarithm is guarded below pdot0 (the rate factor never drops under 1); theta is clipped so
that a melted particle (T >= T_melt) has no strength. The thermal factor really acts (option
``thermal_softening``, default on), unlike LAMMPS SMD's Johnson–Cook where it is commented out.

Kinematics (objective, no eigendecomposition, every gradient finite):
the Cauchy stress sigma = s - p I is updated hypoelastically in the current configuration.

- F^n (stored) and F^{n+1} (this step) come from `sph.deformation_gradient`; F is linear in the
  positions, so F^{n+1} - F^n = dt * sph.deformation_gradient(model, v_half) exactly.
- Hughes & Winget (1980, doi:10.1002/nme.1620151210) midpoint increment: with F_mid = (F^n+F^{n+1})/2,
      dL = (F^{n+1} - F^n) F_mid^{-1},  dD = sym dL,  dW = skew dL,
      Q = (I - dW/2)^{-1} (I + dW/2)           (Cayley transform: an exact rotation)
  The deviator is rotated with Q (s -> Q s Q^T), which for a rigid rotation R^n -> R^{n+1} is
  exactly R^{n+1} R^{n T}: the update is incrementally objective (tests/test_plasticity.py).
- Elastic predictor s_tr = Q s^n Q^T + 2 G dev(dD); J2 radial return, Eq. (9) solved implicitly
  for dp (safeguarded Newton with bisection fallback, fixed iteration count so it traces; its
  derivative is implicit, at the root: `radial_return`). With option kernels = 'native' the
  per-particle update (`_material_point`) runs as one C++ pass (jsph/native/native_material.cc)
  whose Newton iteration stops once converged, and its tangent as a second C++ pass on dual
  numbers at that root; both equal `_material_point` and its JVP (tests/test_native.py).
- Pressure p = eos.pressure(J) with the total volume ratio J (a state function).
- First Piola–Kirchhoff stress for the TLSPH force: P = J sigma F^{-T} (J and F relative to the
  current reference configuration).

2D runs are plane strain: F is embedded in 3x3 with F_zz = 1, and the 3x3 Cauchy stress (with its
out-of-plane component, which J2 needs) is carried.

Energy bookkeeping (per particle, in J, so it survives a re-reference untouched):
- ``e_int``: integrated stress power, trapezoidal in the stress: + V (P^n + P^{n+1})/2 : (F^{n+1}-F^n).
  Because f_i . v_i = -sum V P : grad v exactly for the TLSPH force, this matches the kinetic energy
  change of the central-difference integrator to O(dt^2) per step: the balance closes.
- ``w_p``: plastic dissipation, sum of J q dp V (q the von Mises stress after the return).
- stored elastic energy = e_int - w_p (reported as ``internal``); heat = taylor_quinney * w_p.
- Adiabatic heating: dT = taylor_quinney * q dp / (rho c_p), rho = rho_0 / J.

Reference-configuration update (`rereference`): when the Green strain relative to the current
reference exceeds ``numerics.rereference_strain`` at any particle (option ``rereference``), the step
sets ERR_DISTORTION, the guarded scan freezes at that step, and the host driver calls
`rereference_simulation`: the current positions become the reference X, the volumes become the
current volumes (masses are kept in ``extra['volume0']``), neighbour lists and the correction L
are rebuilt on the host with the same capacity when it fits (larger otherwise: one recompile),
F resets to I, and the Cauchy stress, p, T and energies carry over unchanged; P resets to sigma.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import elastic, eos
from .. import native
from ..core.errors import ERR_DISTORTION, ERR_NONFINITE, ERR_REFERENCE, SingularReference
from .model import Model, State, reference_fields
from ..core.neighbors import NeighborOverflowError

NEWTON_ITERATIONS = 24


# ---------------------------------------------------------------------------------------------
# Gradient-safe elementwise helpers (double jnp.where: the untaken branch never sees a bad input)
# ---------------------------------------------------------------------------------------------
def _safe_pow(x, a):
    """x^a for x >= 0, 0 at x <= 0, with finite gradients at 0 (the true one is infinite for a < 1).
    Written exp(a ln x): XLA's CPU pow with a traced exponent ran 2.4x slower than exp and log on
    this machine (same value to about 1 ulp)."""
    ok = x > 0
    return jnp.where(ok, jnp.exp(a * jnp.log(jnp.where(ok, x, 1.0))), 0.0)


def _safe_sqrt(x):
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _log_rate(ratio):
    """ln max(ratio, 1): the rate term of Eq. (9), guarded below pdot0."""
    ok = ratio > 1.0
    return jnp.where(ok, jnp.log(jnp.where(ok, ratio, 1.0)), 0.0)


def _embed3(A, fill=1.0):
    """(n, d, d) -> (n, 3, 3), with A_zz = fill for d = 2 (plane strain)."""
    d = A.shape[-1]
    if d == 3:
        return A
    out = jnp.zeros(A.shape[:-2] + (3, 3), A.dtype).at[..., :d, :d].set(A)
    return out.at[..., 2, 2].set(fill)


def _inv3(A):
    """Inverse of (..., 3, 3) matrices by the adjugate (plain products: cheap and smooth)."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    co = jnp.stack([jnp.stack([e * i - f * h, c * h - b * i, b * f - c * e], -1),
                    jnp.stack([f * g - d * i, a * i - c * g, c * d - a * f], -1),
                    jnp.stack([d * h - e * g, b * g - a * h, a * e - b * d], -1)], -2)
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    safe = jnp.where(det != 0, det, 1.0)
    return co / safe[..., None, None], det


def _dev(A):
    tr = jnp.trace(A, axis1=-2, axis2=-1)
    return A - tr[..., None, None] / 3.0 * jnp.eye(3, dtype=A.dtype)


def von_mises(s):
    """Von Mises equivalent stress sqrt(3/2 s:s) of a deviator s (..., 3, 3), gradient-safe."""
    return _safe_sqrt(1.5 * jnp.sum(s * s, axis=(-2, -1)))


# ---------------------------------------------------------------------------------------------
# Eq. (9)
# ---------------------------------------------------------------------------------------------
def thermal_factor(params, T, enabled=True):
    """1 - theta^M with theta = clip((T - T0)/(T_melt - T0), 0, 1); 1 when softening is off."""
    if not enabled:
        return jnp.ones_like(T)
    theta = (T - params["material.T0"]) / (params["material.T_melt"] - params["material.T0"])
    theta = jnp.clip(theta, 0.0, 1.0)
    return 1.0 - _safe_pow(theta, params["material.M"])


def _hardening_and_rate(params, p, ratio):
    """The strain and rate factors of Eq. (9): (p^N, A + B p^N, 1 + C ln max(ratio, 1)), with
    ratio = pdot / pdot0. Shared by `flow_stress` and the Newton iteration's `_flow_and_slope`."""
    pN = _safe_pow(p, params["material.N"])
    hard = params["material.A"] + params["material.B"] * pN
    return pN, hard, 1.0 + params["material.C"] * _log_rate(ratio)


def flow_stress(params, p, pdot, T, thermal_softening=True):
    """Johnson–Cook yield stress sigma_Y [Pa], Eq. (9): p plastic strain, pdot its rate [1/s],
    T temperature [K]; all (n,) or scalars."""
    _, hard, rate = _hardening_and_rate(params, p, pdot / params["material.pdot0"])
    return hard * rate * thermal_factor(params, T, thermal_softening)


def _flow_and_slope(params, p, dp, dt, therm):
    """sigma_Y(p + dp, dp/dt, T) of Eq. (9) and its slope d sigma_Y / d dp, for the Newton
    iteration of `radial_return`. The thermal factor `therm` = 1 - theta^M is passed in (T is fixed
    during the return), and the slope reuses the power and the logarithm of the flow stress
    (d (p^N)/dp = N p^N / p), so an iteration costs one pow and one log per particle, not five
    pows and two logs: the return is most of the plastic stress update's time. The slope only
    guides the iteration (the root is bracketed): N p^N / max(p, 1e-12) stays finite as p -> 0,
    where the true slope of p^N is infinite."""
    B, N, C = (params[f"material.{k}"] for k in "BNC")
    pt = p + dp
    ratio = dp / dt / params["material.pdot0"]
    ptN, hard, rate = _hardening_and_rate(params, pt, ratio)
    y = hard * rate * therm
    d_hard = B * N * ptN / jnp.maximum(pt, 1e-12)
    fast = ratio > 1.0
    d_rate = jnp.where(fast, C / jnp.where(fast, dp, 1.0), 0.0)
    return y, (d_hard * rate + hard * d_rate) * therm


def radial_return(params, q_tr, p, T, G, dt, thermal_softening=True, iterations=NEWTON_ITERATIONS,
                  root=None):
    """Plastic strain increment dp (n,) >= 0 solving the J2 consistency condition

        q_tr - 3 G dp = sigma_Y(p + dp, dp / dt, T)

    (elastic, dp = 0, when q_tr <= sigma_Y(p, 0, T)). g(dp) = q_tr - 3G dp - sigma_Y is strictly
    decreasing, g(0) > 0 when yielding and g((q_tr - sigma_Y(p, 0, T)) / 3G) <= 0: the root is
    bracketed; Newton steps that leave the bracket are replaced by bisection.

    Derivative: implicit, from g(dp; theta) = 0 at the root, d dp = -(dg/dtheta . dtheta) /
    (dg/d dp) where yielding and 0 where not (`_return_tangent`), instead of through the
    iterations: one evaluation of g's derivatives instead of the tangents of `iterations` Newton
    steps, and exact at the converged root whatever path the iterations took.

    root: the root where it is already known (the native value loop's, `_material_point_tangent`),
    then differentiated the same way without iterating."""
    if root is not None:
        return _return_at(params, q_tr, p, T, G, dt, thermal_softening, root)
    return _return(params, q_tr, p, T, G, dt, thermal_softening, iterations)


def _g(params, q_tr, p, T, G, dt, x, thermal_softening):
    """The consistency residual q_tr - 3 G x - sigma_Y(p + x, x / dt, T) of `radial_return`."""
    return q_tr - 3.0 * G * x - flow_stress(params, p + x, x / dt, T, thermal_softening)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7))
def _return(params, q_tr, p, T, G, dt, thermal_softening, iterations):
    return _newton_return(params, q_tr, p, T, G, dt, thermal_softening, iterations)


def _implicit_tangent(ts, x, theta, dtheta):
    """d x at the root x of g(theta, x) = 0: -(dg/dtheta . dtheta) / (dg/dx) where x > 0."""
    g = lambda th, x: _g(*th, x, ts)
    _, dg = jax.jvp(lambda *th: g(th, x), theta, dtheta)
    # the exact slope of g in x (the iteration's slope is only a guide near p = 0); at x > 0
    x_safe = jnp.where(x > 0, x, 1.0)
    _, dgdx = jax.jvp(lambda x: g(theta, x), (x_safe,), (jnp.ones_like(x),))
    return jnp.where(x > 0, -dg / dgdx, 0.0)


@_return.defjvp
def _return_tangent(ts, iterations, primals, tangents):
    x = _return(*primals, ts, iterations)
    return x, _implicit_tangent(ts, x, tuple(primals), tuple(tangents))


@functools.partial(jax.custom_jvp, nondiff_argnums=(6,))
def _return_at(params, q_tr, p, T, G, dt, thermal_softening, root):
    """`radial_return` whose root is given (the value of a converged iteration elsewhere)."""
    return root


@_return_at.defjvp
def _return_at_tangent(ts, primals, tangents):
    x = primals[-1]
    return x, _implicit_tangent(ts, x, tuple(primals[:-1]), tuple(tangents[:-1]))


def _newton_return(params, q_tr, p, T, G, dt, thermal_softening, iterations):
    """The root of `radial_return` by bracketed Newton iterations (its value only)."""
    y0 = flow_stress(params, p, jnp.zeros_like(p), T, thermal_softening)
    yielding = q_tr > y0
    lo = jnp.zeros_like(q_tr)
    # g(hi) = y0 - sigma_Y(p + hi, hi / dt, T) <= 0, as sigma_Y only grows with dp: a bracket as
    # wide as the excess over yield, which its bisection resolves relative to the root's size. A
    # first plastic step's root, dp ~ pdot0 dt, sits at the rate factor's kink; from q_tr / 3G,
    # 24 halvings leave it off by up to pdot0 dt, and the implicit tangent then takes the slope
    # of the kink's wrong side (docs/validation.md, "The radial return at first yield").
    hi = jnp.where(yielding, (q_tr - y0) / (3.0 * G), 0.0)
    x = 0.5 * (lo + hi)
    therm = thermal_factor(params, T, thermal_softening)

    def body(_, c):
        x, lo, hi = c
        # The barrier makes XLA compute sigma_Y and its slope once per iteration: without it the
        # three carried arrays were three fusions, each recomputing the pow and the log.
        y, dy = jax.lax.optimization_barrier(_flow_and_slope(params, p, x, dt, therm))
        gx = q_tr - 3.0 * G * x - y
        lo = jnp.where(gx > 0, x, lo)
        hi = jnp.where(gx > 0, hi, x)
        xn = x - gx / (-3.0 * G - dy)
        inside = (xn >= lo) & (xn <= hi)      # non-strict: a converged x stays put
        return jnp.where(inside, xn, 0.5 * (lo + hi)), lo, hi

    # fori_loop with a static trip count: a small jaxpr, and reverse-mode differentiable (scan).
    x, _, _ = jax.lax.fori_loop(0, iterations, body, (x, lo, hi))
    return jnp.where(yielding, x, 0.0)


# ---------------------------------------------------------------------------------------------
# Material-point update (pure; used by the SPH hook and driven directly by the tests)
# ---------------------------------------------------------------------------------------------
def material_update(params, F_old, F_new, sigma, p, T, J0, dt, *, eos_kind="linear",
                    thermal_softening=True, iterations=NEWTON_ITERATIONS, root=None):
    """One hypoelastic–plastic step of a batch of material points.

    F_old, F_new (n, d, d) deformation gradients relative to the current reference; sigma (n, 3, 3)
    Cauchy stress [Pa] at F_old; p (n,) plastic strain; T (n,) temperature [K]; J0 (n,) volume ratio
    of the current reference to the initial one; dt [s].

    Returns dict: sigma (n,3,3), P (n,d,d) first Piola–Kirchhoff [Pa], p, pdot [1/s], T, dp,
    q (von Mises after the return) [Pa], J (total volume ratio), w_p_density (plastic work per unit
    reference volume of this step) [J/m^3]. root: the radial return's dp where already known
    (`radial_return`)."""
    d = F_new.shape[-1]
    I3 = jnp.eye(3, dtype=F_new.dtype)
    E, nu, rho0 = params["material.E"], params["material.nu"], params["material.rho"]
    G = E / (2.0 * (1.0 + nu))
    F3o, F3n = _embed3(F_old), _embed3(F_new)
    Fmid_inv, _ = _inv3(0.5 * (F3o + F3n))
    dL = (F3n - F3o) @ Fmid_inv                                    # Hughes–Winget increment
    dD = 0.5 * (dL + jnp.swapaxes(dL, -1, -2))
    dW = 0.5 * (dL - jnp.swapaxes(dL, -1, -2))
    Am_inv, _ = _inv3(I3 - 0.5 * dW)
    Q = Am_inv @ (I3 + 0.5 * dW)                                   # exact rotation (Cayley)
    s_old = _dev(sigma)
    s_tr = Q @ s_old @ jnp.swapaxes(Q, -1, -2) + 2.0 * G * _dev(dD)
    q_tr = von_mises(s_tr)
    dp = radial_return(params, q_tr, p, T, G, dt, thermal_softening, iterations, root)
    scale = jnp.where(q_tr > 0, 1.0 - 3.0 * G * dp / jnp.where(q_tr > 0, q_tr, 1.0), 1.0)
    s_new = s_tr * scale[..., None, None]
    q = q_tr - 3.0 * G * dp
    Fn_inv, detF = _inv3(F3n)
    J = J0 * detF
    rho = rho0 / J
    heat_rate = params["material.taylor_quinney"] / (rho * params["material.cp"])
    T_new = T + heat_rate * q * dp                                 # adiabatic heating
    heat_density = rho0 * params["material.cp"] * (T_new - params["material.T0"])
    pres = eos.pressure(eos_kind, params, J, heat_density)
    sig_new = s_new - pres[..., None, None] * I3
    P3 = detF[..., None, None] * sig_new @ jnp.swapaxes(Fn_inv, -1, -2)
    return {"sigma": sig_new, "P": P3[..., :d, :d], "p": p + dp, "pdot": dp / dt, "T": T_new,
            "dp": dp, "q": q, "J": J, "w_p_density": detF * q * dp}


# ---------------------------------------------------------------------------------------------
# Hooks called by jsph.step / jsph.diagnostics / jsph.build
# ---------------------------------------------------------------------------------------------
def _J0(model: Model):
    """Volume ratio of the current reference configuration to the initial one (n,)."""
    if "volume0" in model.extra:
        return model.volume / model.extra["volume0"]
    return jnp.ones_like(model.volume)


def initial_substate(model: Model, params) -> dict:
    """Fields merged into state.terms['sph'] at t = 0: stress-free, at T = T0 (Eq. (9)'s reference
    temperature) except the impactor, which starts at impact.temperature when the scene sets it
    (a preheated Cold Spray particle)."""
    n, d = model.n, model.dim
    dt = model.X.dtype
    T = jnp.full(n, 1.0, dt) * params["material.T0"]
    if "impact.temperature" in params:          # a static fact of the scene: which keys it sets
        T = jnp.where(model.body == model.impactor, params["impact.temperature"], T)
    return {"sigma": jnp.zeros((n, 3, 3), dt), "P": jnp.zeros((n, d, d), dt),
            "p": jnp.zeros(n, dt), "pdot": jnp.zeros(n, dt),
            "T": T,
            "e_int": jnp.zeros(n, dt), "w_p": jnp.zeros(n, dt)}


# The constants of the material-point update, in the order of the vector the native loop reads,
# each with its index name in native_material.cc's enum (tests/test_native.py compares the two):
# the params are traced (differentiable), so they travel as an array.
MATERIAL_CONSTANT_SLOTS = (
    ("material.E", "kE"), ("material.nu", "kNu"), ("material.rho", "kRho"), ("material.A", "kA"),
    ("material.B", "kB"), ("material.N", "kN"), ("material.C", "kC"),
    ("material.pdot0", "kPdot0"), ("material.T0", "kT0"), ("material.T_melt", "kTmelt"),
    ("material.M", "kM"), ("material.taylor_quinney", "kTq"), ("material.cp", "kCp"),
    ("run.dt", "kDt"), ("material.c0", "kC0"), ("material.s", "kS"),
    ("material.gamma0", "kG0"))
MATERIAL_CONSTANTS = tuple(k for k, _ in MATERIAL_CONSTANT_SLOTS)


def _pack_constants(params, dtype):
    get = lambda k: params[k] if k in params else eos.STEINBERG_AL[k]
    return jnp.stack([jnp.asarray(get(k), dtype) for k in MATERIAL_CONSTANTS])


def _material_point(c, F_old, F_new, sigma, P_old, p, T, J0, V, *, eos_index, softening,
                    iterations, root=None):
    """The per-particle part of `stress_update` as a pure function of arrays (the reference of
    the native loop `jsph_material`, and the source of its derivatives): `material_update` with
    the constants c (MATERIAL_CONSTANTS), plus the step's stress power de (trapezoid in P), its
    plastic work dwp [J] and the Green-strain norm of F_new (the re-reference trigger).
    eos_index: into native.NATIVE_EOS; softening: 0/1; iterations: of the radial return (root:
    its dp where known, `radial_return`). Returns (sigma, P, p, pdot, T, de, dwp, strain)."""
    params = dict(zip(MATERIAL_CONSTANTS, c))
    out = material_update(params, F_old, F_new, sigma, p, T, J0, params["run.dt"],
                          eos_kind=native.NATIVE_EOS[eos_index],
                          thermal_softening=bool(softening), iterations=iterations, root=root)
    de = V * 0.5 * jnp.sum((P_old + out["P"]) * (F_new - F_old), axis=(-2, -1))
    d = F_new.shape[-1]
    Ed = 0.5 * (jnp.swapaxes(F_new, -1, -2) @ F_new - jnp.eye(d, dtype=F_new.dtype))
    strain = _safe_sqrt(jnp.sum(Ed * Ed, axis=(-2, -1)))
    return (out["sigma"], out["P"], out["p"], out["pdot"], out["T"], de,
            V * out["w_p_density"], strain)


def _material_point_tangent(c, F_old, F_new, sigma, P_old, p, T, J0, V, pdot, *tangents,
                            eos_index, softening):
    """The tangents of `_material_point`'s outputs in the directions `tangents` (of c ... V), at
    the root dp = pdot dt of a radial return already solved (the native value loop's pdot): the
    reference of the native tangent loop `jsph_material_jvp`, and through its vjp that loop's
    transpose in reverse mode (no Newton iteration to redo)."""
    primals = (c, F_old, F_new, sigma, P_old, p, T, J0, V)
    root = pdot * c[MATERIAL_CONSTANTS.index("run.dt")]
    point = functools.partial(_material_point, eos_index=eos_index, softening=softening,
                              iterations=0, root=root)
    return jax.jvp(point, primals, tangents)[1]


def _material_shapes(c, F_old, F_new, sigma, *rest):
    like = lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype)
    scalar = jax.ShapeDtypeStruct(F_new.shape[:-2], F_new.dtype)
    return (like(sigma), like(F_new), *([scalar] * 6))


def material_op(model, eos_index: int, softening: int):
    """The per-particle update `_material_point` as the model's option 'kernels' says
    (`native.kernel`): natively, the C++ value loop, and for its derivative the C++ tangent loop
    on dual numbers (several directions per pass, at the value loop's root), whose transpose in
    reverse mode is the vjp of `_material_point_tangent`."""
    attrs = dict(eos_index=eos_index, softening=softening)
    if model.option("kernels", "jax") != "native":
        return native.kernel(model, "material", _material_point, _material_shapes, **attrs,
                             iterations=NEWTON_ITERATIONS)
    tangent = native.linear("material_jvp",
                            functools.partial(_material_point_tangent, **attrs),
                            lambda *a: _material_shapes(*a[:4]), lin=range(10, 19), **attrs)

    def jvp(primals, tangents, out):
        dts = [native.instantiate(t, a) for t, a in zip(tangents, primals)]
        return tangent(*primals, out[3], *dts)
    return native.kernel(model, "material", _material_point, _material_shapes, jvp=jvp,
                         **attrs, iterations=NEWTON_ITERATIONS)


def stress_update(model: Model, params, sub: dict, F, v_half):
    """Hook of step.sph_internal: (P (n, d, d), new sub-state, {error bit: (n,) bool mask}).

    sub['F'] still holds F^n when this is called (sph_internal stores F^{n+1} afterwards). v_half is
    not needed: F^{n+1} - F^n = dt * sph.deformation_gradient(model, v_half) exactly, and the
    difference is cheaper than a second gather. The per-particle work is `_material_point`, run
    by the native loop when the model's option 'kernels' is 'native' (`jsph.native`)."""
    del v_half
    dtype = F.dtype
    point = material_op(model, native.NATIVE_EOS.index(model.option("eos", "linear")),
                        int(model.option("thermal_softening", True)))
    sigma, P, p, pdot, T, de, dwp, strain = point(
        _pack_constants(params, dtype), sub["F"], F, sub["sigma"], sub["P"], sub["p"], sub["T"],
        _J0(model).astype(dtype), model.volume.astype(dtype))
    new = dict(sub)
    new.update(sigma=sigma, P=P, p=p, pdot=pdot, T=T, e_int=sub["e_int"] + de,
               w_p=sub["w_p"] + dwp)
    new["strain_energy"] = jax.ops.segment_sum(new["e_int"] - new["w_p"], model.body,
                                               num_segments=model.n_bodies)
    flags = {ERR_NONFINITE: ~jnp.all(jnp.isfinite(sigma), axis=(-2, -1))}
    if model.option("rereference", False):
        flags[ERR_DISTORTION] = strain > params["numerics.rereference_strain"]
    return P, new, flags


def observe(model: Model, params, state: State) -> dict:
    """Per-step diagnostics: stored_plastic (total plastic dissipation, J; a 'stored_' entry so
    diagnostics.total_energy counts it), heat (J), max plastic strain, max temperature, max von
    Mises stress."""
    sub = state.terms["sph"]
    wp = jnp.sum(sub["w_p"])
    return {"stored_plastic": wp, "heat": params["material.taylor_quinney"] * wp,
            "max_plastic_strain": jnp.max(sub["p"]), "max_temperature": jnp.max(sub["T"]),
            "max_von_mises": jnp.max(von_mises(_dev(sub["sigma"])))}


def outcomes(sim, params, state: State, series: dict) -> dict:
    """Differentiable plastic outcomes (jnp scalars) for `jsph grad` / calibration:
    max_plastic_strain, max_temperature [K], plastic_work [J]."""
    sub = state.terms["sph"]
    return {"max_plastic_strain": jnp.max(sub["p"]), "max_temperature": jnp.max(sub["T"]),
            "plastic_work": jnp.sum(sub["w_p"])}


def summarize(sim, params, state: State, series: dict) -> dict:
    """Summary fields of a Johnson–Cook run (p and T never decrease, so the final maxima are the
    run's maxima)."""
    sub = state.terms["sph"]
    p = np.asarray(sub["p"])
    T = np.asarray(sub["T"])
    body = np.asarray(sim.model.body)
    out = {"max_plastic_strain": float(p.max()), "max_temperature": float(T.max()),
           "max_von_mises": float(np.max(np.asarray(series["max_von_mises"]))),
           "plastic_strain_by_body": [float(p[body == b].max()) for b in range(sim.model.n_bodies)],
           "temperature_by_body": [float(T[body == b].max()) for b in range(sim.model.n_bodies)]}
    return out


# ---------------------------------------------------------------------------------------------
# Reference-configuration update (host side, between compiled chunks)
# ---------------------------------------------------------------------------------------------
def rereference(model: Model, state: State):
    """(new Model, new State): the current configuration becomes the reference.

    X <- x, V <- V det F (current volumes; masses stay rho * extra['volume0']), neighbour lists,
    kernel gradients and the correction L rebuilt within the same support 2h (same capacity when it
    fits, else the smallest that does: the caller recompiles), F <- I, P <- sigma (F = I, J = 1
    relative to the new reference), the energy-form hourglass stress Q <- Q F^T / J; sigma, p, T,
    e_int, w_p carry over. Clears ERR_DISTORTION.
    Raises errors.SingularReference (a ValueError naming the particle) if a rebuilt neighbourhood
    is degenerate. With the option kernels = 'native' the data is rebuilt by the C++ loop
    (`native.reference_data`), else by numpy."""
    dtype = model.X.dtype
    sub = state.terms["sph"]
    x = np.asarray(state.x, np.float64)
    detF = np.linalg.det(np.asarray(sub["F"], np.float64))
    vol = np.asarray(model.volume, np.float64) * detF
    body = np.asarray(model.body)
    native = model.option("kernels") == "native"     # the C++ rebuild (native.reference_data)
    try:
        changes = reference_fields(x, vol, body, model.h, model.capacity, dtype, native)
    except NeighborOverflowError:
        changes = reference_fields(x, vol, body, model.h, None, dtype, native)
    changes.update(X=jnp.asarray(x, dtype), volume=jnp.asarray(vol, dtype))
    new_model = dataclasses.replace(model, **changes)
    new_sub = restarted_substate(sub, jnp.asarray(sub["F"]), jnp.asarray(detF, dtype), dtype)
    terms = dict(state.terms, sph=new_sub)
    err = int(state.error) & ~int(ERR_DISTORTION)
    new_state = state.replace(terms=terms, error=jnp.asarray(err, jnp.int32),
                              err_step=jnp.full((), -1, jnp.int32),
                              err_index=jnp.full((), -1, jnp.int32))
    return new_model, new_state


def restarted_substate(sub: dict, F, detF, dtype) -> dict:
    """The material sub-state relative to the current configuration as the new reference (the
    host update above and the traced one of `traced_reference` share it): F <- I, P <- sigma
    (F = I, J = 1), the energy-form hourglass stress Q <- Q F^T / J (step._hourglass_energy_parts:
    as P, so its stress power holds with the new operators); sigma, p, T, e_int, w_p carry over.
    F and detF are the old deformation gradient and its determinant, in the precision the caller
    computes them in."""
    d = sub["F"].shape[-1]
    new = dict(sub, F=jnp.broadcast_to(jnp.eye(d, dtype=dtype), sub["F"].shape),
               P=sub["sigma"][:, :d, :d])
    if "hg_Q" in sub:
        new["hg_Q"] = (jnp.einsum("nab,ncb->nac", sub["hg_Q"], F)
                       / detF[:, None, None]).astype(dtype)
    return new


def min_pair_distance(x, idx, mask) -> float:
    """Smallest distance [m] between neighbours of the list (idx, mask) at positions x (host).

    Why it is watched: the hourglass pair weight V_i V_j W_ij / |X_ij|^2 grows as the inverse square
    of a reference pair's length. At 1000 m/s on the paper's grid with numerics.hourglass = 0.1,
    neighbours at the sphere's pole closed to 0.01-0.002 spacings over 10-11 reference updates,
    the weight grew 10^4-10^6 fold and the hourglass term blew up (benchmarks/hourglass.py)."""
    x = np.asarray(x, np.float64)
    idx, mask = np.asarray(idx), np.asarray(mask)
    if not mask.any():
        return float("inf")
    r2 = min(np.sum((x[idx[mask[:, k], k]] - x[mask[:, k]]) ** 2, axis=-1).min(initial=np.inf)
             for k in range(idx.shape[1]))        # slot by slot: no (n, K, d) array
    return float(np.sqrt(r2))


def rereference_simulation(sim, params, state: State):
    """Driver hook: (new Simulation, new State) after a reference update (see `rereference`).
    sim.info keeps the count and the smallest neighbour distance of any reference so far.

    If the current configuration has a particle with too few neighbours for the correction (a
    fragment that left its body), the run cannot go on from it: the Simulation is returned
    unchanged and the state keeps ERR_DISTORTION plus ERR_REFERENCE with that particle, so the
    driver (and each member of a sweep) stops there with a message naming it."""
    try:
        model, state = rereference(sim.model, state)
    except SingularReference as e:
        return sim, state.replace(error=jnp.asarray(int(state.error) | ERR_REFERENCE, jnp.int32),
                                  err_step=state.step, err_index=jnp.asarray(e.particle, jnp.int32))
    info = dict(sim.info)
    info["rereferences"] = info.get("rereferences", 0) + 1
    closest = min_pair_distance(model.X, model.nbr, model.nbr_mask) / model.spacing
    info["min_reference_pair_over_spacing"] = min(
        info.get("min_reference_pair_over_spacing", closest), closest)
    return dataclasses.replace(sim, model=model, info=info), state
