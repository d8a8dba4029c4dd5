"""Mesh regularisation and drift corrections applied after a step.

* :func:`tangential_smoothing` moves every vertex a fraction β of its umbrella (uniform
  Laplacian) displacement, projected onto the tangent plane of the surface at the vertex
  (area-weighted vertex normal): X_i <- X_i + β (I - n_i n_iᵀ)(mean_j X_j - X_i). It improves
  triangle quality against the shear of tank-treading while changing the surface only at the
  order of its discretisation error (normal motion is removed to first order and corrected
  at second order; tests check area, volume and shape measures). The umbrella vector is the
  negative gradient of the edge energy Σ_e ℓ_e²/2 divided by the vertex degree; with
  ``length_equalisation`` ε > 0 the energy is Σ_e [(1 - ε) ℓ_e²/2 + ε ψ(ℓ_e)]
  (:func:`edge_weights`), L0 the side of an equilateral triangle of the mean triangle area
  and ψ a spring of rest length L0 with ψ'(ℓ) = ℓ clip(1 - L0/ℓ, -ρ, 1), ρ =
  ``length_repulsion``. ρ = 0 is a one-sided spring, ψ = max(ℓ - L0, 0)²/2, that pulls
  edges longer than L0 in harder than the umbrella and leaves the shorter ones to the
  (1 - ε) umbrella part; ρ > 0 also pushes edges shorter than L0 apart, as the spring
  (ℓ - L0)²/2 down to ℓ = L0/(1 + ρ) and with the bounded force ρℓ below (ρ = 1: the
  spring down to L0/2). In tank-treading the shortest edges join the valence-5 and -6
  vertices that edge flips create, in no particular region of the shape (measured), and
  it is the push that lengthens them which the umbrella and the one-sided spring lack.
  The umbrella alone has its own fixed point on a spheroid, with edge-length ratios that
  grow (measured on the level-3 structured prolate 0.85 × 0.85 × 1.9: 3.0 → 4.7 in 400
  passes of β = 0.5; ε = 0.9, ρ = 0: 2.8). Every weight lies in [1 - ε(1 + ρ), 1] ⊂
  [-1, 1]: for frozen weights a pass is X <- (I - β D⁻¹L_w) X with the eigenvalues of
  D⁻¹L_w in [-2, 2] (Gershgorin), so with the umbrella's bound β ≤ 1/2 in scenes the
  smoothing modes (eigenvalues ≥ 0) are damped as by the umbrella, and the growing ones
  (< 0, which exist only for ρ > 0) are compressed edges being lengthened, each until its
  weight changes sign at ℓ = εL0 (the energy is bounded below). On 6-node meshes the moved
  vertices and their edge nodes are put back on the curved surface of the unmoved nodes
  (:func:`~vesifem.geometry.curved.closest_points`): moved at the accuracy of the vertex mesh
  alone they spoiled the P2 geometry (measured: 0.3 % in area after ten passes on 642 nodes,
  where P2 itself is at 1e-5).
* :func:`restore_area_volume` restores the total area and/or the enclosed volume exactly (to
  1e-12): the smallest displacement of the points onto {A = A0, V = V0}, by Newton steps
  along the area and volume gradients, for the area and volume that the operator conserves
  (:meth:`~vesifem.operators.SurfaceOperator.conserved_measures`, the one definition that
  the solve's volume constraint, this restoration and the drift monitor share;
  :func:`project_area_volume` is the geometric case of surface points). The drift it
  removes is the discretisation error of the inextensibility and incompressibility
  constraints (first order in dt for the area, the collocated single layer's spatial error
  for the volume); left alone, the total area
  settles at an offset of (drift rate)/α under the area relaxation of the tension solve
  (measured: -1.9e-3 in the relaxation of a 162-node oblate vesicle with α = 10).
"""

from __future__ import annotations

import numpy as np

from vesifem.geometry.curved import closest_points, edge_candidates, vertex_stars
from vesifem.geometry.measures import area_volume_with_gradients, scatter_add
from vesifem.geometry.mesh import SurfaceMesh, edge_node_parents


def vertex_normals(P: np.ndarray, triangles: np.ndarray, n_points: int) -> np.ndarray:
    """(N, 3) unit node normals: the area-weighted normals of the flat corner triangles
    around each node (corner vertices and, for 6-node triangles, edge nodes)."""
    tri = np.asarray(triangles)
    p = P[tri[:, :3]]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    vn = scatter_add(tri.T.ravel(), np.tile(fn, (tri.shape[1], 1)), n_points)
    nrm = np.linalg.norm(vn, axis=1)
    ok = nrm > 0
    vn[ok] /= nrm[ok, None]
    return vn


def edge_weights(lengths: np.ndarray, rest_length: float, length_equalisation: float,
                 length_repulsion: float = 0.0) -> np.ndarray:
    """(E,) weights w_e = (1 - ε) + ε clip(1 - L0/ℓ_e, -ρ, 1) in [1 - ε(1 + ρ), 1]:
    w_e (X_j - X_i) is the negative gradient at X_i of the edge energy of the module
    docstring.

    Args:
        lengths: (E,) edge lengths ℓ_e > 0.
        rest_length: L0, the spring's rest length.
        length_equalisation: ε in [0, 1); 0 gives the umbrella (every weight 1).
        length_repulsion: ρ in [0, 1]; 0: the one-sided spring (pulls only), 1: the
            two-sided spring down to ℓ = L0/2.
    """
    eps = float(length_equalisation)
    if eps == 0.0:
        return np.ones_like(lengths)
    return (1.0 - eps) + eps * np.clip(1.0 - rest_length / lengths, -float(length_repulsion),
                                       1.0)


def equilateral_length(points: np.ndarray, corners: np.ndarray) -> float:
    """The side of an equilateral triangle of the mean area of the flat ``corners`` (T, 3)."""
    p = points[corners]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return float(np.sqrt(4.0 * area.mean() / np.sqrt(3.0)))


def tangential_smoothing(mesh: SurfaceMesh, X: np.ndarray, beta: float,
                         length_equalisation: float = 0.0,
                         length_repulsion: float = 0.0) -> np.ndarray:
    """One tangential smoothing pass (see the module docstring).

    Each vertex moves by β t_i, t_i the tangential part of its weighted umbrella vector
    u_i = Σ_j w_ij (X_j - X_i) / deg_i (:func:`edge_weights`; all 1 without length
    equalisation), plus the second-order normal correction (a_i·n_i)(β|t_i|/ℓ_i)² n_i that
    keeps it on a surface of mean curvature H ≈ -2 a_i·n_i/ℓ_i² (a_i the unweighted umbrella
    vector, ℓ_i² the mean squared length of its edges): a move of length s along a surface
    drops by H s²/2. On 6-node triangles the vertices then go to the nearest point of the
    curved surface, and each edge node, moved with its edge's midpoint and by -β times its
    tangential offset from it (its normal offset kept), to the surface point nearest that
    (:func:`_onto_curved_surface`).

    Args:
        mesh: topology (the operator's mesh; for Loop the control mesh).
        X: (N, 3) points to move: points on the surface (nodes, Loop's limit vertices; see
            :func:`smooth_surface_points` for an operator's points).
        beta: relaxation fraction in (0, 1].
        length_equalisation: ε in [0, 1), the weight of the spring (0: umbrella).
        length_repulsion: ρ in [0, 1], how far the spring pushes short edges apart (0:
            one-sided; :func:`edge_weights`).
    """
    if not 0.0 < beta <= 1.0:
        raise ValueError(f"smoothing fraction must lie in (0, 1], got {beta}")
    if not 0.0 <= length_equalisation < 1.0:
        raise ValueError(f"length equalisation must lie in [0, 1), got {length_equalisation}")
    if not 0.0 <= length_repulsion <= 1.0:
        raise ValueError(f"length repulsion must lie in [0, 1], got {length_repulsion}")
    X = np.asarray(X, dtype=np.float64)
    corners = np.asarray(mesh.corners)
    e = np.asarray(mesh.topology.edges)
    n = mesh.n_points
    d = X[e[:, 1]] - X[e[:, 0]]
    el2 = (d**2).sum(axis=1)
    w = edge_weights(np.sqrt(el2), equilateral_length(X, corners) if length_equalisation
                     else 1.0, length_equalisation, length_repulsion)
    # per node over its edges: Σ_j (X_j - X_i) (the umbrella, for the curvature),
    # Σ_j w_ij (X_j - X_i) (the move), the edge count and Σ ℓ²
    ends = e.T.ravel()  # each edge at both of its ends, with d signed toward the other
    sd = np.concatenate([d, -d])
    a = scatter_add(ends, sd, n)
    u = scatter_add(ends, np.concatenate([w, w])[:, None] * sd, n)
    cnt = np.bincount(ends, minlength=n).astype(np.float64)
    len2 = scatter_add(ends, np.concatenate([el2, el2]), n)
    verts = cnt > 0
    a[verts] /= cnt[verts, None]
    u[verts] /= cnt[verts, None]
    nv = vertex_normals(X, corners, n)  # the corners' normals (edge nodes handled below)
    an = np.einsum("ij,ij->i", a, nv)
    t = u - np.einsum("ij,ij->i", u, nv)[:, None] * nv
    ell2 = np.where(verts, len2 / np.maximum(cnt, 1), 1.0)
    drop = an * (beta * beta) * (t**2).sum(axis=1) / ell2
    Y = X + beta * t + drop[:, None] * nv
    if mesh.order == 2:
        Y = _onto_curved_surface(mesh, X, Y, nv, beta)
    return Y


def _onto_curved_surface(mesh: SurfaceMesh, X: np.ndarray, Y: np.ndarray, nv: np.ndarray,
                         beta: float) -> np.ndarray:
    """The moved vertices of a 6-node mesh and its edge nodes, placed on the curved surface
    of the unmoved nodes X (:func:`~vesifem.geometry.curved.closest_points`).

    Each vertex goes to the closest point of its move Y (N, 3) among the triangles around it;
    each edge node, moved with its edge's midpoint and by -β times its tangential offset from
    that midpoint (nv (N, 3): the vertex normals), to the closest point of that among the
    triangles around either vertex. The surface then changes by its own interpolation error
    where the nodes move, O(h³), and not where they do not: β → 0 leaves every node where it
    is (a jump of the edge nodes at β = 0 would be an error of the step that no step size
    reduces: the adaptive steps collapsed).
    """
    tri = np.asarray(mesh.triangles)
    stars = vertex_stars(mesh.corners, mesh.n_points)
    Z = np.array(Y, dtype=np.float64)
    v = mesh.vertex_indices()
    Z[v] = closest_points(X, tri, Y[v], stars[v])
    m, i, j = edge_node_parents(tri)
    m, first = np.unique(m, return_index=True)  # a shared edge appears once per triangle
    i, j = i[first], j[first]
    nm = nv[i] + nv[j]
    nm /= np.linalg.norm(nm, axis=1)[:, None]
    o = X[m] - 0.5 * (X[i] + X[j])
    ot = o - np.einsum("ij,ij->i", o, nm)[:, None] * nm
    target = X[m] + 0.5 * (Z[i] + Z[j] - X[i] - X[j]) - beta * ot
    Z[m] = closest_points(X, tri, target, edge_candidates(stars, i, j))
    return Z


def smooth_surface_points(op, X: np.ndarray, beta: float, length_equalisation: float = 0.0,
                          length_repulsion: float = 0.0) -> np.ndarray:
    """One :func:`tangential_smoothing` pass of an operator's surface points.

    The pass moves the points on the surface (:meth:`~vesifem.operators.SurfaceOperator.
    surface_points`) and returns the operator's points whose surface points they are
    (:meth:`~vesifem.operators.SurfaceOperator.fit_control_points`): for the finite elements
    the nodes themselves, for Loop the control points refitted to the moved limit vertices.
    Smoothing Loop's control points instead moves its limit surface in the normal direction
    (an umbrella of the control polygon smooths the limit surface, as a subdivision step
    does): measured on the 642-point v = 0.635 prolate with a twisted, sheared mesh, one pass
    at β = 0.1 changed the bending energy by -2.9e-2 (control points) against 7.5e-5 (limit
    vertices), where the surface's own discretisation error in the energy is 4.1e-3
    (``tests/test_regularize.py``).

    Args:
        op: the operator (:class:`~vesifem.operators.SurfaceOperator`).
        X: (N, 3) its points (nodes or control points).
        beta, length_equalisation, length_repulsion: as :func:`tangential_smoothing`.
    """
    S = tangential_smoothing(op.mesh, op.surface_points(X), beta,
                             length_equalisation=length_equalisation,
                             length_repulsion=length_repulsion)
    return op.fit_control_points(S)


def restore_area_volume(X: np.ndarray, measure, area0: float | None, volume0: float | None,
                        rtol: float = 1e-12, max_iterations: int = 15) -> np.ndarray:
    """The points moved by the smallest displacement that restores the total area (if
    ``area0`` is given) and the enclosed volume (if ``volume0`` is given).

    Newton steps δX = Σ_c λ_c g_c along the gradients g_c of the constraints, with the
    (at most 2 × 2) system (g_c·g_d) λ = r for the residuals r = (A0 - A, V0 - V). With
    approximate gradients (6-node meshes: those of the flat sub-triangles) the iteration
    converges linearly instead of quadratically.

    Args:
        X: (N, 3) points.
        measure: X -> (A, V, ∂A/∂X (N, 3), ∂V/∂X (N, 3)), e.g. an operator's
            :meth:`~vesifem.operators.SurfaceOperator.conserved_measures`.
        area0, volume0: the targets (None: that constraint is not imposed).
        rtol: stop when every relative residual is below it.
        max_iterations: Newton steps at most.
    """
    X = np.array(X, dtype=np.float64)
    for _ in range(max_iterations):
        A, V, gA, gV = measure(X)
        res, grads, scale = [], [], []
        if area0 is not None:
            res.append(area0 - A)
            grads.append(gA)
            scale.append(area0)
        if volume0 is not None:
            res.append(volume0 - V)
            grads.append(gV)
            scale.append(volume0)
        if not res or max(abs(r) / s for r, s in zip(res, scale)) < rtol:
            break
        Gm = np.array([[np.vdot(a, b) for b in grads] for a in grads])
        lam = np.linalg.solve(Gm, np.array(res))
        X = X + sum(lc * g for lc, g in zip(lam, grads))
    return X


def project_area_volume(P: np.ndarray, triangles: np.ndarray, area0: float | None,
                        volume0: float | None, rtol: float = 1e-12,
                        max_iterations: int = 15) -> np.ndarray:
    """:func:`restore_area_volume` of the surface points P (N, 3) on ``triangles`` (T, 3) or
    (T, 6), with their geometric area and volume
    (:func:`~vesifem.geometry.measures.area_volume_with_gradients`)."""
    return restore_area_volume(P, lambda Q: area_volume_with_gradients(Q, triangles), area0,
                               volume0, rtol, max_iterations)
