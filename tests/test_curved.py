"""Closest points on 6-node (curved) surfaces (vesifem.geometry.curved)."""

import numpy as np
import pytest

from vesifem.analysis.bending import ellipsoid_meshes
from vesifem.geometry.curved import closest_points, ring_candidates, vertex_stars
from vesifem.geometry.reference import lagrange_basis


def _surface_points(P, tri, rng):
    """One random point of each curved triangle, its triangle's index and the curved
    surface's unit normal there."""
    rs = rng.random((len(tri), 2))
    out = rs.sum(axis=1) > 1
    rs[out] = 1.0 - rs[out]
    N, dN = lagrange_basis(2, rs)
    x = np.einsum("kn,knd->kd", N, P[tri])
    nh = np.cross(np.einsum("kn,knd->kd", dN[:, 0], P[tri]),
                  np.einsum("kn,knd->kd", dN[:, 1], P[tri]))
    return x, np.arange(len(tri)), nh / np.linalg.norm(nh, axis=1)[:, None]


def test_vertex_stars_are_the_triangles_around_each_vertex():
    m = ellipsoid_meshes([1.2, 1.0, 0.8], 2, 2)
    tri = np.asarray(m.triangles)
    stars = vertex_stars(tri[:, :3], m.n_points)
    for v in range(m.n_points):
        around = set(np.flatnonzero((tri[:, :3] == v).any(axis=1)))
        if around:
            assert set(stars[v]) == around
        else:  # an edge node
            assert (stars[v] == -1).all()


def test_a_point_of_the_surface_is_its_own_closest_point():
    """Points of the curved triangles, searched among the triangles around one of their
    corners (the point's own among them) and among the two rings of an edge, come back to
    rounding; a point moved by d = 0.01 along the ellipsoid's normal n comes back to within
    the tangential part of that move, d sin∠(n, n_h) (n_h the curved surface's normal; to
    first order in d; 5 % for the curvature's d κ)."""
    rng = np.random.default_rng(0)
    m = ellipsoid_meshes([1.2, 1.0, 0.8], 2, 2)
    P, tri = np.asarray(m.points), np.asarray(m.triangles)
    x, t, nh = _surface_points(P, tri, rng)
    stars = vertex_stars(tri[:, :3], m.n_points)
    assert np.abs(closest_points(P, tri, x, stars[tri[t, 0]]) - x).max() < 1e-12
    rings = ring_candidates(tri[:, :3], stars, tri[t, 0], tri[t, 1])
    assert np.abs(closest_points(P, tri, x, rings) - x).max() < 1e-12
    n = x / np.array([1.2, 1.0, 0.8]) ** 2
    n /= np.linalg.norm(n, axis=1)[:, None]
    back = closest_points(P, tri, x + 0.01 * n, stars[tri[t, 0]])
    sine = np.linalg.norm(np.cross(n, nh), axis=1)
    assert np.all(np.linalg.norm(back - x, axis=1) <= 1.05 * 0.01 * sine + 1e-12)


def test_closest_points_refuse_flat_triangles_and_bad_candidates():
    m = ellipsoid_meshes([1.0, 1.0, 1.0], 1, 2)
    P, tri = np.asarray(m.points), np.asarray(m.triangles)
    with pytest.raises(ValueError, match="6-node"):
        closest_points(P, tri[:, :3], P[:2], np.zeros((2, 1), dtype=int))
    with pytest.raises(ValueError, match="candidates"):
        closest_points(P, tri, P[:2], -np.ones((2, 1), dtype=int))
