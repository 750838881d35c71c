"""A branch that stays a branch under `jax.vmap`: `member_cond`.

Under `vmap`, `lax.cond` with a batched predicate becomes a select: both branches run for every
member at every call. For a rare, costly branch (the contact candidate rebuild: a cell binning,
an argsort and 27 searchsorted of the surface particles) that turns a sweep member's step into
a step that rebuilds every time, which a single run does once in tens of steps
(benchmarks/sweep.py). `member_cond` is `lax.cond` outside `vmap`; under `vmap` it runs the
branch only when some member needs it, and then only for those members: a `lax.cond` on
any(pred), unbatched, around a `lax.map` over the members whose body is each member's own
`lax.cond` (a real branch again, since the map's body is not batched).

Inside a `jax.shard_map` (sweeps over several devices, `jsph.runs.sharding`) the members are the
device's own, so each device branches on its own members.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.extend.core import ClosedJaxpr, jaxpr_as_fun


def _explicit(f, operand):
    """(g, consts): f with the values it closes over (constants, traced arrays) made an argument,
    g(consts, operand) = f(operand). `custom_vmap` refuses closed-over values that an enclosing
    transformation batches (a select-converted outer `lax.cond` batches all its operands, the
    branch's constants included); as arguments they are batched or not like any other."""
    closed, shape = jax.make_jaxpr(f, return_shape=True)(operand)
    tree = jax.tree_util.tree_structure(shape)

    def g(consts, o):
        out = jaxpr_as_fun(ClosedJaxpr(closed.jaxpr, list(consts)))(*jax.tree_util.tree_leaves(o))
        return jax.tree_util.tree_unflatten(tree, out)
    return g, list(closed.consts)


def member_cond(pred, fn, keep, operand):
    """`lax.cond(pred, fn, keep, operand)`, which under `vmap` evaluates `fn` only for the
    members whose `pred` holds, and not at all when none does.

    `fn` and `keep` map the operand to outputs of one structure. Forward mode works where the
    jvp is taken outside the members' vmap: it then differentiates the cond and the map that
    the batching rule emits (the calibration's jacfwd through the batched reference updates,
    `runs.gradients.outcomes_batch`; tests/test_sweep.py). A jvp inside the members' vmap
    (vmap of jvp of member_cond) goes through `custom_vmap`'s own JVP rule, which mis-batches
    this rule's outputs (measured: wrong shapes), and reverse mode has no transpose: there,
    `stop_gradient` what goes in, as the contact candidate rebuild does."""
    fn_x, fn_c = _explicit(fn, operand)
    keep_x, keep_c = _explicit(keep, operand)

    @jax.custom_batching.custom_vmap
    def branch(pred, consts, operand):
        return jax.lax.cond(pred, lambda a: fn_x(a[0], a[2]), lambda a: keep_x(a[1], a[2]),
                            (consts[0], consts[1], operand))

    @branch.def_vmap
    def _batched(axis_size, in_batched, pred, consts, operand):
        leaves, tree = jax.tree_util.tree_flatten((consts, operand))
        flags = jax.tree_util.tree_leaves(in_batched[1:])
        pred = pred if in_batched[0] else jnp.broadcast_to(pred, (axis_size,))
        mapped = [a for a, b in zip(leaves, flags) if b]

        def member(sliced):
            # One member's arguments: its slices of the batched leaves, the shared ones as they are.
            it = iter(sliced)
            return jax.tree_util.tree_unflatten(tree, [next(it) if b else a
                                                       for a, b in zip(leaves, flags)])

        def one(p, sliced):
            (c_fn, c_keep), o = member(sliced)
            return jax.lax.cond(p, lambda: fn_x(c_fn, o), lambda: keep_x(c_keep, o))

        def keep_all(m):
            def one_keep(sliced):
                (_, c_keep), o = member(sliced)
                return keep_x(c_keep, o)
            return jax.vmap(one_keep, axis_size=axis_size)(m)
        out = jax.lax.cond(jnp.any(pred), lambda m: jax.lax.map(lambda a: one(*a), (pred, m)),
                           keep_all, mapped)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return branch(pred, (fn_c, keep_c), operand)
