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


def coarse_parent(mesh: SurfaceMesh) -> tuple[np.ndarray, sp.csr_matrix] | None:
    """The coarser control mesh whose Loop subdivision is ``mesh``, if there is one.

    A closed mesh subdivided once has N = N_c + E_c nodes and T = 4 T_c triangles, so
    N_c = N - 3T/8; :func:`subdivide` numbers the N_c old vertices first. The parent edge of a
    new node is the pair of its neighbours with index < N_c, and every coarse triangle is read
    off a corner child (a, m_ab, m_ca) -> (a, b, c). The candidate is accepted only if its
    1-to-4 split reproduces the triangles of ``mesh`` exactly.

    Returns:
        (coarse triangles (T_c, 3), P) with P the (N, N_c) Loop subdivision matrix in the node
        order of ``mesh`` (fine values of the coarse basis functions: φ^c_j = Σ_i P_ij φ_i);
        None if ``mesh`` is not a subdivided mesh in that numbering.
    """
    tri = np.asarray(mesh.corners, dtype=np.int64)
    n, t = mesh.n_points, tri.shape[0]
    if t % 8 != 0:
        return None
    nc = n - 3 * t // 8
    if nc < 4:
        return None
    old = tri < nc
    corner = old.sum(axis=1) == 1
    if corner.sum() != 3 * t // 4 or (old.sum(axis=1) > 1).any():
        return None
    parents: dict[int, set[int]] = {}
    edges, _ = edge_table(tri)
    for a, b in edges.tolist():
        if (a < nc) != (b < nc):
            v, e = (a, b) if a < nc else (b, a)
            parents.setdefault(e, set()).add(v)
    if len(parents) != n - nc or any(len(p) != 2 for p in parents.values()):
        return None
    coarse = []
    for row in tri[corner]:
        k = int(np.flatnonzero(row < nc)[0])
        a, m1, m2 = row[k], row[(k + 1) % 3], row[(k + 2) % 3]
        b, c = (parents[int(m1)] - {a}).pop(), (parents[int(m2)] - {a}).pop()
        coarse.append((a, b, c))
    coarse_tri = np.unique(_canonical(np.array(coarse, dtype=np.int64)), axis=0)
    if coarse_tri.shape[0] != t // 4:
        return None
    children, cedges = split_triangles(coarse_tri, nc)
    node_of_edge = {frozenset(p): e for e, p in parents.items()}
    try:
        relabel = np.concatenate([np.arange(nc), [node_of_edge[frozenset(map(int, ab))]
                                                  for ab in cedges]])
    except KeyError:
        return None
    if not np.array_equal(_canonical(relabel[children]), _canonical(tri)):
        return None
    S, _ = subdivision_matrix(coarse_tri, nc)
    P = sp.csr_matrix(S)[np.argsort(relabel)]
    return coarse_tri, P


def _canonical(triangles: np.ndarray) -> np.ndarray:
    """Triangles with each row rotated to start at its smallest index, rows sorted (same
    orientation -> same rows)."""
    t = np.asarray(triangles, dtype=np.int64)
    k = t.argmin(axis=1)
    rows = np.stack([t[np.arange(t.shape[0]), (k + j) % 3] for j in range(3)], axis=1)
    return rows[np.lexsort(rows.T[::-1])]
