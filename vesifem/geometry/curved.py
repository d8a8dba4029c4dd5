"""Points on a curved (6-node) triangulated surface: closest-point projection and stars.

A mesh of 6-node triangles is a piecewise quadratic surface x(r, s) = Σ_k N_k(r, s) X_k
(:func:`vesifem.geometry.reference.lagrange_basis`). Moving its nodes along the surface
(mesh smoothing, edge flips) means placing the new nodes *on that surface*: a node moved only
at the accuracy of the vertex mesh spoils the quadratic geometry (measured: 0.3 % in area
after ten umbrella passes on 642 nodes, where P2 itself is at 1e-5). :func:`closest_points`
does that placement: the closest point of each query on a few candidate curved triangles, by
Gauss–Newton iterations in the reference coordinates clamped to the triangle. Resampling
the surface at new points changes it by its own interpolation error, O(h³) in position, and
not at all where the nodes do not move (the closest point of a node is the node).
"""

from __future__ import annotations

import numpy as np

from vesifem.geometry.reference import lagrange_basis

#: Gauss-Newton iterations of :func:`closest_points`: the initial guess (the projection onto
#: the flat corner triangle) is O(h²κ) away; Gauss-Newton converges quadratically for a point
#: on the surface and linearly, at a rate of the order of its distance times the curvature,
#: for one off it (a surface point comes back to 1e-12: tests/test_curved.py).
NEWTON_ITERATIONS = 6


def vertex_stars(corners: np.ndarray, n_points: int) -> np.ndarray:
    """(n_points, S) int: the triangles around each vertex, padded by repeating the first
    one (S the largest valence; rows of edge nodes, which are no corner, are -1).

    Args:
        corners: (T, 3) triangle corners.
        n_points: the mesh's node count (edge nodes included).
    """
    c = np.asarray(corners, dtype=np.int64)
    vert = c.ravel()
    tri = np.repeat(np.arange(c.shape[0]), 3)
    order = np.argsort(vert, kind="stable")
    vert, tri = vert[order], tri[order]
    count = np.bincount(vert, minlength=n_points)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    width = int(count.max()) if count.size else 0
    stars = -np.ones((n_points, width), dtype=np.int64)
    rank = np.arange(vert.size) - start[vert]
    stars[vert, rank] = tri
    has = count > 0
    first = np.where(has, stars[:, 0], -1)
    pad = (stars < 0) & has[:, None]
    stars[pad] = np.broadcast_to(first[:, None], stars.shape)[pad]
    return stars


def _clamp(r: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference coordinates moved into the triangle r, s ≥ 0, r + s ≤ 1."""
    r, s = np.maximum(r, 0.0), np.maximum(s, 0.0)
    over = r + s > 1.0
    tot = np.where(over, r + s, 1.0)
    return r / tot, s / tot


def closest_points(points: np.ndarray, triangles: np.ndarray, queries: np.ndarray,
                   candidates: np.ndarray) -> np.ndarray:
    """The closest point of each query on its candidate curved triangles.

    Args:
        points: (N, 3) node coordinates of the surface.
        triangles: (T, 6) 6-node triangles in gmsh order.
        queries: (Q, 3) points near the surface.
        candidates: (Q, C) int indices into ``triangles`` to search, e.g. the triangles
            around a vertex (:func:`vertex_stars`); repeats are harmless.

    Returns:
        (Q, 3) points on the surface: for each query the nearest of the closest points of its
        candidates (each found by clamped Gauss–Newton iterations from the projection onto
        the flat corner triangle).
    """
    P = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    q = np.asarray(queries, dtype=np.float64)
    cand = np.asarray(candidates, dtype=np.int64)
    if tri.ndim != 2 or tri.shape[1] != 6:
        raise ValueError(f"closest points need 6-node triangles, got shape {tri.shape}")
    if cand.ndim != 2 or cand.shape[0] != q.shape[0] or (cand < 0).any():
        raise ValueError("candidates must be (Q, C) valid triangle indices, one row per query")
    Q, C = cand.shape
    X = P[tri[cand.ravel()]]                      # (K, 6, 3), K = Q C
    y = np.repeat(q, C, axis=0)                   # (K, 3)
    e1, e2 = X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]
    d = y - X[:, 0]
    g11, g12, g22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    b1, b2 = (e1 * d).sum(1), (e2 * d).sum(1)
    det = g11 * g22 - g12 * g12
    r, s = _clamp((g22 * b1 - g12 * b2) / det, (g11 * b2 - g12 * b1) / det)
    for _ in range(NEWTON_ITERATIONS):
        N, dN = lagrange_basis(2, np.stack([r, s], axis=1))   # (K, 6), (K, 2, 6)
        x = np.einsum("kn,knd->kd", N, X)
        xr = np.einsum("kn,knd->kd", dN[:, 0], X)
        xs = np.einsum("kn,knd->kd", dN[:, 1], X)
        d = y - x
        g11, g12, g22 = (xr * xr).sum(1), (xr * xs).sum(1), (xs * xs).sum(1)
        b1, b2 = (xr * d).sum(1), (xs * d).sum(1)
        det = g11 * g22 - g12 * g12
        r, s = _clamp(r + (g22 * b1 - g12 * b2) / det, s + (g11 * b2 - g12 * b1) / det)
    N, _ = lagrange_basis(2, np.stack([r, s], axis=1))
    x = np.einsum("kn,knd->kd", N, X).reshape(Q, C, 3)
    best = np.argmin(((x - q[:, None, :]) ** 2).sum(axis=2), axis=1)
    return x[np.arange(Q), best]


def edge_candidates(stars: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """(K, 2S) the triangles around either end of the edges (i[k], j[k]) (each (K,) int):
    where a point between the two vertices lies on the surface."""
    return np.concatenate([stars[np.asarray(i)], stars[np.asarray(j)]], axis=1)


def ring_candidates(corners: np.ndarray, stars: np.ndarray, i: np.ndarray,
                    j: np.ndarray) -> np.ndarray:
    """(K, C) the triangles within two rings of either end of the edges (i[k], j[k]): where
    the midpoint of a new edge lies on the surface when a cascade of flips made it (its
    ends then need not share an old triangle).

    Args:
        corners: (T, 3) triangle corners; stars: their :func:`vertex_stars`.
        i, j: (K,) int the edges' ends.
    """
    c = np.asarray(corners, dtype=np.int64)
    near = c[edge_candidates(stars, i, j)].reshape(len(i), -1)   # (K, 6S) vertices
    return stars[near].reshape(len(i), -1)
