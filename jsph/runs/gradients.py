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

A scene that updates its reference configuration (Johnson–Cook, numerics.rereference) makes
the updates inside the rollout, traced and differentiated (`jsph.physics.traced_reference`), so
the derivative is that of the scene's model; `outcomes_batch` is the batched rollout of a
calibration, which runs an update only at the steps where some member needs one.
"""
from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..core.batching import member_cond
from ..core.errors import ERR_DISTORTION, ERR_NEIGHBOR_OVERFLOW, ERR_REFERENCE
from ..physics import terms, traced_reference
from ..diagnostics import impactor_velocity, make_observe
from ..step import make_step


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


# Failures of a traced reference update: the rollout went on from a stale reference, so its
# outcomes are marked NaN (`_failed_update`) and the callers stop with `FAILED_UPDATE`.
_UPDATE_BITS = int(ERR_NEIGHBOR_OVERFLOW | ERR_REFERENCE)
FAILED_UPDATE = ("a reference update inside the differentiated rollout failed (a neighbour row or "
                 "cell over capacity, or a degenerate neighbourhood), so its outcomes are NaN: "
                 "raise discretization.neighbor_capacity, or run without numerics.rereference")


def _failed_update(state, out: dict) -> dict:
    bad = (state.error & _UPDATE_BITS) != 0
    return {k: jnp.where(bad, jnp.nan, v) for k, v in out.items()}


def outcomes_from(sim, params, state, series) -> dict:
    out = {"rebound_velocity": impactor_velocity(series["com_velocity"][-1], sim.model.impactor),
           "kinetic_energy": series["kinetic"][-1].sum(),
           "internal_energy": series["internal"][-1].sum(),
           "impactor_kinetic_energy": series["kinetic"][-1, max(sim.model.impactor, 0)]}
    for fn in terms.hooks(sim.model, "outcomes"):       # contact (soft stuck fraction), material
        out.update(fn(sim, params, state, series))
    return out


def rereferences(sim) -> bool:
    """True when the scene updates its reference configuration (numerics.rereference, a
    Johnson–Cook body): its differentiated rollout then makes the same updates, traced
    (`jsph.physics.traced_reference`)."""
    return getattr(sim, "rereference", None) is not None


def outcomes(sim, params, checkpoint: bool = False, n_steps: int | None = None,
             n_end=None) -> dict:
    """All scalar outcomes of a full run from sim.init(params) (pure, differentiable). `n_steps`
    is the scan length (default sim.n_steps); a traced `n_end` <= n_steps stops a member early.

    A scene that updates its reference configuration makes the updates inside the scan, at the
    steps where the host driver makes them, with their derivative (`traced_reference`): the
    rollout is the scene's model, not one without updates."""
    state = sim.init(params)
    n = n_steps or sim.n_steps
    if rereferences(sim):
        step = traced_reference.make_step(sim.model, make_step)
        state = state.replace(terms={**state.terms,
                                     "reference": traced_reference.carried(sim.model)})

        def observe(p, s):
            return make_observe(traced_reference.model_of(sim.model, s.terms["reference"]))(p, s)
    else:
        step, observe = make_step(sim.model), make_observe(sim.model)
    if checkpoint:
        final, series = rollout_sqrt(step, params, state, n, observe, n_end)
    else:
        final, series = rollout_plain(step, params, state, n, observe, n_end)
    if rereferences(sim):      # the outcomes read the final reference, as the driver's summary
        sim = dataclasses.replace(
            sim, model=traced_reference.model_of(sim.model, final.terms["reference"]))
        final = final.replace(terms={k: v for k, v in final.terms.items() if k != "reference"})
        return _failed_update(final, outcomes_from(sim, params, final, series))
    return outcomes_from(sim, params, final, series)


def outcomes_batch(sim, P, n_steps: int | None = None, n_end=None) -> dict:
    """`outcomes` of a batch of members (Params `P` with a leading member axis, step counts
    `n_end` (B,) or None), as `jax.vmap(outcomes)` gives them. On a scene that updates its
    reference configuration the members step together and a step's updates run only for the
    members that need one (`core.batching.member_cond`): under a `vmap` of `outcomes` the
    per-member cond would become a select and rebuild every member's reference at every step.
    Forward-mode differentiable (calibrate's jacfwd), not reverse."""
    n = n_steps or sim.n_steps
    if not rereferences(sim):
        if n_end is None:
            return jax.vmap(lambda p: outcomes(sim, p, n_steps=n))(P)
        return jax.vmap(lambda p, ne: outcomes(sim, p, n_steps=n, n_end=ne))(P, n_end)
    base = sim.model
    sizes = traced_reference.plan(base)
    model = lambda s: traced_reference.model_of(base, s.terms["reference"])

    def init(p):
        s = sim.init(p)
        return s.replace(terms={**s.terms, "reference": traced_reference.carried(base)})

    def member_step(p, s, ne):
        return jax.lax.cond(s.step < ne, lambda s: make_step(model(s))(p, s), lambda s: s, s)

    def member_update(s, due):
        # member_cond: under the members' vmap only the members that are due update (a lax.cond
        # there would be a select, updating every member whenever one is due). It has a forward
        # derivative (calibrate's jacfwd), no transpose: this batch is not reverse-differentiated.
        return member_cond(due, lambda s: traced_reference.update(model(s), s, sizes),
                           lambda s: s, s)

    ne = jnp.full(jax.tree_util.tree_leaves(P)[0].shape[:1], n, jnp.int32) if n_end is None \
        else n_end

    def body(S, _):
        S = jax.vmap(member_step)(P, S, ne)
        due = (S.error & int(ERR_DISTORTION)) != 0
        S = jax.vmap(member_update)(S, due)
        return S, jax.vmap(lambda p, s: make_observe(model(s))(p, s))(P, S)

    final, series = jax.lax.scan(body, jax.vmap(init)(P), None, length=n)

    def finish(p, s, ser):
        m = dataclasses.replace(sim, model=model(s))
        s = s.replace(terms={k: v for k, v in s.terms.items() if k != "reference"})
        return _failed_update(s, outcomes_from(m, p, s, ser))
    return jax.vmap(finish, in_axes=(0, 0, 1))(P, final, series)


def available(sim) -> list[str]:
    """Names of the differentiable outcomes of `sim` (traced once, by shape only, then cached in
    sim.info: tracing the whole rollout is seconds for a contact scene)."""
    cache = sim.info.setdefault("_outcome_names", {})
    key = (sim.n_steps, id(sim.model))
    if key not in cache:
        cache[key] = sorted(jax.eval_shape(lambda p: outcomes(sim, p), sim.params))
    return cache[key]


def _check_names(sim, of: str, wrts) -> None:
    for wrt in wrts:
        if wrt not in sim.params:
            raise ValueError(f"--wrt {wrt!r}: not a differentiable parameter of this scene; "
                             f"allowed: {', '.join(sorted(sim.params))}")
    if len(set(wrts)) != len(wrts):
        raise ValueError(f"--wrt {', '.join(wrts)}: each parameter may be named once")
    names = available(sim)
    if of not in names:
        raise ValueError(f"--of {of!r}: not a differentiable outcome of this scene; allowed: "
                         f"{', '.join(names)}")


def scalar_fn(sim, of: str, wrt: str, checkpoint=False):
    """x -> the outcome `of` of a full run with the parameter `wrt` set to x."""
    _check_names(sim, of, [wrt])

    def f(x):
        return outcomes(sim, {**sim.params, wrt: x}, checkpoint=checkpoint)[of]
    return f


def dict_fn(sim, of: str, wrts, checkpoint=False):
    """{key: x} -> the outcome `of` of a full run with the parameters `wrts` set to those x."""
    _check_names(sim, of, list(wrts))

    def f(xs):
        return outcomes(sim, {**sim.params, **xs}, checkpoint=checkpoint)[of]
    return f


def derivative_fn(sim, of: str, wrts, mode: str = "forward"):
    """A function {key: x} -> (value, {key: d value / d key}) of the parameters `wrts` (not yet
    jitted). Forward mode pushes all the directions through one run: the primal is computed
    once and the tangents carry a leading direction axis (`jax.vmap` of `jax.jvp`, the primal
    being unbatched), so m parameters cost one pass with m tangents, not m runs. Reverse mode
    is one sqrt-checkpointed `jax.value_and_grad` for all of them; the contact solve's early exit
    does not stand in its way, since the solve is differentiated through its optimality
    conditions (`contact.solve._jacobi_tangent`), not through its sweeps."""
    wrts = list(wrts)
    if mode == "forward":
        f = dict_fn(sim, of, wrts)

        def fwd(xs):
            if len(wrts) == 1:
                k = wrts[0]
                val, der = jax.jvp(f, (xs,), ({k: jnp.ones_like(xs[k])},))
                return val, {k: der}
            basis = {k: jnp.stack([jnp.full_like(xs[k], float(i == r)) for r in range(len(wrts))])
                     for i, k in enumerate(wrts)}
            val, der = jax.vmap(lambda t: jax.jvp(f, (xs,), (t,)), out_axes=(None, 0))(basis)
            return val, {k: der[i] for i, k in enumerate(wrts)}
        return fwd
    if mode == "reverse":
        f = dict_fn(sim, of, wrts, checkpoint=True)
        return jax.value_and_grad(f)
    raise ValueError(f"mode {mode!r}: allowed 'forward' or 'reverse'")


def value_and_derivative(sim, of: str, wrt: str, mode: str = "forward"):
    """(value, d value / d wrt) by forward (jvp) or reverse (sqrt-checkpointed vjp) mode."""
    _check_names(sim, of, [wrt])
    fn = derivative_fn(sim, of, [wrt], mode)
    val, der = jax.jit(fn)({wrt: sim.params[wrt]})
    return float(val), float(der[wrt])


def _compiled(fn, *args):
    """(compiled fn, compile seconds) of jax.jit(fn) for these arguments."""
    t = time.perf_counter()
    comp = jax.jit(fn).lower(*args).compile()
    return comp, time.perf_counter() - t


def _timed(comp, *args):
    t = time.perf_counter()
    out = jax.block_until_ready(comp(*args))
    return out, time.perf_counter() - t


def check(sim, of: str, wrt, mode: str = "forward", rel_step: float = 1e-4) -> dict:
    """AD derivatives against central finite differences with step rel_step * |x| (or rel_step
    if x = 0), with the timings of each part. `wrt` is a key or a list of keys; with one key the
    fields are numbers, with several `at`, `ad`, `fd`, `fd_step` and `relative_error` are
    objects keyed by parameter. Returns the dict printed by `jsph grad`:

    - forward_seconds: one run of the compiled forward program (the outcome alone);
    - compile_seconds: compiling the derivative program; ad_seconds: running it once;
    - fd_seconds: the 2 m runs of the finite differences (with the compiled forward program)."""
    wrts = [wrt] if isinstance(wrt, str) else list(wrt)
    if not wrts:
        raise ValueError("--wrt: name at least one differentiable parameter")
    _check_names(sim, of, wrts)
    xs = {k: sim.params[k] for k in wrts}
    fwd_comp, fwd_compile = _compiled(dict_fn(sim, of, wrts), xs)
    _timed(fwd_comp, xs)                 # the first call of a program also allocates its buffers
    _, t_fwd = _timed(fwd_comp, xs)
    ad_comp, t_compile = _compiled(derivative_fn(sim, of, wrts, mode), xs)
    (val, ad), t_ad = _timed(ad_comp, xs)
    val = float(val)
    if not np.isfinite(val) and rereferences(sim):
        raise ValueError(FAILED_UPDATE)
    out = {k: {} for k in ("at", "ad", "fd", "fd_step", "relative_error")}
    t_fd = 0.0
    for k in wrts:
        x0 = float(xs[k])
        hstep = rel_step * (abs(x0) if x0 != 0 else 1.0)
        dtype = xs[k].dtype
        fp, t1 = _timed(fwd_comp, {**xs, k: jnp.asarray(x0 + hstep, dtype)})
        fm, t2 = _timed(fwd_comp, {**xs, k: jnp.asarray(x0 - hstep, dtype)})
        t_fd += t1 + t2
        fd = (float(fp) - float(fm)) / (2 * hstep)
        a = float(ad[k])
        # Relative error against the larger of the two; when both vanish (an outcome that does
        # not depend on the parameter) it is zero rather than 0/0.
        scale = max(abs(a), abs(fd))
        tiny = 1e-12 * max(abs(val), 1e-300) / max(abs(x0), 1e-300)
        rel = abs(a - fd) / scale if scale > tiny else 0.0
        for name, v in (("at", x0), ("ad", a), ("fd", fd), ("fd_step", hstep),
                        ("relative_error", rel)):
            out[name][k] = v
    if isinstance(wrt, str):
        out = {name: v[wrt] for name, v in out.items()}
    return {"of": of, "wrt": wrt if isinstance(wrt, str) else wrts, **out, "value": val,
            "mode": mode, "directions": len(wrts), "forward_seconds": t_fwd,
            "forward_compile_seconds": fwd_compile, "compile_seconds": t_compile,
            "ad_seconds": t_ad, "fd_seconds": t_fd,
            "ad_over_forward": t_ad / t_fwd if t_fwd > 0 else None,
            "precision": str(np.dtype(xs[wrts[0]].dtype))}
