"""Pressure of the plastic material as a function of the total volume ratio J = V / V_0 (and, for
Mie–Grüneisen, of the heat deposited), positive in compression, Pa.

The deviatoric stress of `jsph.physics.plasticity` is hypoelastic; the pressure is a state function
of J so that it never drifts, survives every reference-configuration update unchanged (J is carried
as the product of the per-reference volume ratios) and is the same for any strain path.

Options (scene key ``material.eos``):

- ``"linear"`` (default): p = K mu, mu = 1/J - 1 = rho/rho_0 - 1, with the bulk modulus
  K = E / (3 (1 - 2 nu)) of the elastic constants. This is the small-compression limit of the
  Hugoniot form below with rho_0 c_0^2 -> K, so the two options agree for weak shocks.
- ``"mie-gruneisen"``: the Hugoniot-referenced Mie–Grüneisen form of Steinberg (1996), as used by
  LS-DYNA's *EOS_GRUNEISEN (with a = 0 and a linear U_s–u_p relation U_s = c_0 + s u_p):

      mu > 0:  p = rho_0 c_0^2 mu [1 + (1 - Gamma_0/2) mu] / [1 - (s - 1) mu]^2 + Gamma_0 e
      mu <= 0: p = rho_0 c_0^2 mu + Gamma_0 e

  with e the heat per unit reference volume, rho_0 c_p (T - T_0) [J/m^3]. The aluminium values
  (Steinberg 1996, Al 6061-T6: c_0 = 5386 m/s, s = 1.339, Gamma_0 = 1.97) are the defaults of the
  sphere scene (keys ``material.c0``, ``material.s``, ``material.gamma0``).

  D. J. Steinberg, "Equation of state and strength properties of selected materials", Lawrence
  Livermore National Laboratory report UCRL-MA-106439 (1996).

Note on the thermal term: the work of Gamma_0 e is counted in the integrated stress power, so the
energy balance closes, but the temperature is not lowered by that work (the heat is small compared
with the elastic and plastic energies for this problem, and the option is off by default).

All functions are elementwise, jit/vmap/grad-safe (no division by zero for J > 0).
"""
from __future__ import annotations

import jax.numpy as jnp

from ..core.keys import KEYS

# The key's choices (the native material loop's own order is native.NATIVE_EOS).
EOS_CHOICES = KEYS["material.eos"].choices

# Steinberg (1996), Al 6061-T6: the keys' defaults (keys.py), used when a scene does not set them.
STEINBERG_AL = {k: KEYS[k].default for k in ("material.c0", "material.s", "material.gamma0")}


def bulk_modulus(E, nu):
    """K = E / (3 (1 - 2 nu)) [Pa]."""
    return E / (3.0 * (1.0 - 2.0 * nu))


def compression(J):
    """mu = rho / rho_0 - 1 = 1/J - 1 (> 0 in compression)."""
    return 1.0 / J - 1.0


def pressure(kind: str, params, J, heat_density):
    """Pressure p (n,) [Pa], positive in compression.

    kind: static EOS name; J (n,) total volume ratio; heat_density (n,) heat per unit reference
    volume [J/m^3] (only Mie–Grüneisen uses it)."""
    mu = compression(J)
    if kind == "linear":
        return bulk_modulus(params["material.E"], params["material.nu"]) * mu
    if kind == "mie-gruneisen":
        get = lambda k: params.get(k, jnp.asarray(STEINBERG_AL[k], J.dtype))
        c0, s, g0 = get("material.c0"), get("material.s"), get("material.gamma0")
        k0 = params["material.rho"] * c0 * c0
        mu_c = jnp.maximum(mu, 0.0)
        # The Hugoniot denominator vanishes at mu = 1/(s - 1) (about 3 for aluminium, i.e. J = 0.25),
        # far beyond any compression of these impacts; the clip only keeps a runaway state finite
        # until the non-finite/det F checks stop the run.
        den = jnp.maximum(1.0 - (s - 1.0) * mu_c, 0.05)
        p_comp = k0 * mu_c * (1.0 + (1.0 - 0.5 * g0) * mu_c) / (den * den)
        p_tens = k0 * jnp.minimum(mu, 0.0)
        return p_comp + p_tens + g0 * heat_density
    raise ValueError(f"material.eos = {kind!r}: allowed {', '.join(EOS_CHOICES)}")
