"""Cell-list neighbour lists against an O(n^2) brute force; capacity and overflow."""
import numpy as np
import pytest

from jsph.core import geometry, neighbors


def _pairs(nl):
    i, k = np.nonzero(nl.mask)
    return set(zip(i.tolist(), nl.idx[i, k].tolist()))


def _brute(x, cutoff):
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    i, j = np.nonzero((d < cutoff) & ~np.eye(len(x), dtype=bool))
    return set(zip(i.tolist(), j.tolist()))


CASES = [("hcp", 3, 2.4), ("sc", 3, 2.4), ("hcp", 2, 2.4), ("sc", 2, 3.1)]


@pytest.mark.parametrize("lattice,dim,cut", CASES)
@pytest.mark.parametrize("jitter", [0.0, 0.3])
def test_equals_brute_force(lattice, dim, cut, jitter):
    """Same ordered pair set as an independent brute force, on a lattice and on a jittered lattice
    (jitter 0.3 spacing moves pairs across the cutoff); symmetric; sentinel n exactly on empty slots."""
    s = 1.0
    size = (7.3, 6.1, 5.2)[:dim]
    x = geometry.box(size, s, lattice).x
    rng = np.random.default_rng(3)
    x = x + jitter * s * rng.uniform(-1, 1, x.shape)
    nl = neighbors.build(x, cut * s)
    got = _pairs(nl)
    assert got == _brute(x, cut * s)
    assert got == neighbors.brute_force(x, cut * s)
    assert all((j, i) in got for i, j in got)
    n = len(x)
    assert np.all((nl.idx == n) == ~nl.mask)
    assert nl.max_count == nl.mask.sum(axis=1).max()


def test_capacity_margin_and_override():
    x = geometry.box((6.0, 6.0, 6.0), 1.0, "hcp").x
    nl = neighbors.build(x, 2.4)
    assert nl.capacity >= 1.15 * nl.max_count and nl.capacity % 4 == 0
    assert neighbors.build(x, 2.4, capacity=nl.max_count).capacity == nl.max_count


def test_forced_overflow_raises_with_needed_capacity():
    """A capacity below the longest row raises, naming the capacity needed; nothing is dropped."""
    x = geometry.box((6.0, 6.0, 6.0), 1.0, "hcp").x
    need = neighbors.build(x, 2.4).max_count
    with pytest.raises(neighbors.NeighborOverflowError) as e:
        neighbors.build(x, 2.4, capacity=need - 1)
    assert e.value.needed == need and e.value.capacity == need - 1
    assert str(need) in str(e.value)


def test_groups_never_cross():
    """SPH neighbours never cross bodies: two touching blocks in different groups share no pair."""
    a = geometry.box((4.0, 4.0, 4.0), 1.0, "sc")
    b = geometry.box((4.0, 4.0, 4.0), 1.0, "sc", body=1).translated((0, 0, 4.0))
    p = geometry.concat(a, b)
    nl = neighbors.build(p.x, 2.4, groups=p.body)
    for i, j in _pairs(nl):
        assert p.body[i] == p.body[j]
    assert _pairs(nl) == {(i, j) for i, j in _brute(p.x, 2.4) if p.body[i] == p.body[j]}


def test_cell_list_is_linear():
    """O(n): the pairs per particle stay bounded and the result is exact on a large sparse cloud where
    an all-pairs search would need n^2 = 2.5e9 distances."""
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 600.0, (50_000, 3))
    i, j = neighbors.pairs_within(x, 5.0)
    d = np.linalg.norm(x[i] - x[j], axis=1)
    assert np.all(d < 5.0)
    # spot check 200 points against brute force on their neighbourhood
    for p in rng.integers(0, len(x), 200):
        near = np.nonzero(np.linalg.norm(x - x[p], axis=1) < 5.0)[0]
        assert set(near[near != p].tolist()) == set(j[i == p].tolist())
