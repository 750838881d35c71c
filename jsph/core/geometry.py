"""Particle sets: lattices, bodies and their flags, built on the host with numpy.

A *lattice* fills space with points of a given nearest-neighbour spacing `s`:
- ``"sc"``: simple cubic (3D) or square (2D), one point per s^dim;
- ``"hcp"``: hexagonal close packing (3D, ABAB layers stacked along z, layer pitch s*sqrt(2/3)),
  or the triangular lattice in 2D (rows stacked along y, pitch s*sqrt(3)/2).

A *body* keeps the lattice points inside a shape. A point belongs to a shape when its centre lies
inside the shape shrunk by `inset * s` (default 0.5: each particle's own volume stays inside the
body), which is what makes the paper's particle counts come out (see `tests/test_geometry.py`).
Per-particle volume is the lattice cell volume, so the body's mass is exact for the lattice.

Every body is described by a `ParticleSet`: positions (n, dim) in metres, volume (n,) in m^3 (m^2
per unit thickness in 2D plane strain), body id, a surface flag and named boundary sets
(`"base"`, `"sides"`, `"top"`) as boolean masks. Sets are concatenated with `concat`.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .neighbors import count_within

LATTICES = ("sc", "hcp")


@dataclasses.dataclass
class ParticleSet:
    x: np.ndarray                 # (n, dim) positions [m]
    volume: np.ndarray            # (n,) [m^dim]
    body: np.ndarray              # (n,) int32 body id
    surface: np.ndarray           # (n,) bool, on the outer surface of its body
    sets: dict                    # name -> (n,) bool
    spacing: float                # nearest-neighbour spacing [m]

    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    @property
    def dim(self) -> int:
        return int(self.x.shape[1])

    def translated(self, offset) -> "ParticleSet":
        return dataclasses.replace(self, x=self.x + np.asarray(offset, dtype=self.x.dtype))


def cell_volume(lattice: str, spacing: float, dim: int) -> float:
    """Volume (area in 2D) per lattice point."""
    if lattice == "sc":
        return spacing**dim
    if lattice == "hcp":
        return spacing**3 / math.sqrt(2.0) if dim == 3 else spacing**2 * math.sqrt(3.0) / 2.0
    raise ValueError(f"discretization.lattice must be one of {LATTICES}, got {lattice!r}")


def lattice_points(lattice: str, spacing: float, lo, hi, fit: float | None = None) -> np.ndarray:
    """All points of the lattice inside the box [lo, hi] (dim = len(lo)); the lattice is laid out so
    that the box is covered symmetrically about its centre.

    With `fit` (a margin in metres), each axis is placed so that the most points fit in
    [lo + fit, hi - fit]: a point at the centre when that number is odd, half a step off it when it is
    even. A box of 8 spacings then holds 8 points along that axis, not 7 (bodies cut from the box,
    like `box`, get their full size)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    dim = lo.size
    s = spacing

    def off(d, step):
        """Offset of axis d's points from the centre: step/2 when an even number fits."""
        if fit is None:
            return 0.0
        count = math.floor((hi[d] - lo[d] - 2.0 * fit) / step + 1e-9) + 1
        return 0.5 * step if count % 2 == 0 else 0.0
    if lattice == "sc":
        axes = [_centred_axis(lo[d], hi[d], s, shift=off(d, s)) for d in range(dim)]
        grid = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel() for g in grid], axis=1)
    if lattice != "hcp":
        raise ValueError(f"discretization.lattice must be one of {LATTICES}, got {lattice!r}")
    if dim == 2:
        dy = s * math.sqrt(3.0) / 2.0
        ys, ky = _centred_axis(lo[1], hi[1], dy, shift=off(1, dy), index=True)
        pts = []
        for k, y in zip(ky, ys):
            xs = _centred_axis(lo[0], hi[0], s, shift=off(0, s) + 0.5 * s * (k % 2))
            pts.append(np.stack([xs, np.full_like(xs, y)], axis=1))
        return np.concatenate(pts) if pts else np.zeros((0, 2))
    dz = s * math.sqrt(2.0 / 3.0)
    dy = s * math.sqrt(3.0) / 2.0
    zs, kz = _centred_axis(lo[2], hi[2], dz, shift=off(2, dz), index=True)
    pts = []
    for k, z in zip(kz, zs):
        # A layers at (0, 0), B layers shifted to the centroid of an A triangle.
        bx, by = (0.5 * s, s / (2.0 * math.sqrt(3.0))) if k % 2 else (0.0, 0.0)
        ys, ky = _centred_axis(lo[1], hi[1], dy, shift=off(1, dy) + by, index=True)
        for j, y in zip(ky, ys):
            xs = _centred_axis(lo[0], hi[0], s, shift=off(0, s) + bx + 0.5 * s * (j % 2))
            pts.append(np.stack([xs, np.full_like(xs, y), np.full_like(xs, z)], axis=1))
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def _centred_axis(lo, hi, step, shift=0.0, index=False):
    """Points c + k*step + shift (c the centre of [lo, hi]) covering [lo - step, hi + step]; with
    `index`, also the integer k of each point, whose parity places the staggered rows and layers."""
    c = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) + step
    k = np.arange(-math.ceil(half / step) - 1, math.ceil(half / step) + 2)
    pts = c + k * step + shift
    keep = (pts >= lo - step) & (pts <= hi + step)
    return (pts[keep], k[keep]) if index else pts[keep]


def _finish(x, keep, lattice, spacing, dim, body, sets_fn) -> ParticleSet:
    x = x[keep]
    if x.shape[0] == 0:
        raise ValueError("body has no particles: geometry smaller than discretization.spacing")
    vol = np.full(x.shape[0], cell_volume(lattice, spacing, dim))
    sets = sets_fn(x)
    return ParticleSet(x=x, volume=vol, body=np.full(x.shape[0], body, dtype=np.int32),
                       surface=surface_flags(x, spacing, lattice), sets=sets, spacing=spacing)


def box(size, spacing: float, lattice: str = "sc", body: int = 0, inset: float = 0.5,
        origin=None) -> ParticleSet:
    """Axis-aligned box (rectangle in 2D) of the given size, centred at `origin` (default 0)."""
    size = np.asarray(size, dtype=np.float64)
    dim = size.size
    o = np.zeros(dim) if origin is None else np.asarray(origin, dtype=np.float64)
    lo, hi = o - size / 2, o + size / 2
    m = inset * spacing
    x = lattice_points(lattice, spacing, lo, hi, fit=m)
    keep = np.all((x >= lo + m - 1e-9 * spacing) & (x <= hi - m + 1e-9 * spacing), axis=1)

    def sets(xk):
        tol = 0.5 * spacing
        zmin, zmax = xk[:, -1].min(), xk[:, -1].max()
        side = np.zeros(len(xk), bool)
        for d in range(dim - 1):
            side |= (xk[:, d] <= xk[:, d].min() + tol) | (xk[:, d] >= xk[:, d].max() - tol)
        return {"base": xk[:, -1] <= zmin + tol, "top": xk[:, -1] >= zmax - tol, "sides": side}
    return _finish(x, keep, lattice, spacing, dim, body, sets)


def rectangle(width, height, spacing, lattice="sc", body=0, inset=0.5, origin=None):
    """2D (plane strain) rectangle; base at -height/2 along y."""
    return box((width, height), spacing, lattice, body, inset, origin)


def cylinder(radius, height, spacing, lattice="hcp", body=0, inset=0.5, origin=None):
    """Cylinder with its axis along z, centred at `origin`."""
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    lo = o - np.array([radius, radius, height / 2])
    hi = o + np.array([radius, radius, height / 2])
    x = lattice_points(lattice, spacing, lo, hi)
    m = inset * spacing
    rr = np.hypot(x[:, 0] - o[0], x[:, 1] - o[1])
    keep = (rr <= radius - m + 1e-9 * spacing) & (np.abs(x[:, 2] - o[2]) <= height / 2 - m + 1e-9 * spacing)

    def sets(xk):
        tol = 0.5 * spacing
        r = np.hypot(xk[:, 0] - o[0], xk[:, 1] - o[1])
        return {"base": xk[:, 2] <= xk[:, 2].min() + tol, "top": xk[:, 2] >= xk[:, 2].max() - tol,
                "sides": r >= r.max() - spacing}
    return _finish(x, keep, lattice, spacing, 3, body, sets)


def sphere(radius, spacing, lattice="hcp", body=0, inset=0.5, origin=None, dim=3):
    """Sphere (disc in 2D when dim=2) centred at `origin`."""
    o = np.zeros(dim) if origin is None else np.asarray(origin, dtype=np.float64)
    x = lattice_points(lattice, spacing, o - radius, o + radius)
    m = inset * spacing
    keep = np.linalg.norm(x - o, axis=1) <= radius - m + 1e-9 * spacing

    def sets(xk):
        tol = 0.5 * spacing
        return {"base": xk[:, -1] <= xk[:, -1].min() + tol, "top": xk[:, -1] >= xk[:, -1].max() - tol,
                "sides": np.zeros(len(xk), bool)}
    return _finish(x, keep, lattice, spacing, dim, body, sets)


def disc(radius, spacing, lattice="hcp", body=0, inset=0.5, origin=None):
    """2D (plane strain) disc."""
    return sphere(radius, spacing, lattice, body, inset, origin, dim=2)


def surface_flags(x: np.ndarray, spacing: float, lattice: str) -> np.ndarray:
    """A particle is on the surface when it misses any of its lattice's nearest neighbours (SC: 2*dim,
    HCP: 12 in 3D, 6 in 2D) within 1.01 spacing. Uses the cell-list search, O(n)."""
    dim = x.shape[1]
    full = (2 * dim) if lattice == "sc" else (12 if dim == 3 else 6)
    return count_within(x, 1.01 * spacing) < full


def concat(*parts: ParticleSet) -> ParticleSet:
    """One particle set from several bodies (body ids are kept; boundary sets are OR-ed per name
    and stay attached to the body that defined them)."""
    names = sorted({k for p in parts for k in p.sets})
    sets = {k: np.concatenate([p.sets.get(k, np.zeros(p.n, bool)) for p in parts]) for k in names}
    return ParticleSet(
        x=np.concatenate([p.x for p in parts]), volume=np.concatenate([p.volume for p in parts]),
        body=np.concatenate([p.body for p in parts]), surface=np.concatenate([p.surface for p in parts]),
        sets=sets, spacing=min(p.spacing for p in parts))


def symmetric_sites(top, lattice: str, spacing: float):
    """Lateral points over which a body can land on the lattice surface `top` without a preferred
    sideways direction: (points (k, d-1) [m], hollow (k,) bool).

    top: (n, d-1) lateral positions of the surface layer's particles (the last axis is the
    normal). The points are the rotation axes of the lattice normal to that surface that also lie
    on one of its vertical mirror planes through the lattice rows (x = multiples of s/2):
    - "hcp", 3D: the surface sites themselves ("atop") and the centroids of their triangles
      (the two 3-fold hollows, t + (0, +-s/sqrt(3)) for the rows along x): axes of C3v symmetry of
      the whole ABAB stack (the A, B and C columns);
    - "sc", 3D: the sites and the centres of their squares, t + (+-s/2, +-s/2) (C4v);
    - 2D, either lattice: the sites and the midpoints t +- s/2 between neighbours (a mirror line).
    A body that is itself symmetric under the same rotation and mirror about its centre of mass
    (a sphere or cylinder cut about a lattice site, `lattice_points`) and lands with that centre
    over one of these points feels no net lateral force and no torque by symmetry, up to the
    target's finite outline."""
    top = np.asarray(top, dtype=np.float64)
    s = spacing
    if top.shape[1] == 2:
        if lattice == "hcp":
            shifts = [(0.0, s / math.sqrt(3.0)), (0.0, -s / math.sqrt(3.0))]
        elif lattice == "sc":
            shifts = [(0.5 * s * a, 0.5 * s * b) for a in (-1, 1) for b in (-1, 1)]
        else:
            raise ValueError(f"discretization.lattice must be one of {LATTICES}, got {lattice!r}")
    else:
        shifts = [(-0.5 * s,), (0.5 * s,)]
    hollows = np.concatenate([top + np.asarray(d) for d in shifts])
    pts = np.concatenate([top, hollows])
    return pts, np.concatenate([np.zeros(len(top), bool), np.ones(len(hollows), bool)])


def body_extent(p: ParticleSet, body: int, axis: int = -1):
    """(min, max) of the particle centres of one body along an axis."""
    c = p.x[p.body == body, axis]
    return float(c.min()), float(c.max())
