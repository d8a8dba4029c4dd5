"""Loop subdivision (Loop 1987): subdivision matrices, subdivided meshes and limit positions.

Rules (valence n of the old vertex v, neighbours r_j):

* old vertex:  v' = (1 - n β_n) v + β_n Σ r_j,   β_n = (1/n) (5/8 - (3/8 + cos(2π/n)/4)²);
* edge (a, b) with opposite vertices c, d:  e' = 3/8 (a + b) + 1/8 (c + d);
* limit position: v∞ = (1 - n χ_n) v + χ_n Σ r_j,   χ_n = 1 / (n + 3 / (8 β_n))
  (χ_6 = 1/12: a regular vertex's limit is v/2 + Σ r_j / 12).

Node numbering of a subdivided mesh follows :func:`vesifem.geometry.split_triangles`: old
vertices keep their indices, the node of edge e gets ``n_points + e``.

The functions here also work on *open* local meshes (patches around one element): rows whose
stencil is incomplete (vertices on the patch boundary, boundary edges) are filled with NaN, so any
use of an invalid row poisons the result instead of silently giving a wrong surface.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from vesifem.geometry.mesh import SurfaceMesh
from vesifem.geometry.shapes import edge_table, split_triangles


def loop_beta(n: int | np.ndarray) -> np.ndarray:
    """Loop's vertex weight β_n."""
    n = np.asarray(n, dtype=np.float64)
    return (5.0 / 8.0 - (3.0 / 8.0 + 0.25 * np.cos(2.0 * np.pi / n)) ** 2) / n


def limit_chi(n: int | np.ndarray) -> np.ndarray:
    """Weight χ_n of each neighbour in the limit position of a valence-n vertex."""
    n = np.asarray(n, dtype=np.float64)
    return 1.0 / (n + 3.0 / (8.0 * loop_beta(n)))


def _adjacency(corners: np.ndarray, n_points: int):
    """Edges, per-edge opposite vertices (-1 if the edge is on the boundary), vertex
    neighbour lists and a flag for vertices whose fan is closed."""
    c = np.asarray(corners, dtype=np.int64)
    edges, te = edge_table(c)
    E = edges.shape[0]
    opp = -np.ones((E, 2), dtype=np.int64)
    cnt = np.zeros(E, dtype=np.int64)
    for t in range(c.shape[0]):
        for k in range(3):
            e = te[t, k]
            o = c[t, (k + 2) % 3]
            if cnt[e] < 2:
                opp[e, cnt[e]] = o
            cnt[e] += 1
    interior_edge = cnt == 2
    nbrs: list[list[int]] = [[] for _ in range(n_points)]
    for a, b in edges.tolist():
        nbrs[a].append(b)
        nbrs[b].append(a)
    # a vertex has a closed fan iff all its edges are interior
    closed = np.ones(n_points, dtype=bool)
    bad = edges[~interior_edge].ravel()
    closed[bad] = False
    used = np.zeros(n_points, dtype=bool)
    used[c.ravel()] = True
    closed &= used
    return edges, opp, interior_edge, nbrs, closed


def subdivision_matrix(corners: np.ndarray, n_points: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """Sparse Loop subdivision matrix S ((n_points + E) x n_points) and the child triangles.

    Row i < n_points is the new position of old vertex i, row n_points + e that of edge e.
    Rows with an incomplete stencil (open meshes) are NaN.

    Returns:
        (S, children (4T, 3)).
    """
    c = np.asarray(corners, dtype=np.int64)
    edges, opp, interior_edge, nbrs, closed = _adjacency(c, n_points)
    rows, cols, vals = [], [], []
    for v in range(n_points):
        nb = nbrs[v]
        n = len(nb)
        if not closed[v] or n < 3:
            rows.append(v)
            cols.append(v)
            vals.append(np.nan)
            continue
        b = float(loop_beta(n))
        rows += [v] * (n + 1)
        cols += [v, *nb]
        vals += [1.0 - n * b] + [b] * n
    for e, (a, bb) in enumerate(edges.tolist()):
        r = n_points + e
        if not interior_edge[e]:
            rows.append(r)
            cols.append(a)
            vals.append(np.nan)
            continue
        cc, dd = opp[e]
        rows += [r] * 4
        cols += [a, bb, int(cc), int(dd)]
        vals += [3 / 8, 3 / 8, 1 / 8, 1 / 8]
    S = sp.csr_matrix((vals, (rows, cols)), shape=(n_points + edges.shape[0], n_points))
    children, _ = split_triangles(c, n_points)
    return S, children


def subdivide(mesh: SurfaceMesh, levels: int = 1) -> SurfaceMesh:
    """Loop-subdivide a closed flat mesh ``levels`` times (the control mesh of the same limit
    surface, four times as many triangles per level; every new vertex has valence 6)."""
    if mesh.order != 1:
        raise ValueError("Loop subdivision needs a flat (order-1) control mesh")
    pts, tri = np.asarray(mesh.points), np.asarray(mesh.triangles)
    for _ in range(levels):
        S, tri = subdivision_matrix(tri, pts.shape[0])
        pts = S @ pts
    return SurfaceMesh(pts, tri)


def limit_matrix(mesh: SurfaceMesh) -> sp.csr_matrix:
    """Sparse (N, N) matrix L mapping control points to the limit positions of the vertices."""
    c = np.asarray(mesh.corners)
    n_points = mesh.n_points
    edges, _ = edge_table(c)
    val = np.bincount(edges.ravel(), minlength=n_points)
    chi = limit_chi(np.maximum(val, 3))
    rows = np.concatenate([np.arange(n_points), edges[:, 0], edges[:, 1]])
    cols = np.concatenate([np.arange(n_points), edges[:, 1], edges[:, 0]])
    vals = np.concatenate([1.0 - val * chi, chi[edges[:, 0]], chi[edges[:, 1]]])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n_points, n_points))


def subdivision_sphere(level: int, radius: float = 1.0) -> SurfaceMesh:
    """The icosahedron Loop-subdivided ``level`` times, nodes projected onto the sphere.

    Same topology as :func:`vesifem.geometry.icosphere` (10·4^l + 2 nodes, 12 of valence 5),
    but the node distribution is smooth across the icosahedron's edges (the projected
    midpoint icosphere has kinks there), which is what an interpolating Loop fit needs: fitted
    to an icosphere, the Loop surface wiggles along those 30 edges and its bending force
    diverges with refinement.
    """
    from vesifem.geometry.shapes import icosphere

    m = subdivide(icosphere(0), level) if level > 0 else icosphere(0)
    p = np.asarray(m.points)
    return m.with_points(radius * p / np.linalg.norm(p, axis=1)[:, None])
