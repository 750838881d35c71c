"""Gradients of a run's outcome with respect to any Params leaf.

`outcomes(sim, params)` runs the whole rollout as a pure function and returns a dict of scalar
outcomes (jnp), the differentiable counterparts of the summary fields: `rebound_velocity`,
energies, and whatever the active terms add (contact: stuck fractions, the soft stuck fraction,
adhesion energy; plasticity: maximum plastic strain and temperature) through their `outcomes`
functions.

Two modes:
- forward (`jax.jvp`): one tangent pass alongside the primal; memory does not grow with the
  step count; the right choice for one or two parameters;
- reverse (`jax.vjp`) with checkpointing: the rollout is a scan over ceil(sqrt(n)) segments whose
  bodies are `jax.checkpoint`-ed inner scans, so the backward pass stores one state per segment
  and recomputes each segment once: memory O(sqrt(n) |state|) instead of O(n |state|), at the
  price of one extra forward pass.

`check(sim, of, wrt)` compares AD with a central finite difference (what `jsph grad` prints).
"""
from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import terms
from .diagnostics import impactor_velocity, make_observe
from .step import make_step


def _guarded(step, n_end):
    def body(params, s):
        return jax.lax.cond(s.step < n_end, lambda s: step(params, s), lambda s: s, s)
    return body


def rollout_sqrt(step, params, state, n_steps: int, observe, n_end=None):
    """Rollout with sqrt(n) checkpointing; returns (final state, observations at the segment
    ends, the last one being the final state's)."""
    seg = max(1, int(math.ceil(math.sqrt(n_steps))))
    n_seg = int(math.ceil(n_steps / seg))
    g = _guarded(step, n_steps if n_end is None else n_end)

    @jax.checkpoint
    def segment(s):
        s, _ = jax.lax.scan(lambda s, _: (g(params, s), None), s, None, length=seg)
        return s

    def outer(s, _):
        s = segment(s)
        return s, observe(params, s)

    return jax.lax.scan(outer, state, None, length=n_seg)


def rollout_plain(step, params, state, n_steps: int, observe, n_end=None):
    """Plain scan; with a traced `n_end` the steps past it are idle (members of a batch with
    different step counts share one program)."""
    g = step if n_end is None else _guarded(step, n_end)
    return jax.lax.scan(lambda s, _: (lambda s2: (s2, observe(params, s2)))(g(params, s)),
                        state, None, length=n_steps)


def outcomes_from(sim, params, state, series) -> dict:
    out = {"rebound_velocity": impactor_velocity(series["com_velocity"][-1], sim.model.impactor),
           "kinetic_energy": series["kinetic"][-1].sum(),
           "internal_energy": series["internal"][-1].sum(),
           "impactor_kinetic_energy": series["kinetic"][-1, max(sim.model.impactor, 0)]}
    for fn in terms.hooks(sim.model, "outcomes"):       # contact (soft stuck fraction), material
        out.update(fn(sim, params, state, series))
    return out


def outcomes(sim, params, checkpoint: bool = False, n_steps: int | None = None,
             n_end=None) -> dict:
    """All scalar outcomes of a full run from sim.init(params) (pure, differentiable). `n_steps`
    is the scan length (default sim.n_steps); a traced `n_end` <= n_steps stops a member early."""
    step = make_step(sim.model)
    observe = make_observe(sim.model)
    state = sim.init(params)
    n = n_steps or sim.n_steps
    if checkpoint:
        final, series = rollout_sqrt(step, params, state, n, observe, n_end)
    else:
        final, series = rollout_plain(step, params, state, n, observe, n_end)
    return outcomes_from(sim, params, final, series)


def available(sim) -> list[str]:
    """Names of the differentiable outcomes of `sim` (traced once, by shape only, then cached in
    sim.info: tracing the whole rollout is seconds for a contact scene)."""
    cache = sim.info.setdefault("_outcome_names", {})
    key = (sim.n_steps, id(sim.model))
    if key not in cache:
        cache[key] = sorted(jax.eval_shape(lambda p: outcomes(sim, p), sim.params))
    return cache[key]


def scalar_fn(sim, of: str, wrt: str, checkpoint=False):
    if wrt not in sim.params:
        raise ValueError(f"--wrt {wrt!r}: not a differentiable parameter of this scene; allowed: "
                         f"{', '.join(sorted(sim.params))}")
    names = available(sim)
    if of not in names:
        raise ValueError(f"--of {of!r}: not a differentiable outcome of this scene; allowed: "
                         f"{', '.join(names)}")

    def f(x):
        return outcomes(sim, {**sim.params, wrt: x}, checkpoint=checkpoint)[of]
    return f


def value_and_derivative(sim, of: str, wrt: str, mode: str = "forward"):
    """(value, d value / d wrt) by forward (jvp) or reverse (sqrt-checkpointed vjp) mode."""
    x0 = sim.params[wrt]
    if mode == "forward":
        f = scalar_fn(sim, of, wrt)
        val, der = jax.jit(lambda x: jax.jvp(f, (x,), (jnp.ones_like(x),)))(x0)
    elif mode == "reverse":
        if sim.model.has("contact") and not sim.model.option("contact.fixed_iterations"):
            raise ValueError("reverse mode needs contact.fixed_iterations = true (the contact "
                             "solve's early exit is a while_loop, which has no reverse-mode "
                             "derivative); rebuild with --set contact.fixed_iterations=true")
        f = scalar_fn(sim, of, wrt, checkpoint=True)
        val, der = jax.jit(jax.value_and_grad(f))(x0)
    else:
        raise ValueError(f"mode {mode!r}: allowed 'forward' or 'reverse'")
    return float(val), float(der)


def check(sim, of: str, wrt: str, mode: str = "forward", rel_step: float = 1e-4) -> dict:
    """AD derivative against a central finite difference with step rel_step * |x| (or rel_step
    if x = 0). Returns the dict printed by `jsph grad`."""
    t0 = time.perf_counter()
    val, ad = value_and_derivative(sim, of, wrt, mode)
    t_ad = time.perf_counter() - t0
    x0 = float(sim.params[wrt])
    hstep = rel_step * (abs(x0) if x0 != 0 else 1.0)
    f = jax.jit(scalar_fn(sim, of, wrt))
    dtype = sim.params[wrt].dtype
    fp = float(f(jnp.asarray(x0 + hstep, dtype)))
    fm = float(f(jnp.asarray(x0 - hstep, dtype)))
    fd = (fp - fm) / (2 * hstep)
    # Relative error against the larger of the two; when both vanish (an outcome that does not
    # depend on the parameter) it is zero rather than 0/0.
    scale = max(abs(ad), abs(fd))
    tiny = 1e-12 * max(abs(val), 1e-300) / max(abs(x0), 1e-300)
    rel = abs(ad - fd) / scale if scale > tiny else 0.0
    return {"of": of, "wrt": wrt, "at": x0, "value": val, "ad": ad, "fd": fd, "fd_step": hstep,
            "relative_error": rel, "mode": mode, "ad_seconds": t_ad,
            "precision": str(np.dtype(dtype))}
