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

On a mesh of 6-node (curved) triangles the flips are decided on the corner triangles, and each
flipped edge's node becomes the new edge's (the node count stays), moved to the point of the
curved surface nearest the new edge's midpoint (:func:`curved_after_flips`): the surface then
changes by its own interpolation error, O(h³), inside the flipped pair only.
"""

from __future__ import annotations

import numpy as np

from vesifem.geometry.curved import closest_points, ring_candidates, vertex_stars
from vesifem.geometry.mesh import EDGE_NODE_VERTICES


def _angle(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
    """The angle at p of the triangle (p, q, r)."""
    u, w = q - p, r - p
    c = float(u @ w) / (float(np.linalg.norm(u) * np.linalg.norm(w)) + 1e-300)
    return float(np.arccos(min(1.0, max(-1.0, c))))


def _normal(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    return np.cross(q - p, r - p)


#: the largest dihedral angle of a flipped pair of flat triangles (degrees: "nearly coplanar")
FLAT_MAX_DIHEDRAL_DEG = 40.0


def delaunay_flips(points: np.ndarray, triangles: np.ndarray, tolerance: float = 1e-3,
                   min_valence: int = 4, max_dihedral_deg: float = FLAT_MAX_DIHEDRAL_DEG,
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


def _edge_keys(corners: np.ndarray) -> np.ndarray:
    """(T, 3, 2) sorted vertex pairs of each triangle's edges, in EDGE_NODE_VERTICES order."""
    c = np.asarray(corners, dtype=np.int64)
    return np.sort(np.stack([np.stack([c[:, a], c[:, b]], axis=1)
                             for a, b in EDGE_NODE_VERTICES], axis=1), axis=2)


def curved_after_flips(points: np.ndarray, triangles: np.ndarray,
                       corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 6-node mesh of flipped corner triangles (module docstring).

    An edge that both meshes have keeps its node; each edge that the flips made takes the
    node of an edge that they removed (there are as many), placed on the old curved surface
    at the point nearest the midpoint of the new edge's vertices
    (:func:`~vesifem.geometry.curved.closest_points` among the old triangles within two
    rings of them: a cascade of flips can make an edge whose ends shared no old triangle).

    Args:
        points: (N, 3) node coordinates (vertices and edge nodes).
        triangles: (T, 6) the curved triangles before the flips (gmsh order).
        corners: (T, 3) the corner triangles after them (:func:`delaunay_flips`).

    Returns:
        (the (N, 3) points with the moved edge nodes, the (T, 6) triangles after the flips).
    """
    P = np.array(points, dtype=np.float64, copy=True)
    tri = np.asarray(triangles, dtype=np.int64)
    if tri.ndim != 2 or tri.shape[1] != 6:
        raise ValueError(f"curved flips need (T, 6) triangles, got shape {tri.shape}")
    node_of = {(int(i), int(j)): int(m) for (i, j), m in
               zip(_edge_keys(tri[:, :3]).reshape(-1, 2), tri[:, 3:].reshape(-1))}
    keys = _edge_keys(corners).reshape(-1, 2)
    made = sorted({(int(i), int(j)) for i, j in keys} - set(node_of))
    kept = {node_of[(int(i), int(j))] for i, j in keys if (int(i), int(j)) in node_of}
    freed = sorted(set(node_of.values()) - kept)
    if len(made) != len(freed):
        raise ValueError(f"the flipped corners make {len(made)} edges where {len(freed)} "
                         "were removed: not a flip of the same mesh")
    if made:
        e = np.array(made, dtype=np.int64)
        stars = vertex_stars(tri[:, :3], P.shape[0])
        P[freed] = closest_points(P, tri, 0.5 * (P[e[:, 0]] + P[e[:, 1]]),
                                  ring_candidates(tri[:, :3], stars, e[:, 0], e[:, 1]))
        node_of.update(zip(made, freed))
    mids = np.array([node_of[(int(i), int(j))] for i, j in keys],
                    dtype=np.int64).reshape(-1, 3)
    return P, np.concatenate([np.asarray(corners, dtype=np.int64), mids], axis=1)


#: the largest dihedral angle of a flipped pair of a curved (6-node) mesh's corner triangles
#: (degrees; flat meshes: :func:`delaunay_flips`' 40°). The corner triangles of a curved mesh
#: span two node spacings, so a smooth surface bends twice as much across their edges:
#: measured on the 642-node (162-vertex) fem-p2 prolate tank-treading at Ca = 0.7 in free
#: space (γ̇t = 4), corner dihedral angles median 16.7°, 99th percentile 43.4°, largest
#: 57.2°, where the 642-vertex flat mesh of the demo (fem-p1-lumped, prolate, γ̇t 12) has
#: median 5.9° and largest 18.5°. With 40° the one non-Delaunay
#: edge of that mesh (a cap triangle of 151°, smallest angle 14.2°, opposite angles summing
#: to 250.6°) was not flipped (its dihedral angle 45.5°); flipped, the smallest angle is
#: 29.9°. Twice the flat limit keeps the criterion's meaning (nearly coplanar at the scale
#: of the elements); the facing check still refuses folds, and the new edge's node goes onto
#: the old curved surface (:func:`curved_after_flips`).
CURVED_MAX_DIHEDRAL_DEG = 80.0


def flip_mesh(points: np.ndarray, triangles: np.ndarray,
              frozen: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`delaunay_flips` of a flat (T, 3) or curved (T, 6) mesh's corner triangles
    (on a curved one up to the dihedral angle :data:`CURVED_MAX_DIHEDRAL_DEG`).

    Args:
        points: (N, 3) node coordinates.
        triangles: (T, 3) or (T, 6) triangles.
        frozen: edges not to flip (:func:`delaunay_flips`).

    Returns:
        (points, triangles, the number of flips): the points change only on a curved mesh,
        where the new edges' nodes move onto the surface (:func:`curved_after_flips`).
    """
    tri = np.asarray(triangles, dtype=np.int64)
    P = np.asarray(points, dtype=np.float64)
    curved = tri.shape[1] == 6
    corners, n = delaunay_flips(P, tri[:, :3], frozen=frozen, max_dihedral_deg=(
        CURVED_MAX_DIHEDRAL_DEG if curved else FLAT_MAX_DIHEDRAL_DEG))
    if not curved:
        return P, corners, n
    if n == 0:
        return P, tri, 0
    P, tri6 = curved_after_flips(P, tri, corners)
    return P, tri6, n
