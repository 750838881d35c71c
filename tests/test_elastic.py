"""Saint Venant–Kirchhoff elasticity and the elastic validation scenes (jsph.scenes.testscenes):
bar wave speed, first longitudinal mode, energy drift, cantilever bending frequency.

Every reference is a closed form: sqrt(E/rho) (slender 3D bar), sqrt(E/((1-nu^2) rho)) (plane-strain
strip), f_1 = c / (2 L) (free-free bar), omega_1 = 1.8751^2 (H/L^2) sqrt(E'/(12 rho)) (Euler–Bernoulli
cantilever, E' = E/(1-nu^2) in plane strain). Hourglass control and viscosity are off here (pure
elastic, conservative scheme); float64."""
import math

import numpy as np
import pytest

import jax
import jax.numpy as jnp

import jsph
from jsph.physics import elastic
from jsph.diagnostics import make_observe, total_energy
from jsph.scenes.scene import validate
from jsph.step import make_step, rollout

E, NU, RHO = 70e9, 0.3, 2700.0
C_BAR = math.sqrt(E / RHO)
C_PLANE = math.sqrt(E / ((1 - NU**2) * RHO))


def _scene(kind, dim, lattice, s, length, width, **kw):
    flat = {"scene.kind": kind, "scene.dim": dim, "geometry.length": length, "geometry.width": width,
            "material.E": E, "material.nu": NU, "material.rho": RHO,
            "discretization.spacing": s, "discretization.lattice": lattice,
            "numerics.precision": "float64", "run.t_end": 1e-6, "excitation.velocity": 0.1}
    flat.update(kw)
    return jsph.build(validate(flat))


def _run(sim, n_steps, extra):
    """Roll out n_steps recording the standard observations plus extra(state) -> dict."""
    step, obs = make_step(sim.model), make_observe(sim.model)

    def ob(p, st):
        o = obs(p, st)
        o.update(extra(st))
        return o
    run = jax.jit(lambda p, st: rollout(step, p, st, n_steps, observe=ob))
    end, series = run(sim.params, sim.init(sim.params))
    return end, jax.tree_util.tree_map(np.asarray, series)


def _crossings(t, a):
    """Times where a(t) changes sign, by linear interpolation."""
    z = np.nonzero(np.sign(a[1:]) != np.sign(a[:-1]))[0]
    return t[z] - a[z] * (t[z + 1] - t[z]) / (a[z + 1] - a[z])


# ---------------------------------------------------------------------------------------------
def test_svk_stress_is_energy_derivative_and_hooke():
    """P = d psi / dF (JAX autodiff of the energy, independent of the hand-written P); small strain
    gives Hooke's law sigma = lambda tr(eps) I + 2 mu eps; Lamé constants and wave speeds closed form."""
    lam, mu = elastic.lame(E, NU)
    assert lam == pytest.approx(E * NU / ((1 + NU) * (1 - 2 * NU)))
    assert mu == pytest.approx(E / 2.6)
    rng = np.random.default_rng(0)
    F = jnp.asarray(np.eye(3) + 0.1 * rng.normal(size=(5, 3, 3)))
    P, _ = elastic.svk_stress(F, lam, mu)
    dpsi = jax.vmap(jax.grad(lambda f: elastic.svk_stress(f[None], lam, mu)[1][0]))(F)
    np.testing.assert_allclose(P, dpsi, rtol=1e-12, atol=1e-3)
    eps = 1e-6 * rng.normal(size=(3, 3))
    eps = 0.5 * (eps + eps.T)
    P, _ = elastic.svk_stress(jnp.asarray(np.eye(3) + eps)[None], lam, mu)
    hooke = lam * np.trace(eps) * np.eye(3) + 2 * mu * eps
    np.testing.assert_allclose(P[0], hooke, rtol=0, atol=1e-5 * np.abs(hooke).max())
    cl, cb = elastic.wave_speeds(E, NU, RHO)
    assert float(cl) == pytest.approx(math.sqrt((lam + 2 * mu) / RHO)) and float(cb) == pytest.approx(C_BAR)


def test_bar_wave_speed_plane_strain_pulse():
    """A Gaussian axial velocity pulse (sigma = 2 widths) in the middle of a free plane-strain strip
    200 x 4 spacings (square lattice, h = 1.2 s) splits into two pulses; the energy centroid of the
    right half moves at the long-wave speed of a plane-strain strip with free faces,
    sqrt(E/((1-nu^2) rho)) = 5338 m/s, within 3 %."""
    s = 1e-3
    sim = _scene("bar", 2, "sc", s, 200e-3, 4e-3, **{"excitation.shape": "pulse",
                                                      "excitation.width": 8e-3, "run.cfl": 0.5})
    m = sim.model
    right = m.X[:, 0] > 0
    mass = RHO * m.volume
    dt = float(sim.params["run.dt"])
    n = int(70e-3 / C_PLANE / dt)

    def centroid(st):
        e = jnp.where(right, mass * jnp.sum(st.v**2, axis=1), 0.0)
        return {"xc": jnp.sum(e * m.X[:, 0]) / jnp.sum(e)}
    _, ser = _run(sim, n, centroid)
    t, xc = ser["t"], ser["xc"]
    sel = (xc > 25e-3) & (xc < 70e-3)          # separated from the left-going pulse, not at the end
    assert sel.sum() > 50
    c = np.polyfit(t[sel], xc[sel], 1)[0]
    print(f"pulse speed {c:.1f} m/s, plane-strain long-wave speed {C_PLANE:.1f} m/s: {c / C_PLANE - 1:+.4f}")
    assert abs(c / C_PLANE - 1) < 0.03, c


@pytest.mark.parametrize("dim,lattice,precision", [(3, "sc", "float64"), (2, "hcp", "float64"),
                                                   (2, "hcp", "float32")])
def test_bar_first_mode_frequency_and_energy_drift(dim, lattice, precision):
    """Free-free bar 40 spacings long started in its first longitudinal mode: the period from the
    zero crossings of the modal velocity is 2 L / c within 3 % (c = sqrt(E/rho) for the slender 3D
    bar of 4 x 4 particles, sqrt(E/((1-nu^2) rho)) for the plane-strain strip), and in float64 the
    total energy drifts by less than 1 % over 10 periods. float32 gets the frequency right too, but
    not the energy: at this strain (2e-5) the Green strain computed from float32 absolute positions
    is dominated by round-off (the measured energy wanders by ~40 %), so the energy is checked in
    float64 only."""
    s = 1e-3
    sim = _scene("bar", dim, lattice, s, 40e-3, 4e-3, **{"excitation.shape": "mode", "run.cfl": 0.5,
                                                         "numerics.precision": precision})
    m = sim.model
    L = sim.info["length"]
    c = C_BAR if dim == 3 else C_PLANE
    T_ref = 2 * L / c
    shape = jnp.cos(math.pi * (m.X[:, 0] - sim.info["x0"]) / L)
    n = int(10 * T_ref / float(sim.params["run.dt"]))
    _, ser = _run(sim, n, lambda st: {"q": jnp.sum(m.volume * shape * st.v[:, 0])})
    tz = _crossings(ser["t"], ser["q"])
    assert len(tz) >= 18
    T = 2 * np.mean(np.diff(tz))
    assert abs(T / T_ref - 1) < 0.03, (T, T_ref)
    print(f"bar {dim}D {lattice} {precision}: period / (2L/c) - 1 = {T / T_ref - 1:+.4f}")
    if precision == "float32":
        return
    e = total_energy(ser)
    print(f"  energy drift over 10 periods: {(e.max() - e.min()) / e[0]:.2e}")
    assert (e.max() - e.min()) / e[0] < 0.01
    # the energy really oscillates between kinetic and strain energy
    assert ser["internal"].sum(-1).max() > 0.9 * e[0]


def test_cantilever_first_bending_frequency():
    """Plane-strain cantilever, free span L = 60 mm, thickness 13 particles (6.5 mm, square lattice,
    spacing 0.5 mm, h = 1.2 s, clamp 4.8 s), started in the first Euler–Bernoulli mode: the half
    period from the first zero crossing of the modal displacement matches
    omega_1 = 1.8751^2 (H/L^2) sqrt(E'/(12 rho)), E' = E/(1-nu^2), within 5 %. L and H are measured on
    the particles (clamp plane to tip face, rows x pitch). Measured at this resolution: +4.2 % (the
    SPH beam is slightly soft; 5 particles through the thickness give +18 %, 15 give +3.3 %)."""
    s = 0.5e-3
    sim = _scene("plate", 2, "sc", s, 60e-3, 6.5e-3, **{"excitation.shape": "mode", "run.cfl": 0.9})
    m = sim.model
    L, H = sim.info["length"], sim.info["thickness"]
    assert round(H / s) == 13
    w_ref = 1.875104068711961**2 * H / L**2 * math.sqrt(E / (1 - NU**2) / (12 * RHO))
    T_ref = 2 * math.pi / w_ref
    shape = sim.init(sim.params).v[:, 1]
    n = int(0.6 * T_ref / float(sim.params["run.dt"]))
    _, ser = _run(sim, n, lambda st: {"q": jnp.sum(shape * (st.x[:, 1] - m.X[:, 1]))})
    tz = _crossings(ser["t"], ser["q"])
    tz = tz[tz > 0.1 * T_ref]
    assert len(tz) >= 1
    T = 2 * tz[0]
    print(f"cantilever: period / Euler-Bernoulli - 1 = {T / T_ref - 1:+.4f}")
    assert abs(T / T_ref - 1) < 0.05, (T, T_ref)
