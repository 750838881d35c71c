"""Lattices and bodies: particle counts against the paper, lattice geometry against closed forms."""
import importlib
import math

import numpy as np
import pytest

import jsph
from jsph.core import geometry, neighbors

build_mod = importlib.import_module("jsph.scenes.impact")

# Profizi et al. 2016, §3.3 and §4: HCP, SPH radius 1.25 um (spacing 2.5 um).
PAPER = {"cylinder": (618, 2526), "sphere": (737, 15776)}


@pytest.mark.parametrize("scene", ["cylinder", "sphere"])
def test_paper_particle_counts(scene):
    """With the insets of the built-in scenes the counts come within 5 % of the paper's: cylinder
    591 + 2499 (paper 618 + 2526: -4.4 %, -1.1 %), sphere 727 + 16280 (737 + 15776: -1.4 %, +3.2 %).
    Why 5 %: a count moves in whole lattice layers (one 0.1-spacing step of the inset changes the
    cylinder impactor from 591 to 815), and the paper gives neither its inset nor its lattice origin,
    so the exact numbers are not reproducible; 5 % is less than one surface layer of each body."""
    flat = jsph.load_scene(scene)
    s = flat["discretization.spacing"]
    imp = build_mod._body(flat["geometry.impactor"], flat, "impactor", s, 1.0, "hcp", 0, 3)
    tgt = build_mod._body(flat["geometry.target"], flat, "target", s, 1.0, "hcp", 1, 3)
    for got, paper, shape in [(imp.n, PAPER[scene][0], "impactor"), (tgt.n, PAPER[scene][1], "target")]:
        assert abs(got - paper) <= 0.05 * paper, (shape, got, paper)
    # the bodies' volumes are those of the shapes within the same layer quantisation
    if scene == "sphere":
        R = flat["geometry.impactor_radius"]
        assert imp.volume.sum() == pytest.approx(4 / 3 * math.pi * R**3, rel=0.1)


def test_hcp_lattice_geometry():
    """HCP: nearest neighbours at exactly the spacing, 12 of them inside, 6 in 2D; point density
    sqrt(2)/s^3 (3D) and 2/(sqrt(3) s^2) (2D), matching cell_volume."""
    s = 2.5e-6
    for dim, full, vol in [(3, 12, s**3 / math.sqrt(2)), (2, 6, s * s * math.sqrt(3) / 2)]:
        x = geometry.lattice_points("hcp", s, -np.full(dim, 10 * s), np.full(dim, 10 * s))
        i, j = neighbors.pairs_within(x, 1.2 * s)
        dmin = np.linalg.norm(x[i] - x[j], axis=1)
        np.testing.assert_allclose(dmin, s, rtol=1e-12)
        cnt = np.bincount(i, minlength=len(x))
        centre = np.all(np.abs(x) < 6 * s, axis=1)
        assert np.all(cnt[centre] == full)
        assert geometry.cell_volume("hcp", s, dim) == pytest.approx(vol, rel=1e-14)
        inner = np.all(np.abs(x) < 8 * s, axis=1).sum()
        assert inner * vol == pytest.approx((16 * s) ** dim, rel=0.06)


@pytest.mark.parametrize("dim", [2, 3])
def test_sc_box_exact_count_and_sets(dim):
    """SC box of 8 x 6 (x 5) spacings with inset 1/2: exactly 8*6(*5) particles, each of volume
    s^dim; base/top are the lowest/highest layers, sides the lateral faces, the surface flag marks
    exactly the outer shell."""
    s = 1e-3
    cells = (8, 6, 5)[:dim]
    p = geometry.box(tuple(c * s for c in cells), s, "sc")
    assert p.n == int(np.prod(cells))
    assert p.volume.sum() == pytest.approx(np.prod(cells) * s**dim, rel=1e-12)
    z = p.x[:, -1]
    assert p.sets["base"].sum() == np.prod(cells[:-1]) and np.all(z[p.sets["base"]] == z.min())
    assert p.sets["top"].sum() == np.prod(cells[:-1]) and np.all(z[p.sets["top"]] == z.max())
    lo, hi = p.x.min(axis=0), p.x.max(axis=0)
    shell = np.any((p.x <= lo + 1e-9) | (p.x >= hi - 1e-9), axis=1)
    np.testing.assert_array_equal(p.surface, shell)
    side = np.any((p.x[:, :-1] <= lo[:-1] + 1e-9) | (p.x[:, :-1] >= hi[:-1] - 1e-9), axis=1)
    np.testing.assert_array_equal(p.sets["sides"], side)


def test_shapes_inside_and_disc():
    """Every particle of a sphere/cylinder/disc lies inside the shape shrunk by inset*s; a disc is 2D."""
    s, R = 1.0, 6.0
    sp = geometry.sphere(R, s, "hcp", inset=0.5)
    assert np.all(np.linalg.norm(sp.x, axis=1) <= R - 0.5 * s + 1e-9)
    cy = geometry.cylinder(R, 5.0, s, "hcp", inset=0.5)
    assert np.all(np.hypot(cy.x[:, 0], cy.x[:, 1]) <= R - 0.5 * s + 1e-9)
    assert np.all(np.abs(cy.x[:, 2]) <= 2.5 - 0.5 * s + 1e-9)
    d = geometry.disc(R, s, "hcp")
    assert d.dim == 2 and d.volume[0] == pytest.approx(math.sqrt(3) / 2)
    assert d.n * d.volume[0] == pytest.approx(math.pi * (R - 0.5 * s) ** 2, rel=0.1)
    with pytest.raises(ValueError):
        geometry.sphere(0.1, s)


def test_concat_keeps_bodies_and_sets():
    a = geometry.box((4.0, 4.0, 4.0), 1.0, "sc")
    b = geometry.sphere(3.0, 1.0, "hcp", body=1)
    p = geometry.concat(a, b)
    assert p.n == a.n + b.n and set(np.unique(p.body)) == {0, 1}
    np.testing.assert_array_equal(p.sets["base"][: a.n], a.sets["base"])
    np.testing.assert_array_equal(p.sets["sides"][a.n:], b.sets["sides"])
