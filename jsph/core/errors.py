"""Failures carried as data: the error bits of `State.error`, the traced helper that sets them,
and the host exception of a singular reference configuration.

Nothing raises inside the step. A term that detects a failure calls `flag_error(state, bit, bad)`
with a boolean mask; the bit is OR-ed into `state.error` (int32) together with the first failing
step and particle, and the host driver turns the bits into a message (`ERROR_NAMES`,
`jsph.runs.driver.describe_error`). `ErrorBit` is an `enum.IntFlag`, so host code tests names
(`code & ErrorBit.CONTACT_OVERFLOW`, `ErrorBit(code)`), never raw numbers; the module-level
`ERR_*` constants are the same members under their historical names.

This module sits at the bottom of the import graph (it needs only jax.numpy), so every term and
the step can import it.
"""
from __future__ import annotations

import enum

import jax.numpy as jnp


class ErrorBit(enum.IntFlag):
    """The bits of `State.error` (an int32 bit set)."""
    NONFINITE = 1           # a position, velocity or stress is NaN/inf
    DET_F = 2               # det F <= 0 (a particle turned inside out)
    CONTACT_OVERFLOW = 4    # contact candidate list (or active list, cell grid) needed more slots
    LINK_OVERFLOW = 8       # adhesion link table full
    CONTACT_SOLVE = 16      # contact iterations did not converge
    DISTORTION = 32         # reference configuration too distorted (see plasticity)
    ENERGY = 64             # energy balance diverged (host check, numerics.energy_guard)
    REFERENCE = 128         # a reference update found a degenerate neighbourhood
    NEIGHBOR_OVERFLOW = 256  # a traced reference update needed more neighbour (or cell) slots


ERR_NONFINITE = ErrorBit.NONFINITE
ERR_DET_F = ErrorBit.DET_F
ERR_CONTACT_OVERFLOW = ErrorBit.CONTACT_OVERFLOW
ERR_LINK_OVERFLOW = ErrorBit.LINK_OVERFLOW
ERR_CONTACT_SOLVE = ErrorBit.CONTACT_SOLVE
ERR_DISTORTION = ErrorBit.DISTORTION
ERR_ENERGY = ErrorBit.ENERGY
ERR_REFERENCE = ErrorBit.REFERENCE
ERR_NEIGHBOR_OVERFLOW = ErrorBit.NEIGHBOR_OVERFLOW

# Bits that a larger capacity cures (the host can rebuild with the capacity the message names).
CAPACITY_BITS = ErrorBit.CONTACT_OVERFLOW | ErrorBit.LINK_OVERFLOW

ERROR_NAMES = {ERR_NONFINITE: "non-finite value", ERR_DET_F: "det F <= 0 (inverted particle)",
               ERR_CONTACT_OVERFLOW: "contact candidate list overflow",
               ERR_LINK_OVERFLOW: "adhesion link table overflow",
               ERR_CONTACT_SOLVE: "contact solver did not converge",
               ERR_DISTORTION: "excessive distortion of the reference configuration",
               ERR_ENERGY: "energy balance diverged",
               ERR_REFERENCE: "reference update failed: too few neighbours for the kernel-gradient "
                              "correction (the particle has separated from its body)",
               ERR_NEIGHBOR_OVERFLOW: "reference update inside a differentiated rollout needed "
                                      "more neighbour slots than the model has "
                                      "(discretization.neighbor_capacity), or a cell held more "
                                      "particles than its cell list's capacity"}


def flag_error(state, bits, bad_mask):
    """Set `bits` (an ErrorBit) in state.error where `bad_mask` (n,) has any True, recording the
    first step and particle if no error was recorded before. Traced; `state` is a `model.State`."""
    hit = jnp.any(bad_mask)
    first = hit & (state.error == 0)
    idx = jnp.argmax(bad_mask).astype(jnp.int32)
    return state.replace(
        error=jnp.where(hit, state.error | int(bits), state.error),
        err_step=jnp.where(first, state.step, state.err_step),
        err_index=jnp.where(first, idx, state.err_index))


class SingularReference(ValueError):
    """A particle's correction matrix B_i is singular (|det B_i| < 1e-8): it has too few
    neighbours within 2h. `.particle` is its index."""

    def __init__(self, particle: int, neighbours: int):
        self.particle, self.neighbours = int(particle), int(neighbours)
        super().__init__(f"particle {particle} has a singular kernel-gradient correction (too few "
                         f"neighbours: {neighbours}); increase discretization.h_factor")
