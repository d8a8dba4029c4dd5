"""The closed surface mesh value object and its topology.

:class:`SurfaceMesh` holds node coordinates and triangles and refuses, with an error that names
the problem, anything that is not a closed, connected, consistently and outward oriented,
2-manifold triangulation without degenerate or duplicate triangles and with finite coordinates.
It is immutable: :meth:`SurfaceMesh.with_points` returns a new mesh that shares the (already
validated) topology.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field

import numpy as np

logger = logging.getLogger(__name__)


class MeshError(ValueError):
    """Raised for an invalid surface mesh; the message names the problem."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SurfaceMesh:
    """A closed, outward-oriented triangulated surface.

    Args:
        points: (N, 3) float64 node coordinates.
        triangles: (T, 3) int64 vertex indices, counter-clockwise seen from outside, or (T, 6)
            for 6-node curved triangles in gmsh order (vertices 0, 1, 2, then the nodes on the
            edges (0,1), (1,2), (2,0)).

    Raises:
        MeshError: for NaN/inf coordinates, indices out of range, unused nodes, degenerate or
            duplicate triangles, an open boundary, non-manifold edges or vertices, inconsistent
            or inward orientation, several connected components, or (order 2) edge nodes that
            the two triangles of an edge disagree on.
    """

    points: np.ndarray
    triangles: np.ndarray
    _topology: Topology = field(default=None, repr=False, compare=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        tri = np.asarray(self.triangles)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise MeshError(f"points must have shape (N, 3), got {pts.shape}")
        if tri.ndim != 2 or tri.shape[1] not in (3, 6):
            raise MeshError(f"triangles must have shape (T, 3) or (T, 6), got {tri.shape}")
        if not np.issubdtype(tri.dtype, np.integer):
            if not np.all(np.equal(np.mod(tri, 1), 0)):
                raise MeshError("triangle indices must be integers")
        tri = tri.astype(np.int64)
        object.__setattr__(self, "points", _readonly(pts))
        object.__setattr__(self, "triangles", _readonly(tri))
        check_finite(pts)
        if self._topology is None:
            object.__setattr__(self, "_topology", Topology.build(tri, pts.shape[0]))
        check_geometry(self)

    # -- basic properties -------------------------------------------------------------------
    @property
    def order(self) -> int:
        """Geometric order: 1 for flat 3-node triangles, 2 for curved 6-node triangles."""
        return 1 if self.triangles.shape[1] == 3 else 2

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def corners(self) -> np.ndarray:
        """(T, 3) vertex indices (the first three columns)."""
        return self.triangles[:, :3]

    @property
    def topology(self) -> Topology:
        return self._topology

    def with_points(self, points: np.ndarray) -> SurfaceMesh:
        """A new mesh with the same (validated) topology and new coordinates.

        The geometry checks (finite coordinates, positive enclosed volume, no degenerate
        triangle) are repeated; the topology checks are not.
        """
        return SurfaceMesh(points, self.triangles, self._topology)

    def flat(self) -> SurfaceMesh:
        """The flat 3-node mesh of the vertices (order-2 meshes drop their edge nodes)."""
        if self.order == 1:
            return self
        used = np.unique(self.corners)
        remap = -np.ones(self.n_points, dtype=np.int64)
        remap[used] = np.arange(used.size)
        return SurfaceMesh(self.points[used], remap[self.corners])

    def vertex_indices(self) -> np.ndarray:
        """Indices of the nodes that are triangle corners (all nodes for order 1)."""
        return np.unique(self.corners)

    def signed_volume(self) -> float:
        """Enclosed volume of the flat triangulation of the corners (positive if outward)."""
        p = self.points[self.corners]
        return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)

    def triangle_areas(self) -> np.ndarray:
        """(T,) areas of the flat corner triangles."""
        p = self.points[self.corners]
        return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def check_finite(points: np.ndarray) -> None:
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise MeshError(
            f"{idx.size} node(s) have NaN or infinite coordinates (first: node {idx[0]})"
        )


def check_geometry(mesh: SurfaceMesh) -> None:
    """Degenerate triangles and inward orientation (the geometric part of the validation)."""
    areas = mesh.triangle_areas()
    scale = float(np.ptp(mesh.points, axis=0).max()) if mesh.n_points else 1.0
    tiny = 1e-14 * scale * scale
    bad = np.flatnonzero(areas <= tiny)
    if bad.size:
        raise MeshError(
            f"{bad.size} degenerate (zero-area) triangle(s), first: triangle {bad[0]} "
            f"with vertices {mesh.corners[bad[0]].tolist()}"
        )
    vol = mesh.signed_volume()
    if not vol > 0.0:
        raise MeshError(
            f"inward orientation: the enclosed volume is {vol:.6g} <= 0; triangles must be "
            "counter-clockwise seen from outside (reverse them, e.g. triangles[:, [0, 2, 1]])"
        )


@dataclass(frozen=True, eq=False)
class Topology:
    """Edge and vertex adjacency of a closed oriented triangulation (corner connectivity).

    Attributes:
        n_points: number of nodes of the mesh (edge nodes of order-2 meshes included).
        edges: (E, 2) sorted vertex pairs.
        corners: (T, 3) triangle corners.
        tri_edges: (T, 3) index (into ``edges``) of the edge (c_k, c_{k+1}) of each triangle.
        edge_tris: (E, 2) the two triangles of each edge.
        valence: (n_points,) number of edges at each vertex (0 for edge nodes).
    """

    n_points: int
    corners: np.ndarray
    edges: np.ndarray
    tri_edges: np.ndarray
    edge_tris: np.ndarray
    valence: np.ndarray

    @staticmethod
    def build(triangles: np.ndarray, n_points: int) -> Topology:
        tri = np.asarray(triangles, dtype=np.int64)
        if tri.size and (tri.min() < 0 or tri.max() >= n_points):
            raise MeshError(
                f"triangle indices out of range [0, {n_points}): min {tri.min()}, max {tri.max()}"
            )
        used = np.zeros(n_points, dtype=bool)
        used[tri.ravel()] = True
        if not used.all():
            raise MeshError(
                f"{int((~used).sum())} node(s) are not used by any triangle "
                f"(first: node {int(np.flatnonzero(~used)[0])})"
            )
        c = tri[:, :3]
        if tri.shape[1] == 6:
            if np.any(np.isin(tri[:, 3:], c)):
                raise MeshError("order-2 triangles: an edge node is also used as a vertex")
        rep = (c[:, 0] == c[:, 1]) | (c[:, 1] == c[:, 2]) | (c[:, 0] == c[:, 2])
        if rep.any():
            t = int(np.flatnonzero(rep)[0])
            raise MeshError(
                f"{int(rep.sum())} degenerate triangle(s) repeat a vertex, first: triangle {t} "
                f"{c[t].tolist()}"
            )
        srt = np.sort(c, axis=1)
        _, first, counts = np.unique(srt, axis=0, return_index=True, return_counts=True)
        if (counts > 1).any():
            t = int(first[np.flatnonzero(counts > 1)[0]])
            raise MeshError(
                f"{int((counts > 1).sum())} duplicate triangle(s), first: vertices "
                f"{srt[t].tolist()}"
            )
        T = c.shape[0]
        # directed half-edges (c_k -> c_{k+1})
        he = np.stack([c, np.roll(c, -1, axis=1)], axis=2).reshape(-1, 2)
        und = np.sort(he, axis=1)
        edges, inv, counts = np.unique(und, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        if (counts == 1).any():
            e = edges[np.flatnonzero(counts == 1)[0]]
            raise MeshError(
                f"open mesh: {int((counts == 1).sum())} boundary edge(s) belong to only one "
                f"triangle, first: edge {e.tolist()}"
            )
        if (counts > 2).any():
            e = edges[np.flatnonzero(counts > 2)[0]]
            raise MeshError(
                f"non-manifold mesh: {int((counts > 2).sum())} edge(s) are shared by more than "
                f"two triangles, first: edge {e.tolist()}"
            )
        # consistent orientation: every directed half-edge appears exactly once
        _, hcounts = np.unique(he, axis=0, return_counts=True)
        if (hcounts > 1).any():
            dup = np.unique(he, axis=0)[np.flatnonzero(hcounts > 1)[0]]
            tris = np.flatnonzero((he[:, 0] == dup[0]) & (he[:, 1] == dup[1])) // 3
            raise MeshError(
                "inconsistent orientation: triangles "
                f"{tris.tolist()} traverse edge {dup.tolist()} in the same direction"
            )
        tri_edges = inv.reshape(T, 3)
        order = np.argsort(inv, kind="stable")
        edge_tris = (order // 3).reshape(-1, 2)
        valence = np.bincount(edges.ravel(), minlength=n_points)
        topo = Topology(n_points, _readonly(c), _readonly(edges), _readonly(tri_edges),
                        _readonly(edge_tris), _readonly(valence))
        topo._check_vertex_manifold()
        topo._check_connected()
        if tri.shape[1] == 6:
            _check_edge_nodes(tri, inv)
        return topo

    # -- adjacency ----------------------------------------------------------------------------
    @functools.cached_property
    def _vertex_tris(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR (offsets, triangle ids) of the triangles around each vertex."""
        c = self.corners
        flat = c.ravel()
        order = np.argsort(flat, kind="stable")
        offsets = np.zeros(self.n_points + 1, dtype=np.int64)
        np.add.at(offsets, flat + 1, 1)
        return np.cumsum(offsets), order // 3

    def vertex_triangles(self, v: int) -> np.ndarray:
        off, ids = self._vertex_tris
        return ids[off[v]:off[v + 1]]

    @functools.cached_property
    def _next_map(self) -> dict[tuple[int, int], int]:
        """(v, w) -> u for each triangle (v, w, u) in counter-clockwise order."""
        c = self.corners
        m: dict[tuple[int, int], int] = {}
        for a, b, d in c.tolist():
            m[(a, b)] = d
            m[(b, d)] = a
            m[(d, a)] = b
        return m

    def ring(self, v: int, start: int | None = None) -> list[int]:
        """Neighbours of vertex ``v`` in counter-clockwise order (seen from outside).

        Consecutive entries r_j, r_{j+1} form the triangle (v, r_j, r_{j+1}). The ring starts at
        ``start`` if given (it must be a neighbour of v).
        """
        nxt = self._next_map
        if start is None:
            t = self.corners[self.vertex_triangles(v)[0]].tolist()
            k = t.index(v)
            start = t[(k + 1) % 3]
        out = [start]
        w = nxt[(v, start)]
        while w != start:
            out.append(w)
            w = nxt[(v, w)]
            if len(out) > 1000:
                raise MeshError(f"vertex {v}: its triangle fan does not close")
        return out

    def _check_vertex_manifold(self) -> None:
        off, _ = self._vertex_tris
        ntri_at = np.diff(off)
        # On a closed oriented edge-manifold mesh a vertex is manifold iff its triangles form a
        # single fan, i.e. the fan walk visits all of them: len(ring) == number of triangles.
        # Cheap vectorised pre-check: valence == number of incident triangles for a single fan.
        vert = np.flatnonzero(ntri_at > 0)
        bad = vert[self.valence[vert] != ntri_at[vert]]
        if bad.size == 0:
            # equal counts can still hide two fans in rare cases; walk the fans to be sure
            nxt = self._next_map
            c = self.corners
            for v in vert.tolist():
                t = c[self.vertex_triangles(v)[0]].tolist()
                k = t.index(v)
                start = t[(k + 1) % 3]
                n, w = 1, nxt[(v, start)]
                while w != start:
                    n += 1
                    w = nxt[(v, w)]
                if n != ntri_at[v]:
                    bad = np.array([v])
                    break
        if bad.size:
            raise MeshError(
                f"non-manifold vertex {int(bad[0])}: its triangles form more than one fan"
            )

    def _check_connected(self) -> None:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        e = self.edges
        verts = np.unique(self.corners)
        g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(self.n_points,) * 2)
        _, labels = connected_components(g, directed=False)
        ncomp = np.unique(labels[verts]).size
        if ncomp != 1:
            raise MeshError(f"the mesh has {ncomp} connected components; a vesicle needs one")

    def euler_characteristic(self) -> int:
        nv = int(np.unique(self.corners).size)
        return nv - int(self.edges.shape[0]) + int(self.corners.shape[0])


def _check_edge_nodes(tri: np.ndarray, inv: np.ndarray) -> None:
    """Order-2: both triangles of an edge must use the same edge node."""
    mid = tri[:, 3:6].ravel()  # node on half-edge (c_k, c_{k+1}) for k = 0, 1, 2
    order = np.argsort(inv, kind="stable")
    pairs = mid[order].reshape(-1, 2)
    bad = np.flatnonzero(pairs[:, 0] != pairs[:, 1])
    if bad.size:
        raise MeshError(
            f"order-2 triangles: {bad.size} edge(s) have different edge nodes in their two "
            f"triangles (first: nodes {pairs[bad[0]].tolist()})"
        )
    if np.unique(mid).size != pairs.shape[0]:
        raise MeshError("order-2 triangles: an edge node is shared by two different edges")


#: The edges (vertex pair) of the edge nodes 3, 4, 5 of a 6-node triangle (gmsh node order).
EDGE_NODE_VERTICES = ((0, 1), (1, 2), (2, 0))


def edge_node_parents(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For 6-node triangles (T, 6): every edge node with the two vertices of its edge.

    Returns:
        (node, i, j), each (3T,) int64: edge node ``node[k]`` lies on the edge (i[k], j[k]).
        Shared edges appear twice (once per triangle, possibly with i and j swapped); the
        quantities built from them here are symmetric in i and j.
    """
    tri = np.asarray(triangles)
    if tri.shape[1] != 6:
        raise MeshError(f"edge nodes need 6-node triangles, got {tri.shape[1]} nodes each")
    node = np.concatenate([tri[:, 3 + k] for k in range(3)])
    i = np.concatenate([tri[:, a] for a, _ in EDGE_NODE_VERTICES])
    j = np.concatenate([tri[:, b] for _, b in EDGE_NODE_VERTICES])
    return node, i, j
