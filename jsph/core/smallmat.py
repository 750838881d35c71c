"""Determinant, inverse and solve of stacks of small (1 x 1, 2 x 2, 3 x 3) matrices in closed form.

`jnp.linalg.det`, `inv` and `solve` lower on the CPU to LAPACK custom calls (getrf, getrs, trsm)
that split their batch over XLA's intra-op thread pool and wait for the pieces from inside a
pool thread. Two such calls running at once on a two-thread pool each hold one thread and wait
for the other for ever: a reverse-mode run of the paper's Johnson-Cook sphere (traced reference
updates, `physics.traced_reference`) hung that way on a 2-core machine, every thread in a futex
wait under `lapack_strsm_ffi`. The cofactor formulas below are elementwise XLA ops: no custom
call, fused with their neighbours, differentiated as ordinary arithmetic. A matrix's entries are
read along the last two axes, as jnp.linalg does.
"""
from __future__ import annotations

import jax.numpy as jnp


def det(A):
    """det A over the last two axes (d = 1, 2, 3)."""
    d = A.shape[-1]
    if d == 1:
        return A[..., 0, 0]
    if d == 2:
        return A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    if d == 3:
        return jnp.sum(A[..., 0, :] * _cofactor_row0(A), axis=-1)
    raise ValueError(f"smallmat.det: matrices of size {d}; allowed 1, 2, 3")


def _cofactor_row0(A):
    a = lambda i, j: A[..., i, j]
    return jnp.stack([a(1, 1) * a(2, 2) - a(1, 2) * a(2, 1),
                      a(1, 2) * a(2, 0) - a(1, 0) * a(2, 2),
                      a(1, 0) * a(2, 1) - a(1, 1) * a(2, 0)], axis=-1)


def adjugate(A):
    """adj A (the transposed cofactor matrix: A adj A = det A I) over the last two axes."""
    d = A.shape[-1]
    a = lambda i, j: A[..., i, j]
    if d == 1:
        return jnp.ones_like(A)
    if d == 2:
        return jnp.stack([jnp.stack([a(1, 1), -a(0, 1)], axis=-1),
                          jnp.stack([-a(1, 0), a(0, 0)], axis=-1)], axis=-2)
    if d == 3:
        c = lambda i, j, k, l: a(i, j) * a(k, l) - a(i, l) * a(k, j)
        rows = [[c(1, 1, 2, 2), -c(0, 1, 2, 2), c(0, 1, 1, 2)],
                [-c(1, 0, 2, 2), c(0, 0, 2, 2), -c(0, 0, 1, 2)],
                [c(1, 0, 2, 1), -c(0, 0, 2, 1), c(0, 0, 1, 1)]]
        return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)
    raise ValueError(f"smallmat.adjugate: matrices of size {d}; allowed 1, 2, 3")


def _scale(A):
    # max |A_ij| per matrix (1 for a zero matrix): inverses and solves work on A / s, whose
    # determinant neither underflows nor overflows (a micrometre sphere's inertia tensor is
    # ~1e-22 kg m^2, its determinant ~1e-66, below float32's range)
    s = jnp.max(jnp.abs(A), axis=(-2, -1))
    return jnp.where(s > 0, s, jnp.ones_like(s))


def inv(A):
    """A^-1 = adj(A/s) / (s det(A/s)) over the last two axes, s = max |A_ij| (no pivoting: for
    the well-conditioned correction, deformation and inertia matrices of the callers; a
    singular A gives inf/nan, as they guard against)."""
    s = _scale(A)
    As = A / s[..., None, None]
    return adjugate(As) / (s * det(As))[..., None, None]


def solve(A, b):
    """A^-1 b for one matrix A (d x d) and a vector b (d), scaled as `inv`."""
    s = _scale(A)
    As = A / s
    return (adjugate(As) @ b) / (s * det(As))
