"""gmsh generation of ellipsoid surface meshes (flat or 6-node curved triangles).

gmsh runs headless and in a fresh model for every call; nothing of its state survives a call
(it is finalized even when meshing fails).
"""

from __future__ import annotations

import contextlib
import itertools
import logging

import numpy as np

from vesifem.geometry.mesh import SurfaceMesh
from vesifem.geometry.shapes import ellipsoid_max_curvature, project_to_ellipsoid

logger = logging.getLogger(__name__)


@contextlib.contextmanager
def _gmsh_session():
    import gmsh

    is_init = getattr(gmsh, "isInitialized", None)  # gmsh >= 4.9
    if is_init is not None and is_init():
        raise RuntimeError("gmsh is already initialized by the caller; vesifem needs its own "
                           "session")
    try:
        gmsh.initialize([], readConfigFiles=False)
    except TypeError:  # very old gmsh without the keyword
        gmsh.initialize([])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.Verbosity", 1)
        yield gmsh
    finally:
        gmsh.finalize()


def gmsh_ellipsoid(axes, size: float, order: int = 1, center=(0.0, 0.0, 0.0),
                   seed: int = 0, grading: float = 0.0) -> SurfaceMesh:
    """Triangulate the ellipsoid with semi-axes ``axes`` with gmsh.

    The OpenCASCADE unit sphere is dilated to the ellipsoid and meshed with the Frontal-Delaunay
    algorithm; all nodes (the edge nodes of order-2 triangles included) are then moved radially
    onto the exact ellipsoid, and the triangles are oriented outward.

    The target element size is ``size`` everywhere for ``grading`` = 0. For ``grading`` α > 0
    it is size · min(1, (R / R_v)^α), with R = 1/k_max the smallest principal radius of
    curvature (:func:`~vesifem.geometry.shapes.ellipsoid_max_curvature`) and R_v = (abc)^(1/3)
    the radius of the sphere of the same volume: the high-curvature parts (the tips of a
    prolate, the rim of an oblate) get smaller elements; α = 1 puts a fixed number of
    elements on every radius of curvature there.

    Args:
        axes: (3,) semi-axes along x, y, z.
        size: target element edge length (same units as ``axes``).
        order: 1 for flat triangles, 2 for 6-node curved triangles (gmsh node order).
        center: (3,) centre of the ellipsoid.
        seed: gmsh's random seed (``Mesh.RandomSeed``) for reproducible meshes.
        grading: the exponent α in [0, 1] of the curvature-graded size (0: uniform).

    Returns:
        The :class:`SurfaceMesh` (nodes renumbered 0..N-1, corner vertices first).
    """
    a = np.asarray(axes, dtype=np.float64)
    if a.shape != (3,) or np.any(a <= 0):
        raise ValueError(f"axes must be three positive semi-axes, got {axes!r}")
    if not size > 0:
        raise ValueError(f"element size must be > 0, got {size!r}")
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    if not 0.0 <= grading <= 1.0:
        raise ValueError(f"grading must lie in [0, 1], got {grading!r}")
    # OpenCASCADE's dilated sphere is a BSpline surface that gmsh fails to mesh for some axis
    # orders (e.g. two equal axes in x and z); mesh a permutation that works and permute the
    # coordinates back. Spheroids are meshed with their symmetry axis along the sphere's pole.
    perms = sorted(itertools.permutations(range(3)),
                   key=lambda p: -abs(np.log(a[p[2]]) - 0.5 * np.log(a[p[0]] * a[p[1]])))
    for perm in perms:
        result = _mesh_dilated_sphere(a[list(perm)], size, order, seed, grading)
        if result is not None:
            break
    else:
        raise RuntimeError(f"gmsh could not mesh the ellipsoid with axes {a.tolist()}")
    tags, coords, blocks = result
    nper = 3 if order == 1 else 6
    xyz_perm = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
    xyz = np.empty_like(xyz_perm)
    xyz[:, list(perm)] = xyz_perm
    tri_tags = np.concatenate(blocks).reshape(-1, nper)
    tag_to_row = {int(t): i for i, t in enumerate(np.asarray(tags, dtype=np.int64))}
    tri_rows = np.vectorize(tag_to_row.__getitem__, otypes=[np.int64])(tri_tags)
    # renumber: corner vertices first, then edge nodes, in order of first appearance
    corner_nodes = np.unique(tri_rows[:, :3])
    other = np.setdiff1d(np.unique(tri_rows), corner_nodes)
    order_nodes = np.concatenate([corner_nodes, other])
    remap = np.full(xyz.shape[0], -1, dtype=np.int64)
    remap[order_nodes] = np.arange(order_nodes.size)
    tri = remap[tri_rows]
    pts = project_to_ellipsoid(xyz[order_nodes], a) + np.asarray(center, dtype=np.float64)
    # gmsh orients the triangles of one surface consistently; turn them all outward if the
    # enclosed volume comes out negative (a per-triangle test, such as the sign of
    # (x0 - centre)·n, is wrong for the large triangles of a coarse elongated mesh)
    pc = pts[tri[:, :3]] - np.asarray(center)
    if np.einsum("ij,ij->", pc[:, 0], np.cross(pc[:, 1], pc[:, 2])) < 0:
        tri = tri[:, [0, 2, 1]] if order == 1 else tri[:, [0, 2, 1, 5, 4, 3]]
    logger.debug("gmsh ellipsoid axes=%s size=%g order=%d: %d nodes, %d triangles",
                 a, size, order, pts.shape[0], tri.shape[0])
    return SurfaceMesh(pts, tri)


def _graded_size(axes: np.ndarray, size: float, grading: float):
    """The size callback of :func:`gmsh_ellipsoid`'s graded meshes (in the meshed frame)."""
    r_v = float(np.cbrt(np.prod(axes)))

    def size_at(dim, tag, x, y, z, lc=0.0):  # gmsh 4.8 passes no ``lc``, later versions do
        k = float(ellipsoid_max_curvature(np.array([x, y, z]), axes))
        return size * min(1.0, (1.0 / (k * r_v)) ** grading)

    return size_at


def _mesh_dilated_sphere(axes: np.ndarray, size: float, order: int, seed: int,
                         grading: float = 0.0):
    """Mesh the OCC unit sphere dilated to ``axes``; None if gmsh produced no triangles."""
    with _gmsh_session() as gmsh:
        gmsh.model.add("vesifem_ellipsoid")
        s = gmsh.model.occ.addSphere(0.0, 0.0, 0.0, 1.0)
        gmsh.model.occ.dilate([(3, s)], 0.0, 0.0, 0.0, *axes.tolist())
        gmsh.model.occ.synchronize()
        if grading > 0.0:
            gmsh.model.mesh.setSizeCallback(_graded_size(axes, size, grading))
        gmsh.option.setNumber("Mesh.MeshSizeMin", size if grading == 0.0 else 0.0)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.Algorithm", 6)
        gmsh.option.setNumber("Mesh.RandomSeed", seed)
        gmsh.model.mesh.generate(2)
        if order == 2:
            gmsh.model.mesh.setOrder(2)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        etypes, _, enodes = gmsh.model.mesh.getElements(2)
        want = 2 if order == 1 else 9  # gmsh element types: 3-node and 6-node triangles
        blocks = [np.asarray(n, dtype=np.int64) for t, n in zip(etypes, enodes) if t == want]
        if not blocks or sum(b.size for b in blocks) == 0:
            logger.debug("gmsh produced no triangles for axes %s", axes)
            return None
        return np.asarray(tags), np.asarray(coords), blocks
