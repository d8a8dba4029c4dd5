"""Mesh generators and maps: icospheres, midpoint refinement, order-2 lifting, ellipsoid maps."""

from __future__ import annotations

import numpy as np

from vesifem.geometry.mesh import MeshError, SurfaceMesh


def edge_table(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges of a triangulation.

    Args:
        corners: (T, 3) vertex indices.

    Returns:
        edges (E, 2) sorted vertex pairs and tri_edges (T, 3), the index of edge
        (c_k, c_{k+1}) of each triangle (k = 0, 1, 2: edges (0,1), (1,2), (2,0)).
    """
    c = np.asarray(corners, dtype=np.int64)
    he = np.sort(np.stack([c, np.roll(c, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    edges, inv = np.unique(he, axis=0, return_inverse=True)
    return edges, inv.reshape(-1, 3)


def split_triangles(corners: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """1-to-4 split of every triangle at its edge midpoints (topology only).

    The new node of edge e gets index ``n_points + e``. Children of triangle (a, b, c) with
    edge nodes m_ab, m_bc, m_ca are (a, m_ab, m_ca), (m_ab, b, m_bc), (m_ca, m_bc, c) and the
    middle one (m_ab, m_bc, m_ca), stored as rows 4t .. 4t+3.

    Returns:
        (4T, 3) child triangles and (E, 2) edges (row e is the parent edge of node n_points + e).
    """
    c = np.asarray(corners, dtype=np.int64)
    edges, te = edge_table(c)
    m01, m12, m20 = (n_points + te[:, k] for k in range(3))
    a, b, d = c[:, 0], c[:, 1], c[:, 2]
    children = np.stack(
        [
            np.stack([a, m01, m20], axis=1),
            np.stack([m01, b, m12], axis=1),
            np.stack([m20, m12, d], axis=1),
            np.stack([m01, m12, m20], axis=1),
        ],
        axis=1,
    ).reshape(-1, 3)
    return children, edges


_PHI = (1.0 + 5.0**0.5) / 2.0
_ICO_POINTS = np.array(
    [[-1, _PHI, 0], [1, _PHI, 0], [-1, -_PHI, 0], [1, -_PHI, 0],
     [0, -1, _PHI], [0, 1, _PHI], [0, -1, -_PHI], [0, 1, -_PHI],
     [_PHI, 0, -1], [_PHI, 0, 1], [-_PHI, 0, -1], [-_PHI, 0, 1]],
    dtype=np.float64,
)
_ICO_TRIANGLES = np.array(
    [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
     [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
     [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
     [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
    dtype=np.int64,
)


def icosphere(level: int, radius: float = 1.0) -> SurfaceMesh:
    """Subdivided icosahedron projected onto a sphere.

    Level l has 10·4^l + 2 vertices (12, 42, 162, 642, 2562, 10242 for l = 0..5) and 20·4^l
    triangles; the 12 original vertices have valence 5, all others valence 6 (the meshes the
    Loop elements need: for l >= 1 no triangle touches two valence-5 vertices).

    Args:
        level: number of 1-to-4 midpoint refinements (>= 0).
        radius: sphere radius.
    """
    if level < 0:
        raise ValueError(f"icosphere level must be >= 0, got {level}")
    if not radius > 0:
        raise ValueError(f"icosphere radius must be > 0, got {radius}")
    pts = _ICO_POINTS / np.linalg.norm(_ICO_POINTS, axis=1)[:, None]
    tri = _ICO_TRIANGLES.copy()
    for _ in range(level):
        tri, edges = split_triangles(tri, pts.shape[0])
        mid = 0.5 * (pts[edges[:, 0]] + pts[edges[:, 1]])
        pts = np.vstack([pts, mid / np.linalg.norm(mid, axis=1)[:, None]])
    return SurfaceMesh(radius * pts, tri)


def refine_midpoint(mesh: SurfaceMesh) -> SurfaceMesh:
    """1-to-4 split of a flat mesh with new nodes at edge midpoints (no smoothing)."""
    if mesh.order != 1:
        raise MeshError("refine_midpoint needs a flat (order-1) mesh")
    tri, edges = split_triangles(mesh.triangles, mesh.n_points)
    mid = 0.5 * (mesh.points[edges[:, 0]] + mesh.points[edges[:, 1]])
    return SurfaceMesh(np.vstack([mesh.points, mid]), tri)


def to_order2(mesh: SurfaceMesh, project=None) -> SurfaceMesh:
    """6-node curved triangles from a flat mesh: add edge nodes and lift them onto a surface.

    Args:
        mesh: flat (order-1) mesh.
        project: optional function (M, 3) -> (M, 3) mapping points onto the exact surface (for
            example :func:`project_to_ellipsoid`); without it the edge nodes stay at the flat
            edge midpoints.

    Returns:
        A (T, 6) mesh in gmsh node order whose first ``mesh.n_points`` nodes are the vertices.
    """
    if mesh.order != 1:
        raise MeshError("to_order2 needs a flat (order-1) mesh")
    edges, te = edge_table(mesh.triangles)
    mid = 0.5 * (mesh.points[edges[:, 0]] + mesh.points[edges[:, 1]])
    if project is not None:
        mid = np.asarray(project(mid), dtype=np.float64)
    tri6 = np.hstack([mesh.triangles, mesh.n_points + te])
    return SurfaceMesh(np.vstack([mesh.points, mid]), tri6)


def project_to_ellipsoid(points: np.ndarray, axes, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Radial projection from ``center`` onto the ellipsoid with semi-axes ``axes``.

    Args:
        points: (M, 3) points, none at the centre.
        axes: (3,) semi-axes along x, y, z.
        center: (3,) centre of the ellipsoid.

    Returns:
        (M, 3) points x with sum((x_i - c_i)/a_i)^2 = 1 on the rays from the centre.
    """
    p = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    a = np.asarray(axes, dtype=np.float64)
    s = np.sqrt(((p / a) ** 2).sum(axis=1))
    if np.any(s == 0):
        raise ValueError("cannot project the centre itself onto the ellipsoid")
    return p / s[:, None] + np.asarray(center, dtype=np.float64)


def ellipsoid_max_curvature(points: np.ndarray, axes) -> np.ndarray:
    """Largest principal curvature k_max = H + sqrt(H² - K) of the centred ellipsoid with
    semi-axes ``axes`` at points on it.

    With q = x²/a⁴ + y²/b⁴ + z²/c⁴, the Gaussian curvature is K = 1/((abc)² q²) and the mean
    curvature H = (a² + b² + c² - |x|²)/(2 (abc)² q^(3/2)) (both positive on the convex
    surface).

    Args:
        points: (M, 3) points on the ellipsoid (or a single (3,) point).
        axes: (3,) semi-axes along x, y, z.

    Returns:
        (M,) k_max, in 1/length (a float for a single point).
    """
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(axes, dtype=np.float64)
    q = ((p / a**2) ** 2).sum(axis=-1)
    abc2 = float(np.prod(a)) ** 2
    K = 1.0 / (abc2 * q * q)
    H = ((a * a).sum() - (p * p).sum(axis=-1)) / (2.0 * abc2 * q**1.5)
    return H + np.sqrt(np.maximum(H * H - K, 0.0))


def map_to_ellipsoid(mesh: SurfaceMesh, axes, center=(0.0, 0.0, 0.0)) -> SurfaceMesh:
    """Map a closed mesh that is star-shaped about ``center`` onto an ellipsoid.

    Every node is moved along its ray from the centre onto the ellipsoid with semi-axes
    ``axes`` (along x, y, z), which keeps the topology and the orientation.
    """
    return mesh.with_points(project_to_ellipsoid(mesh.points, axes, center))


def scale_to_ellipsoid(mesh: SurfaceMesh, axes, center=(0.0, 0.0, 0.0)) -> SurfaceMesh:
    """Affine map x -> center + axes ⊙ x of a mesh of the unit sphere (nodes are first
    projected onto the unit sphere). Unlike the radial map this keeps a smooth node
    distribution smooth (it is linear), and it refines the strongly curved parts of elongated
    ellipsoids (prolate tips, oblate rims) in proportion to their size."""
    p = np.asarray(mesh.points, dtype=np.float64)
    p = p / np.linalg.norm(p, axis=1)[:, None]
    return mesh.with_points(p * np.asarray(axes, dtype=np.float64) + np.asarray(center, float))


def ellipsoid_mesh(level: int, axes, center=(0.0, 0.0, 0.0), order: int = 1) -> SurfaceMesh:
    """An icosphere of the given level mapped onto an ellipsoid; ``order=2`` adds edge nodes
    lifted radially onto the same ellipsoid."""
    m = map_to_ellipsoid(icosphere(level), axes, center)
    if order == 2:
        return to_order2(m, lambda p: project_to_ellipsoid(p, axes, center))
    if order != 1:
        raise ValueError(f"order must be 1 or 2, got {order}")
    return m
