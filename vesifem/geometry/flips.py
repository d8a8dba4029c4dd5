"""Edge flips that restore a surface triangulation's quality without moving a node.

A Lagrangian membrane mesh is sheared by the flow: in tank-treading the nodes circulate around
the vesicle and its triangles are stretched along the streamlines, although the node density
stays uniform (the flow is area-preserving, ∇s·v = 0). Flipping the diagonal of a pair of
triangles whose opposite angles sum to more than π (the Delaunay criterion, applied to the
flat 3D triangles) undoes that shear: no node moves, so the area and the shape at the nodes
are untouched; only the piecewise-linear interpolation between them changes, by O(h² |κ|)
(the volume of the tetrahedron of the four nodes: the run restores area and volume
afterwards, as after every step), and with it the discrete operators, so the run restarts a
multistep history there (:func:`vesifem.dynamics.integrators.restart_history`).

A flip of edge (a, b), triangles (a, b, c) and (b, a, d) counter-clockwise from outside, gives
(a, d, c) and (d, b, c). It is made only if

* α_c + α_d > π (1 + ``tolerance``) (the angles opposite the edge);
* the edge c-d does not exist yet (no duplicate edge, no non-manifold fan);
* a and b keep at least ``min_valence`` neighbours;
* the two triangles are nearly coplanar (dihedral angle below ``max_dihedral_deg``) and the
  new ones face the same side: a flip never folds the surface or cuts a ridge.

Flips are repeated over the edges of the flipped triangles until none applies (the angle sum
of a flipped pair drops below π, which bounds the number of flips on each sweep).
"""

from __future__ import annotations

import numpy as np


def _angle(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
    """The angle at p of the triangle (p, q, r)."""
    u, w = q - p, r - p
    c = float(u @ w) / (float(np.linalg.norm(u) * np.linalg.norm(w)) + 1e-300)
    return float(np.arccos(min(1.0, max(-1.0, c))))


def _normal(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    return np.cross(q - p, r - p)


def delaunay_flips(points: np.ndarray, triangles: np.ndarray, tolerance: float = 1e-3,
                   min_valence: int = 4, max_dihedral_deg: float = 40.0,
                   max_sweeps: int = 20,
                   frozen: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Flip the edges of a closed, consistently oriented triangulation that violate the
    Delaunay criterion (module docstring).

    Args:
        points: (N, 3) node coordinates.
        triangles: (T, 3) int vertex indices, counter-clockwise from outside.
        tolerance: relative excess of the opposite-angle sum over π needed for a flip.
        min_valence: neighbours that each end of a flipped edge keeps at least.
        max_dihedral_deg: largest angle between the two triangles' normals (degrees).
        max_sweeps: passes over the candidate edges at most.
        frozen: (K, 2) int edges (either order) that are not flipped, e.g. those that the
            previous flips made (:func:`new_edges`): on a curved mesh a sequence of flips can
            cycle, each flip a Delaunay improvement of its own pair of triangles.

    Returns:
        (the new (T, 3) triangles, the number of flips made).
    """
    P = np.asarray(points, dtype=np.float64)
    tri = np.array(triangles, dtype=np.int64, copy=True)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"edge flips need flat (T, 3) triangles, got shape {tri.shape}")
    # directed edge (i, j) -> the triangle that has it, counter-clockwise
    owner: dict[tuple[int, int], int] = {}
    for t, (i, j, k) in enumerate(tri):
        owner[(i, j)], owner[(j, k)], owner[(k, i)] = t, t, t
    valence = np.zeros(P.shape[0], dtype=np.int64)
    for (i, j) in owner:
        valence[i] += 1  # each undirected edge appears twice: once per end as the tail
    cos_max = np.cos(np.radians(max_dihedral_deg))
    limit = np.pi * (1.0 + tolerance)
    flips = 0
    keep = set() if frozen is None else {(min(int(i), int(j)), max(int(i), int(j)))
                                         for i, j in np.asarray(frozen).reshape(-1, 2)}
    candidates = {(min(i, j), max(i, j)) for (i, j) in owner} - keep
    for _ in range(max_sweeps):
        changed: set[tuple[int, int]] = set()
        for a, b in sorted(candidates):
            t1, t2 = owner.get((a, b)), owner.get((b, a))
            if t1 is None or t2 is None:
                continue  # flipped away earlier in this sweep
            c = int(next(v for v in tri[t1] if v != a and v != b))
            d = int(next(v for v in tri[t2] if v != a and v != b))
            if c == d or (c, d) in owner or valence[a] <= min_valence \
                    or valence[b] <= min_valence:
                continue
            if _angle(P[c], P[a], P[b]) + _angle(P[d], P[a], P[b]) <= limit:
                continue
            # t1 has the directed edge a -> b: it is (a, b, c); t2 is (b, a, d)
            n1, n2 = _normal(P[a], P[b], P[c]), _normal(P[b], P[a], P[d])
            m1, m2 = _normal(P[a], P[d], P[c]), _normal(P[d], P[b], P[c])
            nn = np.linalg.norm(n1) * np.linalg.norm(n2)
            if float(n1 @ n2) < cos_max * nn:
                continue
            avg = n1 / np.linalg.norm(n1) + n2 / np.linalg.norm(n2)
            if float(m1 @ avg) <= 0 or float(m2 @ avg) <= 0:
                continue
            for e in ((a, b), (b, c), (c, a)):
                del owner[e]
            for e in ((b, a), (a, d), (d, b)):
                del owner[e]
            tri[t1] = (a, d, c)
            tri[t2] = (d, b, c)
            for e in ((a, d), (d, c), (c, a)):
                owner[e] = t1
            for e in ((d, b), (b, c), (c, d)):
                owner[e] = t2
            valence[a] -= 1
            valence[b] -= 1
            valence[c] += 1
            valence[d] += 1
            flips += 1
            for u, v in ((a, d), (d, b), (b, c), (c, a)):
                changed.add((min(u, v), max(u, v)))
        if not changed:
            break
        candidates = changed - keep
    return tri, flips


def new_edges(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """(K, 2) int rows of the edge list ``after`` that ``before`` lacks, e.g. the edges that
    flips made (both (E, 2) sorted vertex pairs, as :attr:`Topology.edges`)."""
    old = set(map(tuple, np.asarray(before).tolist()))
    made = [e for e in map(tuple, np.asarray(after).tolist()) if e not in old]
    return np.array(made, dtype=np.int64).reshape(-1, 2)
