"""The native ops, each declared once (`Op`: name, array arguments, pure-JAX count, FFI
attributes, outputs), and the orders the C++ side numbers its choices in: the equations of
state of the material loop (`NATIVE_EOS`) and the pair-loop variants (`SIMD_PATHS`).
tests/test_native.py reads the C++ bindings, signatures and enums and compares them with these."""
from __future__ import annotations

from typing import NamedTuple

SIMD_PATHS = ("portable", "avx2", "avx512")     # jsph::simd::Isa order (native_simd.h)


class Op(NamedTuple):
    """One native op, declared once. `args`: the array arguments in call order, an ":i32" suffix
    for int32 arrays (the rest are the run's float type); the first `n_pure` (all where None)
    are the pure-JAX function's, the others the native loop's own (`wrap`). `attrs`: the FFI
    attributes as (name, C type), in the order of the handler's binding. `rets`: the outputs,
    same suffix rule. `batched`: the handler takes vmap's batch axes (leading axes, size 1 where
    an argument is not batched) and computes the members in one call. The C++ side binds
    `Jsph<Name>F32` / `F64` with exactly these, in this order; tests/test_native.py::test_op_table_matches_the_cpp_bindings reads the bindings and
    the implementation signatures from the source and compares, and `_native_call` checks every
    call against the table, so an order kept in sync by hand fails loudly, not silently."""
    name: str
    args: tuple
    n_pure: int | None
    attrs: tuple
    rets: tuple
    batched: bool = False   # the C++ side takes vmap's batch axes itself (vmap_method
                            # "expand_dims"); the others run once per member ("sequential")

    @property
    def symbol(self) -> str:
        return "Jsph" + "".join(w.capitalize() for w in self.name.split("_"))


_H = (("h", "double"),)
# `stored` (0 or 1): 1 runs the portable loop on the stored pair weights, never the packed one
# that recomputes them (the tangents in the weights have batched ops of their own, below; the
# attribute is the per-direction baseline of benchmarks/tangents.py --weights).
_HS = _H + (("stored", "int64_t"),)
OP_TABLE = {op.name: op for op in (
    Op("grad", ("x", "j:i32", "g", "X", "vol", "L"), 3, _HS, ("F",)),
    Op("grad_viscosity", ("x", "v", "m", "j:i32", "g", "dwdr", "X", "vol", "L"), 6, _HS,
       ("F", "A", "B")),
    # force and hourglass_energy take the batch axes: the members that share the reference (the
    # directions of a forward-mode derivative, a sweep on one reference) share a pass.
    Op("force", ("P", "j:i32", "c", "gsum", "vol", "X", "L"), 5, _HS, ("f",), batched=True),
    Op("hourglass", ("x", "F", "j:i32", "X", "hg", "vol"), 5, _H, ("f",)),
    Op("hourglass_energy", ("x", "F", "j:i32", "X", "hg", "vol"), 5, _H, ("s", "Pi"),
       batched=True),
    # The tangent of hourglass_energy in the reference data (X, hg), portable loop, several
    # directions per call.
    Op("hourglass_energy_ref_jvp", ("x", "F", "j:i32", "X", "hg", "dX", "dhg"), 7, _H,
       ("ds", "dPi"), batched=True),
    # The same tangent on the packed loops, in (X, V): their weights are recomputed from X and V,
    # so the weights' tangents are formed in the loop from (dX, dV) (packed loops only).
    Op("hourglass_energy_geo_jvp", ("x", "F", "j:i32", "X", "vol", "dX", "dvol"), 7, _H,
       ("ds", "dPi"), batched=True),
    # Both tangents at once, in the run's inputs (dx, dF) and in (X, V): one packed pass where a
    # traced reference update gives the geometry a tangent (packed loops only).
    Op("hourglass_energy_tangent", ("x", "F", "j:i32", "X", "vol", "dx", "dF", "dX", "dvol"), 9,
       _H, ("ds", "dPi"), batched=True),
    # The tangents of F, the viscosity sums (and F with them) and the internal force in their
    # pair weights (and volumes), portable loops on the weights' tangents, several per call.
    Op("grad_weights_jvp", ("x", "j:i32", "g"), 3, _H, ("dF",), batched=True),
    Op("viscosity_weights_jvp", ("x", "v", "m", "j:i32", "dwdr"), 5, _H, ("dA", "dB"),
       batched=True),
    Op("grad_viscosity_weights_jvp", ("x", "v", "m", "j:i32", "g", "dwdr"), 6, _H,
       ("dF", "dA", "dB"), batched=True),
    Op("force_weights_jvp", ("P", "j:i32", "c", "gsum", "vol", "dc", "dgsum", "dvol"), 8, (),
       ("df",), batched=True),
    # The same tangents on the packed loops, in the reference geometry (X, V, L) from which they
    # recompute the weights: the weights' tangents formed in the loop from (dX, dV, dL), the
    # stored ones not read (packed loops only).
    Op("grad_geo_jvp", ("x", "j:i32", "X", "vol", "L", "dX", "dvol", "dL"), 8, _H, ("dF",),
       batched=True),
    Op("grad_viscosity_geo_jvp", ("x", "v", "m", "j:i32", "X", "vol", "L", "dX", "dvol", "dL"),
       10, _H, ("dF", "dA", "dB"), batched=True),
    Op("force_geo_jvp", ("P", "j:i32", "X", "vol", "L", "dP", "dX", "dvol", "dL"), 9, _H, ("df",),
       batched=True),
    # F (+ viscosity) in the run's inputs (dx, dv) and in the geometry (X, V, L) at once: one
    # packed pass where a traced reference update gives the geometry a tangent (packed only).
    Op("grad_tangent", ("x", "j:i32", "X", "vol", "L", "dx", "dX", "dvol", "dL"), 9, _H, ("dF",),
       batched=True),
    Op("grad_viscosity_tangent", ("x", "v", "m", "j:i32", "X", "vol", "L", "dx", "dv", "dX",
                                  "dvol", "dL"), 12, _H, ("dF", "dA", "dB"), batched=True),
    Op("viscosity", ("x", "v", "m", "j:i32", "dwdr", "X"), 5, _HS, ("A", "B")),
    # The tangents of viscosity (and of F with it) in directions (dx, dv), several per call.
    Op("viscosity_jvp", ("x", "v", "m", "j:i32", "dwdr", "dx", "dv", "X"), 7, _H, ("dA", "dB"),
       batched=True),
    Op("grad_viscosity_jvp", ("x", "v", "m", "j:i32", "g", "dwdr", "dx", "dv", "X", "vol", "L"),
       8, _H, ("dF", "dA", "dB"), batched=True),
    # The transposes (reverse mode) of the linear sums in the run's inputs and of the viscosity
    # tangents in (dx, dv): cotangents of the outputs in, of the linear arguments out, reading
    # the stored pair weights (native_adjoint.cc).
    Op("grad_vjp", ("Fb", "j:i32", "g"), None, (), ("xb",)),
    Op("force_vjp", ("fb", "j:i32", "c", "gsum", "vol"), None, (), ("Pb",)),
    Op("hourglass_energy_vjp", ("sb", "Pib", "j:i32", "X", "hg"), None, (), ("xb", "Fb")),
    Op("viscosity_vjp", ("x", "v", "m", "j:i32", "dwdr", "Ab", "Bb"), None, _H, ("dxb", "dvb")),
    Op("grad_viscosity_vjp", ("x", "v", "m", "j:i32", "g", "dwdr", "Fb", "Ab", "Bb"), None, _H,
       ("dxb", "dvb")),
    # ... and of the tangents in the stored pair weights of a traced reference update
    Op("grad_weights_vjp", ("x", "j:i32", "Fb"), None, (), ("gb",)),
    Op("viscosity_weights_vjp", ("x", "v", "m", "j:i32", "Ab", "Bb"), None, _H, ("wb",)),
    Op("grad_viscosity_weights_vjp", ("x", "v", "m", "j:i32", "Fb", "Ab", "Bb"), None, _H,
       ("gb", "wb")),
    Op("hourglass_energy_ref_vjp", ("x", "F", "j:i32", "X", "hg", "sb", "Pib"), None, (),
       ("Xb", "hgb")),
    Op("hourglass_energy_geo_vjp", ("x", "F", "j:i32", "X", "vol", "sb", "Pib"), None, _H,
       ("Xb", "volb")),
    Op("force_weights_vjp", ("P", "j:i32", "c", "gsum", "vol", "fb"), None, (),
       ("cb", "gsumb", "volb")),
    Op("jacobi", ("vs", "a:i32", "b:i32", "nrm", "ulo", "uhi", "cap", "ws", "wt", "ok:i32", "ims",
                  "vref", "P0"), None,
       (("tol", "double"), ("iters", "int64_t"), ("accel", "int64_t")),
       ("vs_out", "P", "res", "it:i32")),
    Op("material", ("c", "Fo", "Fn", "sig", "Po", "p", "T_", "J0", "V"), None,
       (("eos_index", "int64_t"), ("softening", "int64_t"), ("iterations", "int64_t")),
       ("sig_out", "P_out", "p_out", "pdot_out", "T_out", "de_out", "dwp_out", "strain_out")),
    # The material update's tangent in (c, Fo, Fn, sig, Po, p, T_, J0, V), several directions per
    # call, at the value loop's root (its pdot): native_material.cc on dual numbers.
    Op("material_jvp", ("c", "Fo", "Fn", "sig", "Po", "p", "T_", "J0", "V", "pdot", "dc", "dFo",
                        "dFn", "dsig", "dPo", "dp", "dT", "dJ0", "dV"), None,
       (("eos_index", "int64_t"), ("softening", "int64_t")),
       ("dsig_out", "dP_out", "dp_out", "dpdot_out", "dT_out", "dde_out", "ddwp_out",
        "dstrain_out"), batched=True),
)}
OPS = tuple(OP_TABLE)
# The equations of state in the order of the material loop's eos_index (native_material.cc:
# 0 linear, 1 Mie–Grüneisen), independent of the order of the key's choices.
NATIVE_EOS = ("linear", "mie-gruneisen")
