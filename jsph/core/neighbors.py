"""Fixed-capacity neighbour lists built on the host with a k-d tree, O(n log n).

`build(x, cutoff, capacity=None)` returns a `NeighborList`: an (n, K) int32 index array whose empty
slots hold the sentinel `n` (one past the last particle, so gathers from an array padded with one
row read harmless values) and the matching boolean mask. A pair (i, j) is listed when
0 < |x_i - x_j| < cutoff; the list is symmetric (j in row i <=> i in row j).

Capacity: `None` picks the largest row length times `margin`, rounded up to a multiple of 4.
An explicit capacity smaller than a row needs raises `NeighborOverflowError` naming the capacity
needed: a pair is never dropped silently.

Why on the host: the total-Lagrangian reference neighbours are computed once per reference
configuration; a k-d tree is fast and exact there, and keeps the traced step free of list
building.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


class NeighborOverflowError(ValueError):
    """A fixed-capacity list was asked to hold more entries than it has slots for."""

    def __init__(self, what: str, needed: int, capacity: int):
        self.needed, self.capacity = needed, capacity
        super().__init__(f"{what}: capacity {capacity} is too small, {needed} slots needed "
                         f"(set a capacity of at least {needed})")


@dataclasses.dataclass
class NeighborList:
    idx: np.ndarray      # (n, K) int32, sentinel n in empty slots
    mask: np.ndarray     # (n, K) bool
    cutoff: float
    max_count: int       # longest row actually used

    @property
    def capacity(self) -> int:
        return int(self.idx.shape[1])


def pairs_within(x: np.ndarray, cutoff: float):
    """All ordered pairs (i, j), i != j, with |x_i - x_j| < cutoff. Returns (i, j) int arrays
    sorted by i then j.

    scipy's k-d tree finds the unordered pairs with
    |x_i - x_j| <= cutoff; the boundary is made strict here. Its query takes about 0.05 s for the
    17,007 particles of the paper's sphere, a numpy cell list 13x longer (this runs at every
    reference-configuration update); same pairs as brute force (tests/test_neighbors.py)."""
    from scipy.spatial import cKDTree
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pij = cKDTree(x).query_pairs(cutoff, output_type="ndarray").astype(np.int64)
    d = x[pij[:, 0]] - x[pij[:, 1]]
    pij = pij[np.einsum("ij,ij->i", d, d) < cutoff * cutoff]
    i = np.concatenate([pij[:, 0], pij[:, 1]])
    j = np.concatenate([pij[:, 1], pij[:, 0]])
    key = np.sort(i * n + j)             # one sort of a combined key: 2x faster than lexsort
    return key // n, key % n


def count_within(x: np.ndarray, cutoff: float) -> np.ndarray:
    """Number of other points within `cutoff` of each point."""
    i, _ = pairs_within(x, cutoff)
    return np.bincount(i, minlength=len(x))


def build(x: np.ndarray, cutoff: float, capacity: int | None = None, margin: float = 1.15,
          groups: np.ndarray | None = None, what: str = "neighbour list") -> NeighborList:
    """Neighbour list of `x` (n, dim) within `cutoff`. If `groups` (n,) is given, only pairs of the
    same group are kept (SPH neighbours never cross bodies)."""
    n = len(x)
    i, j = pairs_within(x, cutoff)
    if groups is not None:
        keep = groups[i] == groups[j]
        i, j = i[keep], j[keep]
    counts = np.bincount(i, minlength=n)
    need = int(counts.max()) if n else 0
    if capacity is None:
        capacity = max(4, int(math.ceil(need * margin / 4.0)) * 4)
    if need > capacity:
        raise NeighborOverflowError(what, need, capacity)
    idx = np.full((n, capacity), n, dtype=np.int32)
    slot = np.arange(len(i)) - np.repeat(np.cumsum(counts) - counts, counts)
    idx[i, slot] = j
    return NeighborList(idx=idx, mask=idx < n, cutoff=float(cutoff), max_count=need)


def brute_force(x: np.ndarray, cutoff: float):
    """O(n^2) reference used by the tests: the set of ordered pairs within cutoff."""
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    i, j = np.nonzero((d < cutoff) & ~np.eye(len(x), dtype=bool))
    return set(zip(i.tolist(), j.tolist()))
