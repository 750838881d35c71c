"""Gradients of a run's outcome with respect to any Params leaf.

`outcomes(sim, params)` runs the whole rollout as a pure function and returns a dict of scalar
outcomes (jnp), the differentiable counterparts of the summary fields: `rebound_velocity`,
energies, and whatever the active terms add (contact: stuck fractions, the soft stuck fraction,
adhesion energy; plasticity: maximum plastic strain and temperature) through their `outcomes`
functions.

Two modes:
- forward (`jax.jvp`): one tangent pass alongside the primal; memory does not grow with the
  step count; the right choice for one or two parameters;
- reverse (`jax.vjp`) with nested checkpoints (`rollout_checkpointed`): on two levels the
  rollout is a scan over ceil(sqrt(n)) segments whose bodies are `jax.checkpoint`-ed inner
  scans, so the backward pass stores one state per segment and recomputes each segment once:
  memory O(sqrt(n)) states and step residuals instead of O(n), at the price of one extra
  forward pass; each further level divides the memory again (O(L n^(1/L))) for one more
  forward pass. `checkpoint_levels` picks the fewest levels whose estimated memory fits 4 GiB.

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


def checkpoint_lengths(n_steps: int, levels: int) -> tuple:
    """Scan lengths of a rollout checkpointed on `levels` nested levels, outermost first: each
    close to n_steps^(1/levels), their product covering n_steps (`rollout_checkpointed` runs the
    segments that fit whole, then the rest as one shorter segment). Two levels are
    ceil(n / ceil(sqrt(n))) segments of ceil(sqrt(n)) steps."""
    if levels < 1:
        raise ValueError(f"checkpoint levels {levels}: allowed 1 (no checkpoints) or more")
    lengths, rest = [], max(1, int(n_steps))
    for k in range(levels, 0, -1):
        m = max(1, math.ceil(rest ** (1.0 / k) - 1e-9))
        while m > 1 and (m - 1) ** k >= rest:      # guard the float root
            m -= 1
        lengths.append(m)
        rest = math.ceil(rest / m)
    return tuple(reversed(lengths))


def _nested(step, params, s, n: int, levels: int):
    """The state after exactly n steps, on `levels` nested levels of checkpointed scans: the
    segments of prod(checkpoint_lengths(n, levels)[1:]) steps that fit whole, then the remaining
    steps as one checkpointed segment, each segment nested the same way one level down. No step
    is guarded by a `lax.cond`: a cond inside the scan made the model's constant pair arrays
    residuals of every step (7.7 times the compiled memory of the elastic quick sphere's
    two-level gradient)."""
    if levels == 1 or n <= 1:
        s, _ = jax.lax.scan(lambda s, _: (step(params, s), None), s, None, length=n)
        return s
    inner = math.prod(checkpoint_lengths(n, levels)[1:])
    q, r = divmod(n, inner)
    seg = jax.checkpoint(lambda s: _nested(step, params, s, inner, levels - 1))
    s, _ = jax.lax.scan(lambda s, _: (seg(s), None), s, None, length=q)
    if r:
        s = jax.checkpoint(lambda s: _nested(step, params, s, r, levels - 1))(s)
    return s


def rollout_checkpointed(step, params, state, n_steps: int, observe, n_end=None,
                         levels: int = 2):
    """Rollout with nested checkpoints; returns (final state, observations at the outermost
    segment ends, the last one being the final state's).

    With lengths (l_1, ..., l_L) = `checkpoint_lengths(n, L)` the rollout is a scan of l_1
    `jax.checkpoint`-ed segments, each a scan of l_2 checkpointed segments, and so on down to
    scans of l_L steps (`_nested`: exactly n steps, the last segment of a level shorter where
    n does not factor). The backward pass keeps one state per segment of each level it is in
    and the residuals of one innermost scan, memory (l_1 + ... + l_{L-1}) |state| + l_L
    |residuals of a step|, and recomputes each level once: L - 1 forward passes on top of the
    primal one. Two levels are the sqrt(n) scheme; a third pays where a step's residuals times
    sqrt(n) do not fit (the paper's Johnson-Cook sphere over its whole run,
    docs/benchmarks.md). A traced `n_end` guards every step (members of a batch stopping
    early)."""
    if levels == 1:
        return rollout_plain(step, params, state, n_steps, observe, n_end)
    g = step if n_end is None else _guarded(step, n_end)
    inner = math.prod(checkpoint_lengths(n_steps, levels)[1:])
    q, r = divmod(n_steps, inner)
    segment = jax.checkpoint(lambda s: _nested(g, params, s, inner, levels - 1))

    def outer(s, _):
        s = segment(s)
        return s, observe(params, s)

    final, series = jax.lax.scan(outer, state, None, length=q)
    if r:
        final = jax.checkpoint(lambda s: _nested(g, params, s, r, levels - 1))(final)
        last = observe(params, final)
        series = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), series, last)
    return final, series


# Reverse mode's memory model for `checkpoint_levels`: a step's residuals are the reference data
# it reads (carried in the state of a scene that updates them) and about 0.8 kB a particle in
# float32 besides; the backward pass of an innermost scan needs about six steps' worth more.
# Fitted to the compiled programs of the quick sphere at two and three levels (elastic 0.4 kB,
# Johnson-Cook 0.7 kB a particle besides the reference data; the memory tables of
# benchmarks/gradients.py show the estimate against the compiled figure).
STEP_RESIDUAL_BYTES = 800
# The default budget of the compiled temporary memory of a reverse-mode program (issue 22's goal).
MEMORY_BUDGET = 4 * 2**30


def estimated_memory(sim, n_steps: int, levels: int) -> float:
    """Estimated compiled temporary bytes of a reverse-mode rollout on `levels` levels: one carried
    state (with the reference data of a scene that updates them) per segment of each outer
    level, and the residuals of the innermost scan's steps plus six steps' worth of working
    memory."""
    lengths = checkpoint_lengths(n_steps, levels)
    leaves = jax.tree_util.tree_leaves(jax.eval_shape(sim.init, sim.params))
    state = sum(a.size * a.dtype.itemsize for a in leaves)
    ref = 0
    if rereferences(sim):
        ref = sum(np.asarray(a).nbytes
                  for a in jax.tree_util.tree_leaves(traced_reference.carried(sim.model)))
    scale = np.dtype(sim.model.X.dtype).itemsize / 4
    step = ref + STEP_RESIDUAL_BYTES * scale * sim.model.n
    if levels == 1:
        return float((n_steps + 6) * step)
    return float(sum(lengths[:-1]) * (state + ref) + (lengths[-1] + 6) * step)


def checkpoint_levels(sim, n_steps: int, budget: float = MEMORY_BUDGET) -> int:
    """The fewest checkpoint levels (2, 3 or 4; each costs one more forward pass) whose
    `estimated_memory` fits `budget` bytes, else 4."""
    for levels in (2, 3):
        if estimated_memory(sim, n_steps, levels) <= budget:
            return levels
    return 4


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


def outcomes(sim, params, checkpoint: bool | int = False, n_steps: int | None = None,
             n_end=None) -> dict:
    """All scalar outcomes of a full run from sim.init(params) (pure, differentiable). `n_steps`
    is the scan length (default sim.n_steps); a traced `n_end` <= n_steps stops a member early.
    `checkpoint` (for reverse mode): False, a plain scan; an int L, `rollout_checkpointed` on L
    levels; True, on the levels `checkpoint_levels` picks for the scene and the step count.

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
        levels = checkpoint_levels(sim, n) if checkpoint is True else int(checkpoint)
        final, series = rollout_checkpointed(step, params, state, n, observe, n_end, levels)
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


def derivative_fn(sim, of: str, wrts, mode: str = "forward", levels: int | None = None):
    """A function {key: x} -> (value, {key: d value / d key}) of the parameters `wrts` (not yet
    jitted). Forward mode pushes all the directions through one run: the primal is computed
    once and the tangents carry a leading direction axis (`jax.vmap` of `jax.jvp`, the primal
    being unbatched), so m parameters cost one pass with m tangents, not m runs. Reverse mode
    is one checkpointed `jax.value_and_grad` for all of them (on `levels` nested levels, by
    default those `checkpoint_levels` picks); the contact solve's early exit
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
        f = dict_fn(sim, of, wrts, checkpoint=True if levels is None else int(levels))
        return jax.value_and_grad(f)
    raise ValueError(f"mode {mode!r}: allowed 'forward' or 'reverse'")


def value_and_derivative(sim, of: str, wrt: str, mode: str = "forward"):
    """(value, d value / d wrt) by forward (jvp) or reverse (checkpointed vjp) mode."""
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


def check(sim, of: str, wrt, mode: str = "forward", rel_step: float = 1e-4,
          levels: int | None = None) -> dict:
    """AD derivatives against central finite differences with step rel_step * |x| (or rel_step
    if x = 0), with the timings of each part. `wrt` is a key or a list of keys; with one key the
    fields are numbers, with several `at`, `ad`, `fd`, `fd_step` and `relative_error` are
    objects keyed by parameter. Returns the dict printed by `jsph grad`:

    - forward_seconds: one run of the compiled forward program (the outcome alone);
    - compile_seconds: compiling the derivative program; ad_seconds: running it once;
    - fd_seconds: the 2 m runs of the finite differences (with the compiled forward program);
    - temp_bytes: the derivative program's compiled temporary memory (XLA's memory analysis);
      in reverse mode also checkpoint_levels (`levels`, default `checkpoint_levels`),
      checkpoint_lengths and estimated_temp_bytes (`estimated_memory`)."""
    wrts = [wrt] if isinstance(wrt, str) else list(wrt)
    if not wrts:
        raise ValueError("--wrt: name at least one differentiable parameter")
    _check_names(sim, of, wrts)
    xs = {k: sim.params[k] for k in wrts}
    fwd_comp, fwd_compile = _compiled(dict_fn(sim, of, wrts), xs)
    _timed(fwd_comp, xs)                 # the first call of a program also allocates its buffers
    _, t_fwd = _timed(fwd_comp, xs)
    n = sim.n_steps
    if mode == "reverse":
        levels = int(levels) if levels is not None else checkpoint_levels(sim, n)
    ad_comp, t_compile = _compiled(derivative_fn(sim, of, wrts, mode, levels=levels), xs)
    mem = ad_comp.memory_analysis()
    extra = {"temp_bytes": getattr(mem, "temp_size_in_bytes", None) if mem is not None else None}
    if mode == "reverse":
        extra.update(checkpoint_levels=levels, checkpoint_lengths=list(checkpoint_lengths(n, levels)),
                     estimated_temp_bytes=estimated_memory(sim, n, levels))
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
            "ad_over_forward": t_ad / t_fwd if t_fwd > 0 else None, **extra,
            "precision": str(np.dtype(xs[wrts[0]].dtype))}
