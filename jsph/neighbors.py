"""Fixed-capacity neighbour lists built on the host with a cell list, O(n).

`build(x, cutoff, capacity=None)` returns a `NeighborList`: an (n, K) int32 index array whose empty
slots hold the sentinel `n` (one past the last particle, so gathers from an array padded with one
row read harmless values) and the matching boolean mask. A pair (i, j) is listed when
0 < |x_i - x_j| < cutoff; the list is symmetric (j in row i <=> i in row j).

Capacity: `None` picks the largest row length times `margin`, rounded up to a multiple of 4.
An explicit capacity smaller than a row needs raises `NeighborOverflowError` naming the capacity
needed: a pair is never dropped silently.

Why on the host: the total-Lagrangian reference neighbours are computed once per reference
configuration; numpy's sort-based cell list is fast and exact there, and keeps the traced step free
of list building.
"""
from __future__ import annotations

import dataclasses
import itertools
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
    """All ordered pairs (i, j), i != j, with |x_i - x_j| < cutoff, via a cell list of cell size
    `cutoff`. Returns (i, j) int arrays sorted by i then j."""
    x = np.asarray(x, dtype=np.float64)
    n, dim = x.shape
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo = x.min(axis=0)
    cell = np.floor((x - lo) / cutoff).astype(np.int64)
    dims = cell.max(axis=0) + 3          # one empty ring each side so offsets never wrap
    cell += 1
    strides = np.cumprod(np.concatenate([[1], dims[:-1]]))
    key = cell @ strides
    order = np.argsort(key, kind="stable")
    skey = key[order]
    out_i, out_j = [], []
    c2 = cutoff * cutoff
    for off in itertools.product((-1, 0, 1), repeat=dim):
        nkey = key + np.asarray(off) @ strides
        start = np.searchsorted(skey, nkey, side="left")
        stop = np.searchsorted(skey, nkey, side="right")
        cnt = stop - start
        tot = int(cnt.sum())
        if tot == 0:
            continue
        ii = np.repeat(np.arange(n), cnt)
        # position within each particle's run of candidates
        run_start = np.repeat(np.cumsum(cnt) - cnt, cnt)
        jj = order[np.repeat(start, cnt) + (np.arange(tot) - run_start)]
        d = x[jj] - x[ii]
        ok = (np.einsum("ij,ij->i", d, d) < c2) & (ii != jj)
        out_i.append(ii[ok])
        out_j.append(jj[ok])
    i = np.concatenate(out_i)
    j = np.concatenate(out_j)
    o = np.lexsort((j, i))
    return i[o], j[o]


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
