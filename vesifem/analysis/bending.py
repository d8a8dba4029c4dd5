"""Accuracy of the bending operators on spheroids, ellipsoids and spheres.

One function, :func:`operator_errors`, measures every operator on a family of meshes, so that
tests, the work-precision demo and benchmarks share one definition of each error. Two families:

* :func:`ellipsoid_meshes` ("structured"): the icosahedron Loop-subdivided l times, nodes on the
  unit sphere, mapped affinely onto the ellipsoid (valence 6 except at 12 vertices); P2 meshes
  add edge nodes lifted radially onto it;
* :func:`gmsh_meshes` ("gmsh", unstructured): gmsh's Frontal-Delaunay triangulation of the
  ellipsoid at the element size that gives the same number of vertices as level l of the
  structured family (within a few per cent), the mesh that
  :func:`~vesifem.geometry.gmsh_ellipsoid` makes (the scenes mesh their spheroids with the
  structured family; ``kind = "file"`` takes any other mesh);
* :func:`graded_gmsh_meshes` ("gmsh-graded"): the same with the element size graded by the
  curvature (``grading`` = :data:`GRADING` of :func:`~vesifem.geometry.gmsh_ellipsoid`: a
  fixed number of elements per radius of curvature at the prolate tips and the oblate rim),
  at the same vertex count. The uniform gmsh meshes put about one element on the 0.12 tip
  radius of the v = 0.635 prolate; the structured family is graded by its affine map.

The errors:

* ``force_l2``, ``force_max``: relative nodal errors of the force density f (values at the
  surface nodes; for Loop L times its coefficients);
* ``velocity_l2``: relative L2 error of the velocity S(f_h - f) that the force error causes
  through the free-space single layer of the same surface - the error the dynamics sees (a weak,
  negative-order norm of the force error); :func:`velocity_error`, with the single-layer
  backend that a scene of that size gets (``backend = "auto"``: the dense quadrature up to
  3000 nodes, the corrected point sum beyond, whose apply departs from the dense one by
  8.5e-4 at 10242 nodes, `benchmarks/output/bench_backends_apply.csv`);
* ``energy``: relative error of the discrete energy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from vesifem.bem.backends import make_single_layer
from vesifem.bem.single_layer import BemOptions
from vesifem.geometry import project_to_ellipsoid, scale_to_ellipsoid, to_order2
from vesifem.geometry.gmsh_mesh import gmsh_ellipsoid
from vesifem.geometry.mesh import SurfaceMesh, edge_node_parents
from vesifem.io.tables import median_time
from vesifem.loop import subdivision_sphere
from vesifem.operators import make_operator, operator_traits

#: nodes of the base meshes: level l of the P1/Loop family has 10·4^l + 2 nodes; the P2 family
#: uses level l - 1, which has the same number of nodes (vertices + edge nodes).
P2_LEVEL_SHIFT = 1


def ellipsoid_meshes(axes, level: int, order: int = 1) -> SurfaceMesh:
    """The benchmark mesh family on the ellipsoid with semi-axes ``axes``."""
    axes = np.asarray(axes, dtype=np.float64)
    m = scale_to_ellipsoid(subdivision_sphere(level), axes)
    if order == 2:
        m = to_order2(m, lambda p: project_to_ellipsoid(p, axes))
    return m


def structured_vertex_count(level: int) -> int:
    """Vertices of level ``level`` of the structured family: 10·4^l + 2."""
    return 10 * 4**level + 2


def gmsh_meshes(axes, level: int, order: int = 1, tries: int = 4,
                grading: float = 0.0) -> SurfaceMesh:
    """The unstructured (gmsh) family: about as many vertices as ``ellipsoid_meshes(axes,
    level)``, within 4 % (the element size is corrected by the square root of the vertex-count
    ratio, at most ``tries`` meshings); ``order=2`` adds gmsh's curved edge nodes;
    ``grading`` as in :func:`~vesifem.geometry.gmsh_ellipsoid` (0: uniform size)."""
    axes = np.asarray(axes, dtype=np.float64)
    target = structured_vertex_count(level)
    area = float(scale_to_ellipsoid(subdivision_sphere(3), axes).triangle_areas().sum())
    size = float(np.sqrt(2.0 * area / (np.sqrt(3.0) * target)))
    for _ in range(tries):
        m = gmsh_ellipsoid(axes, size, order=order, grading=grading)
        nv = m.vertex_indices().size
        if abs(nv / target - 1.0) <= 0.04:
            break
        size *= float(np.sqrt(nv / target))
    return m


#: curvature grading of the "gmsh-graded" family (1: a fixed number of elements per radius of
#: curvature where it is below the volume radius). Measured at 2562 nodes, the exact-curvature
#: velocity error with the P1 lumped Laplacian (oblate / prolate): 0.057 / 0.021 for α = 1,
#: 0.089 / 0.10 for 0.5; on P2 the prolate preferred 0.5 (0.053 against 0.073).
GRADING = 1.0


def graded_gmsh_meshes(axes, level: int, order: int = 1) -> SurfaceMesh:
    """The curvature-graded gmsh family (:data:`GRADING`), same vertex counts as
    :func:`gmsh_meshes` (six meshings at most: the graded count converges more slowly)."""
    return gmsh_meshes(axes, level, order, tries=6, grading=GRADING)


#: the mesh families by name, as (axes, level, order) -> SurfaceMesh
MESH_FAMILIES = {"structured": ellipsoid_meshes, "gmsh": gmsh_meshes,
                 "gmsh-graded": graded_gmsh_meshes}


@dataclass
class ErrorRow:
    operator: str
    level: int
    n_nodes: int
    h: float
    energy: float
    force_l2: float
    force_max: float
    velocity_l2: float
    seconds: float
    jit_seconds: float
    force: np.ndarray
    points: np.ndarray


def operator_errors(name: str, axes, levels, exact_force=None, exact_energy=None,
                    velocity: bool = True, repeat: int = 3,
                    family=ellipsoid_meshes) -> list[ErrorRow]:
    """Errors and run times of operator ``name`` at the given levels.

    Args:
        name: operator name ("loop", "fem-p1", "fem-p1-lumped", "fem-p2").
        axes: ellipsoid semi-axes.
        levels: levels of the P1/Loop family (P2 uses level - 1: same node count).
        exact_force: function (M, 3) points -> (M, 3) force density, or None (errors NaN).
        exact_energy: the exact energy, or None.
        velocity: also compute ``velocity_l2`` (one single-layer apply per mesh).
        repeat: timing repeats of the force evaluation (median; JIT excluded).
        family: the mesh family, (axes, level, order) -> SurfaceMesh (:data:`MESH_FAMILIES`).
    """
    rows = []
    for level in levels:
        order = operator_traits(name).mesh_order
        m = family(axes, level - (P2_LEVEL_SHIFT if order == 2 else 0), order)
        t0 = time.perf_counter()
        op = make_operator(name, m)
        P = np.asarray(m.points)
        X = op.fit_control_points(P)
        st = op.evaluate(X, divergence=False)  # first call: JIT / cache load
        jit = time.perf_counter() - t0
        seconds = median_time(lambda X=X, op=op: op.force(X), repeat)[0]
        f = op.values_at_nodes(st.force)
        h = float(np.sqrt(4 * np.pi / m.n_points))
        e_en = abs(st.energy / exact_energy - 1) if exact_energy else np.nan
        if exact_force is not None:
            fex = exact_force(P)
            err = np.linalg.norm(f - fex, axis=1)
            ref = np.linalg.norm(fex, axis=1)
            fl2 = float(np.sqrt((err**2).mean() / (ref**2).mean()))
            fmax = float(err.max() / ref.max())
            vl2 = (velocity_error(op, X, st.force, op.coefficients_from_values(fex))
                   if velocity else np.nan)
        else:
            fl2 = fmax = vl2 = np.nan
        rows.append(ErrorRow(name, level, m.n_points, h, e_en, fl2, fmax, vl2, seconds, jit,
                             f, P))
    return rows


def velocity_error(op, points: np.ndarray, density: np.ndarray,
                   exact_density: np.ndarray) -> float:
    """Relative L2 error ‖S(f_h - f)‖ / ‖S f‖ of the velocity at the collocation points, S
    the free-space single layer of ``op``'s surface at ``points`` with the backend of
    ``BemOptions(backend="auto")``.

    Args:
        op: an operator (``bem_surface``).
        points: (N, 3) the operator's points (Loop: control points).
        density, exact_density: (N, 3) the force density f_h and the reference f, as the
            operator's density coefficients (:meth:`coefficients_from_values`).
    """
    S = make_single_layer(op.bem_surface(), points, False, 1.0, BemOptions(backend="auto"))
    du = S.apply(np.asarray(density) - exact_density)
    ue = S.apply(exact_density)
    return float(np.sqrt((du**2).sum() / (ue**2).sum()))


def strong_form_force(op, points: np.ndarray, H: np.ndarray, K: np.ndarray,
                      normal: np.ndarray, laplacian: np.ndarray | None = None,
                      kappa: float = 1.0) -> np.ndarray:
    """The Helfrich force density f = κ(2ΔsH + 4H(H² - K))n from given nodal curvatures.

    Given H and n, the only discretisation is ΔsH, by default the weak Laplace-Beltrami
    operator of the discrete surface, L_h H = -M⁻¹K H (the operator's own mass: lumped for
    fem-p1-lumped). With the exact H, K and n interpolated, its error is the bound of a scheme
    that carries the mean curvature and the normal as unknowns (Kovács, Li & Lubich, Numer.
    Math. 2021) instead of differentiating the geometry.

    Args:
        op: a FE operator (``mass`` and ``stiffness`` at ``points``).
        points: (N, 3) node positions.
        H, K: (N,) mean and Gaussian curvature at the nodes (H > 0 on a sphere).
        normal: (N, 3) outward unit normals.
        laplacian: (N,) ΔsH to use instead of L_h H.
        kappa: bending modulus.

    Returns:
        (N, 3) force density on the fluid at the nodes.
    """
    if laplacian is None:
        laplacian = -sla.splu(sp.csc_matrix(op.mass(points))).solve(op.stiffness(points) @ H)
    return kappa * (2.0 * laplacian + 4.0 * H * (H * H - K))[:, None] * normal


def loop_force_on(mesh: SurfaceMesh, loop_force: np.ndarray) -> np.ndarray:
    """The Loop force (values at the vertices of the common control mesh) on the nodes of
    ``mesh``: the vertices come first; the edge nodes of a 6-node mesh get the mean of their
    edge's two vertex values."""
    nv = loop_force.shape[0]
    out = np.zeros((mesh.n_points, 3))
    out[:nv] = loop_force
    if mesh.order == 2:
        node, i, j = edge_node_parents(mesh.triangles)
        out[node] = 0.5 * (loop_force[i] + loop_force[j])
    return out
