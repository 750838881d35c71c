"""The native ops as JAX functions: an XLA FFI call checked against the op table, inside a
`jax.custom_jvp` (`wrap`) or a primitive with linear tangent and transpose rules (`linear`);
`kernel` picks it or the pure-JAX function by the model's option 'kernels'.

Differentiation and batching keep working: each native op is a `jax.custom_jvp` whose tangent
is a sum of native parts (`wrap`), one per group of arguments in which the op is linear. F is
linear in x and in the stored weights g, the internal force in P and (bilinearly) in (c, gsum)
and V, the energy-form hourglass sums in (x, F) and in hg, the viscosity sums in dwdr (and g
where fused with F): each such part is a native loop on the tangents (`linear`: the op itself
on the run's inputs, the weights' own tangent ops on the weights' tangents, which the packed
loops, recomputing the weights, cannot read); in reverse mode each of those parts, and the
viscosity and hourglass tangent kernels below, is transposed by a native loop of its own
(native_adjoint.cc).
The viscosity sums in (x, v) and the hourglass sums in X are not linear: their parts are
native tangent kernels, the derivative written out in C++. The reference data (X, V, L, the
weights) have tangents only in a rollout that updates its reference
(`jsph.physics.traced_reference`); elsewhere those parts are skipped (symbolic zeros).
The Johnson–Cook update's tangent is a native loop on dual numbers (`jvp`:
`plasticity.material_op`), Ganzenmüller's hourglass force takes the JAX derivative of the
pure-JAX function, and the contact solve its implicit derivative
(`contact.solve._jacobi_tangent`). All equal the pure-JAX derivatives to round-off
(tests/test_native_tangents.py, tests/test_native.py). `vmap` runs the batch members one after the other through
the native loop (`vmap_method="sequential"`), tangent directions included, except the ops
that take the batch axes themselves (`Op.batched`): the tangent kernels, and the internal force
and the energy-form hourglass sums, whose members on one reference (tangent directions, a
sweep's members) share a packed pass.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.core import ShapedArray
from jax.custom_derivatives import SymbolicZero
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

from .library import NativeUnavailable, _load
from .ops import OP_TABLE


def _suffix(dtype) -> str:
    dtype = np.dtype(dtype)
    if dtype == np.float32:
        return "f32"
    if dtype == np.float64:
        return "f64"
    raise TypeError(f"native pair loops support float32 and float64, not {dtype}")


def _ffi_attrs(attrs: dict) -> dict:
    return {k: (np.int64(v) if isinstance(v, (int, np.integer)) else np.float64(v))
            for k, v in attrs.items()}


def _native_call(op: str, out_shapes, attrs: dict):
    """arrays -> the FFI call jsph_<op>_<dtype> on them (no derivative rule of its own), checked
    against the op's entry in OP_TABLE: the array count and dtypes, the attribute names."""
    spec = OP_TABLE[op]
    if set(attrs) != {a for a, _ in spec.attrs}:
        raise TypeError(f"native op {op!r}: attributes {sorted(attrs)}, the table declares "
                        f"{[a for a, _ in spec.attrs]}")

    def call(*arrays):
        if len(arrays) != len(spec.args):
            raise TypeError(f"native op {op!r}: {len(arrays)} arrays, the table declares "
                            f"{len(spec.args)} ({', '.join(spec.args)})")
        for name, a in zip(spec.args, arrays):
            if name.endswith(":i32") != (jnp.asarray(a).dtype == jnp.int32):
                raise TypeError(f"native op {op!r}: argument {name.split(':')[0]!r} has dtype "
                                f"{jnp.asarray(a).dtype}")
        fn = jax.ffi.ffi_call(f"jsph_{op}_{_suffix(arrays[0].dtype)}", out_shapes(*arrays),
                              vmap_method="expand_dims" if spec.batched else "sequential")
        return fn(*arrays, **_ffi_attrs(attrs))
    return call


def is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def instantiate(t, p):
    """A tangent as an array: zeros (float0 for integer primals) where it is a symbolic zero."""
    if not is_zero(t):
        return t
    p = jnp.asarray(p)
    if jnp.issubdtype(p.dtype, jnp.inexact):
        return jnp.zeros(p.shape, p.dtype)
    return np.zeros(p.shape, jax.dtypes.float0)


# ---------------------------------------------------------------------------------------------
# Native tangents of the linear pair sums. F = sum_j (x_j - x_i) (x) L_i gw_ij is linear in x
# (and in g), the internal force in P, the energy-form hourglass sums in (x, F) together, each
# for fixed values of its other arguments. For those ops the JVP is the native
# op applied to the tangent, and the transpose (reverse mode) is the adjoint pair sum: a native
# op of its own where the op names one (native_adjoint.cc), else the pure-JAX transpose of the
# pure function (its vjp). A primitive carries that pair of rules (jvp: linear; transpose;
# vmap: one native call per batch member, e.g. per tangent direction, each at the native
# speed), because an FFI call by itself has neither.
# ---------------------------------------------------------------------------------------------
class _LinearSpec:
    """The static description of one linear native op (a primitive parameter: hashed by id)."""
    __slots__ = ("call", "pure", "lin", "n_args", "n_pure", "out_shapes", "treedef", "batched",
                 "transpose")

    def __init__(self, call, pure, lin, n_args, n_pure, out_shapes, batched=False,
                 transpose=None):
        self.call, self.pure, self.lin, self.n_pure = call, pure, tuple(lin), n_pure
        self.n_args, self.out_shapes, self.treedef = n_args, out_shapes, None
        self.batched, self.transpose = batched, transpose

    def merge(self, lin_args, res_args):
        """The full argument list from the linear arguments and the others (in order)."""
        lin_it, res_it = iter(lin_args), iter(res_args)
        return [next(lin_it) if i in self.lin else next(res_it) for i in range(self.n_args)]


_linear_p = Primitive("jsph_native_linear")
_linear_p.multiple_results = True


def _linear_apply(*args, spec):
    k = len(spec.lin)
    out = spec.call(*spec.merge(args[:k], args[k:]))
    return jax.tree_util.tree_leaves(out)


def _linear_abstract(*avals, spec):
    k = len(spec.lin)
    shapes = spec.out_shapes(*spec.merge(avals[:k], avals[k:]))
    return [ShapedArray(s.shape, s.dtype) for s in jax.tree_util.tree_leaves(shapes)]


def _linear_jvp(primals, tangents, *, spec):
    k = len(spec.lin)
    out = _linear_p.bind(*primals, spec=spec)
    lin_t = [ad.instantiate_zeros(t) for t in tangents[:k]]
    return out, _linear_p.bind(*lin_t, *primals[k:], spec=spec)


def _linear_transpose(cts, *args, spec):
    k = len(spec.lin)
    res = args[k:]
    # A linear argument that is not being transposed (a known value: e.g. v's tangent of the
    # viscosity sums when only x is differentiated) only adds a constant to the output; it gets
    # no cotangent.
    undefined = [ad.is_undefined_primal(a) for a in args[:k]]
    assert not any(ad.is_undefined_primal(a) for a in res)
    lin_avals = [a.aval if u else jax.typeof(a) for a, u in zip(args[:k], undefined)]
    out_avals = _linear_abstract(*lin_avals, *[jax.typeof(r) for r in res], spec=spec)
    cts = [jnp.zeros(a.shape, a.dtype) if type(c) is ad.Zero else c
           for c, a in zip(cts, out_avals)]
    if spec.transpose is not None:
        got = spec.transpose(cts, spec.merge([None] * k, res), lin_avals)
        return [g if u else None for g, u in zip(got, undefined)] + [None] * len(res)

    def f(*lin_u):
        it = iter(lin_u)
        lin = [next(it) if u else jnp.zeros(a.shape, a.dtype)
               for a, u in zip(lin_avals, undefined)]
        full = spec.merge(lin, res)
        return tuple(jax.tree_util.tree_leaves(spec.pure(*full[:spec.n_pure])))
    # The transpose of a linear map is its vjp at any point; vjp rather than linear_transpose
    # because the pure loops gather linear and fixed columns in one concatenated row (the
    # hourglass sums' [x, F, X]), which linear_transpose rejects as not structurally linear.
    _, pullback = jax.vjp(f, *[jnp.zeros(a.shape, a.dtype)
                               for a, u in zip(lin_avals, undefined) if u])
    it = iter(pullback(tuple(cts)))
    return [next(it) if u else None for u in undefined] + [None] * len(res)


def _linear_batch(args, dims, *, spec):
    """For an op whose C++ side takes the batch axes (`Op.batched`): the same primitive on the
    batched arrays, with the call and the pure function vmapped (one native call for all
    members, e.g. every tangent direction in one pass). Otherwise one native call per batch
    member (a leading axis moved to 0), each a native-speed pass; sequential, as the primal FFI
    calls are batched (`vmap_method="sequential"`)."""
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    moved = [a if d is None else jnp.moveaxis(a, d, 0) for a, d in zip(args, dims)]
    mapped = [d is not None for d in dims]
    if spec.batched:
        k = len(spec.lin)
        axes = spec.merge([0 if m else None for m in mapped[:k]],
                          [0 if m else None for m in mapped[k:]])
        call = jax.vmap(spec.call, in_axes=axes)
        pure = jax.vmap(spec.pure, in_axes=axes[:spec.n_pure])
        bspec = _LinearSpec(call, pure, spec.lin, spec.n_args, spec.n_pure,
                            lambda *a: jax.eval_shape(call, *a), batched=True,
                            transpose=_batched_transpose(spec.transpose, axes, spec.lin))
        return _linear_p.bind(*moved, spec=bspec), [0] * len(_linear_abstract(
            *[jax.typeof(a) for a in moved], spec=bspec))

    def one(sl):
        it = iter(sl)
        return _linear_p.bind(*[next(it) if m else a for a, m in zip(moved, mapped)], spec=spec)
    batched = [a for a, m in zip(moved, mapped) if m]
    if size <= 8:           # short: unrolled, no loop around the FFI calls
        outs = [one([a[i] for a in batched]) for i in range(size)]
        outs = [jnp.stack(o) for o in zip(*outs)]
    else:
        outs = jax.lax.map(one, batched)
    return outs, [0] * len(outs)


def _batched_transpose(transpose, axes, lin):
    """The native transpose of a linear op batched along the leading axes `axes` (None: not
    batched): each member's transpose (a vmap of the unbatched one), and for a linear argument
    that is the same for every member the sum of the members' cotangents."""
    if transpose is None:
        return None
    lin_axes = [axes[i] for i in lin]

    def t(cts, full, lin_avals):
        res_axes = [None if i in lin else axes[i] for i in range(len(full))]
        one = [ShapedArray(a.shape[1:] if ax is not None else a.shape, a.dtype)
               for a, ax in zip(lin_avals, lin_axes)]
        got = jax.vmap(lambda c, f: transpose(c, f, one), in_axes=(0, res_axes))(cts, full)
        return [g if ax is not None else jnp.sum(g, axis=0) for g, ax in zip(got, lin_axes)]
    return t


def _native_transpose(t_op: str, args, attrs: dict):
    """`linear`'s transpose rule on the native op `jsph_<t_op>`: the cotangents of the linear
    arguments (in order) from the arrays args(cts, full) (full: the op's arguments, None at the
    linear positions), with the attributes of `attrs` that the transpose op declares. Where
    the transpose op returns fewer outputs than there are linear arguments, the rest get zero
    cotangents: the reference geometry's tangents of an op that is a function of its stored
    pair weights (`jsph.physics.sph`, the weights' tangents formed from the geometry's), whose
    cotangent goes to the weights alone."""
    declared = {a for a, _ in OP_TABLE[t_op].attrs}
    t_attrs = {k: v for k, v in attrs.items() if k in declared}
    n_out = len(OP_TABLE[t_op].rets)

    def transpose(cts, full, lin_avals):
        shapes = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in lin_avals[:n_out]]
        call = _native_call(t_op, lambda *_: tuple(shapes), t_attrs)
        return list(call(*args(cts, full))) + [jnp.zeros(a.shape, a.dtype)
                                                for a in lin_avals[n_out:]]
    return transpose


def _chained_transpose(rules, counts):
    """The transpose of an op that is the sum of several linear maps in consecutive groups of
    its linear arguments (a fused tangent kernel), from each map's own transpose: rule k gives
    the cotangents of the next counts[k] linear arguments (the last one also the rest's zeros,
    `_native_transpose`)."""
    def transpose(cts, full, lin_avals):
        got, at = [], 0
        for r, (rule, c) in enumerate(zip(rules, counts)):
            take = lin_avals[at:] if r == len(rules) - 1 else lin_avals[at:at + c]
            got += rule(cts, full, take)
            at += c
        return got
    return transpose


_linear_p.def_impl(_linear_apply)
_linear_p.def_abstract_eval(_linear_abstract)
mlir.register_lowering(_linear_p, mlir.lower_fun(_linear_apply, multiple_results=True))
ad.primitive_jvps[_linear_p] = _linear_jvp
ad.primitive_transposes[_linear_p] = _linear_transpose
batching.primitive_batchers[_linear_p] = _linear_batch


def linear(op: str, pure, out_shapes, lin, n_pure: int | None = None, transpose=None,
           call_args=None, **attrs):
    """The native op `jsph_<op>` as a function that is linear in the arguments at positions
    `lin` (the others fixed data): its value comes from the C++ loop, its JVP is the same loop
    on the tangents, its transpose (reverse mode) the native op `transpose = (t_op, args)`
    where given (native_adjoint.cc: `jsph_<t_op>` on the arrays args(cts, full), full the op's
    arguments with None at the linear positions, returns the cotangents of every linear
    argument), or a sequence of such pairs for the consecutive groups of linear arguments of a
    fused kernel (`_chained_transpose`), else the pure-JAX transpose of `pure` (the first
    `n_pure` arrays). Used as the tangent of `wrap`'s ops that are linear; callable on its own,
    e.g. for the linear part of a fused op. `call_args(arrays)`, where given, picks the native op's arrays from the
    function's: a tangent op in the reference geometry takes the geometry's tangents and not
    the stored weights' (`sph._grad_weights_part`), which stay arguments for the transpose."""
    if call_args is None:
        call = _native_call(op, out_shapes, attrs)
    else:
        def call(*a):           # the output shapes from the function's arrays, not the op's
            shapes = out_shapes(*a)
            return _native_call(op, lambda *_: shapes, attrs)(*call_args(a))
    batched = OP_TABLE[op].batched
    if transpose is None:
        rule = None
    elif isinstance(transpose[0], str):
        rule = _native_transpose(*transpose, attrs)
    else:
        rule = _chained_transpose([_native_transpose(*t, attrs) for t in transpose],
                                  [len(OP_TABLE[t[0]].rets) for t in transpose])

    def f(*arrays):
        spec = _LinearSpec(call, pure, lin, len(arrays), n_pure or len(arrays), out_shapes,
                           batched, rule)
        lin_args = [arrays[i] for i in spec.lin]
        res_args = [a for i, a in enumerate(arrays) if i not in spec.lin]
        flat = _linear_p.bind(*lin_args, *res_args, spec=spec)
        return jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(out_shapes(*arrays)), flat)
    return f


def _substituted(primals, group, dts):
    """primals with the arguments at the positions `group` replaced by dts (in order)."""
    it = iter(dts)
    return [next(it) if i in group else p for i, p in enumerate(primals)]


def wrap(op: str, pure, out_shapes, n_pure: int | None = None, linear_in=None, jvp=None,
         parts=(), transpose=None, **attrs):
    """The native op `jsph_<op>_<dtype>` as a function of arrays: its value comes from the C++
    loop, its derivatives from `jax.jvp(pure)` of the first `n_pure` arrays (all by default).
    Arrays past those are read by the native loop only: the reference geometry (X, V, L) from
    which the packed loops recompute the stored pair weights that `pure` reads; their tangents
    are dropped, as they are the tangents of the stored weights, which `pure` and `parts` read.
    `out_shapes(*arrays)` gives the result ShapeDtypeStructs; `attrs` are static numbers passed to
    the C++ side only (e.g. h; ints as int64, other numbers as float64).

    Native tangents: the derivative is a sum of parts, each a pair (positions, fn(primals,
    tangents at those positions) -> output tangent) or a triple whose third entry, True, hands
    fn the tangents as they come, symbolic zeros included (`is_zero`), for an op that is
    multilinear in the parts' argument groups (the partial derivative in one group is then the
    op with that group's arguments replaced by their tangents). `linear_in` is the group of the
    run's own inputs (x, P, (x, F)), taken by the native op on the tangents (`linear`, with
    the native `transpose` for reverse mode where given); `parts`, the others
    (`jsph.physics.sph`: tangent kernels of their own, several directions per call), add the derivative in (x, v) for the viscosity sums and in the reference data,
    whose tangents are non-zero in a rollout that updates its reference configuration
    (`jsph.physics.traced_reference`). Where
    a non-zero tangent falls outside every part, the tangent is `jax.jvp(pure)`. `jvp(primals,
    tangents, out)`, where given, is tried first: it gets the tangents with symbolic zeros
    (`jax.custom_derivatives.SymbolicZero`) and the native outputs, and returns the output
    tangents, or None for the parts and then the pure rule."""
    reason = _load()            # registers the targets (a model may say 'native' without resolve)
    if reason:
        raise NativeUnavailable(f"the model asks for the native loops, which are unavailable: "
                                f"{reason}")
    call = _native_call(op, out_shapes, attrs)
    all_parts = [tuple(p) if len(p) == 3 else (*p, False) for p in parts]
    if linear_in is not None:
        lin_fn = linear(op, pure, out_shapes, linear_in, n_pure, transpose, **attrs)
        all_parts.insert(0, (tuple(linear_in),
                             lambda primals, dts: lin_fn(*_substituted(primals, linear_in, dts)),
                             False))
    covered = {i for group, _, _ in all_parts for i in group}

    @jax.custom_jvp
    def f(*arrays):
        return call(*arrays)

    def _jvp(primals, tangents):
        k = len(primals) if n_pure is None else n_pure
        if jvp is not None:
            out = call(*primals)
            got = jvp(primals, tangents, out)
            if got is not None:
                return out, got
        live = {i for i in range(k) if not is_zero(tangents[i])}
        if all_parts and live <= covered:
            out = call(*primals)
            terms = [fn(primals, [tangents[i] if raw else instantiate(tangents[i], primals[i])
                                  for i in group])
                     for group, fn, raw in all_parts if live & set(group)]
            if not terms:
                return out, jax.tree_util.tree_map(jnp.zeros_like, out)
            return out, jax.tree_util.tree_map(lambda *t: sum(t[1:], t[0]), *terms)
        return jax.jvp(pure, primals[:k], tuple(instantiate(t, p) for t, p in
                                                zip(tangents[:k], primals[:k])))
    f.defjvp(_jvp, symbolic_zeros=True)
    return f


def kernel(model, op: str, pure, out_shapes, native_attrs: dict | None = None, linear_in=None,
           jvp=None, parts=(), transpose=None, **attrs):
    """The loop `op` as the model's option 'kernels' (resolved at build time by `resolve`) says:
    `wrap(op, ...)` when it is 'native', else the pure-JAX function. `pure` takes the op's first
    `OP_TABLE[op].n_pure` arrays (all where None; the rest are the native side's own, see
    `wrap`) plus `attrs` as keywords; the native side gets `attrs` and `native_attrs` as FFI
    attributes. `linear_in`, `parts`, `jvp` and `transpose` choose native derivatives (see
    `wrap`)."""
    n_pure = OP_TABLE[op].n_pure
    bound = functools.partial(pure, **attrs)
    if model.option("kernels", "jax") == "native":
        return wrap(op, bound, out_shapes, n_pure, linear_in=linear_in, jvp=jvp,
                    parts=parts, transpose=transpose, **attrs, **(native_attrs or {}))
    if n_pure is None:
        return bound
    return lambda *arrays: bound(*arrays[:n_pure])
