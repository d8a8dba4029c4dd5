"""Tangential mesh regularisation and the area/volume projection leave the shape unchanged beyond
discretisation error."""

import numpy as np
import pytest

from vesifem.analysis.bending import ellipsoid_meshes
from vesifem.dynamics.regularize import (
    edge_weights,
    project_area_volume,
    smooth_surface_points,
    tangential_smoothing,
    vertex_normals,
)
from vesifem.dynamics.run import mesh_quality
from vesifem.geometry import measures, project_to_ellipsoid


@pytest.mark.parametrize("order", [1])
def test_smoothing_improves_quality_and_keeps_shape(order, rng):
    axes = np.array([1.5, 0.45, 1.5])
    m = ellipsoid_meshes(axes, 3 - (order == 2), order)
    P = np.asarray(m.points)
    exact = measures(P, m.triangles)
    # distort tangentially, then put the nodes back on the ellipsoid: same shape, bad mesh
    n = vertex_normals(P, np.asarray(m.triangles), m.n_points)
    d = 0.3 * 0.1 * rng.normal(size=P.shape)
    d -= np.einsum("ij,ij->i", d, n)[:, None] * n
    Q = project_to_ellipsoid(P + d, axes)
    bad = measures(Q, m.triangles)
    q0 = mesh_quality(Q, np.asarray(m.corners))
    R = Q
    for _ in range(10):
        R = tangential_smoothing(m, R, 0.5)
    q1 = mesh_quality(R, np.asarray(m.corners))
    good = measures(R, m.triangles)
    assert q1[0] > q0[0] + 5  # minimum angle (degrees) improves
    assert q1[1] < q0[1]  # edge-length ratio improves
    # the shape is unchanged to the discretisation error of the mesh itself (the distorted
    # and the original mesh differ from the exact ellipsoid by this much)
    disc = max(abs(bad.area - exact.area), abs(bad.volume - exact.volume))
    assert abs(good.area - bad.area) < 3 * disc + 1e-3 * exact.area
    assert abs(good.volume - bad.volume) < 3 * disc + 1e-3 * exact.volume
    assert abs(good.beta - bad.beta) < 0.01 * abs(exact.beta)
    # nodes stay near the surface: radial distance to the ellipsoid
    r = np.sqrt(((R / axes) ** 2).sum(axis=1))
    assert np.abs(r - 1).max() < 0.02


@pytest.mark.parametrize("order", [1, 2])
def test_area_volume_projection(order, rng):
    """The projection restores A and V to 1e-12 with a displacement of the size of the drift
    (the smallest one: along the constraint gradients), on flat and on 6-node meshes; with
    one target it leaves the other quantity free."""
    m = ellipsoid_meshes([1.2, 1.0, 0.8], 3 - (order == 2), order)
    P = np.asarray(m.points)
    s0 = measures(P, m.triangles)
    Q = P * np.array([0.99, 1.01, 0.995]) + 1e-3 * rng.normal(size=P.shape)
    R = project_area_volume(Q, m.triangles, s0.area, s0.volume)
    s = measures(R, m.triangles)
    assert s.area == pytest.approx(s0.area, rel=1e-12)
    assert s.volume == pytest.approx(s0.volume, rel=1e-12)
    drift = max(abs(measures(Q, m.triangles).area / s0.area - 1),
                abs(measures(Q, m.triangles).volume / s0.volume - 1))
    assert np.linalg.norm(R - Q, axis=1).max() < 3 * drift
    Rv = project_area_volume(Q, m.triangles, None, s0.volume)
    assert measures(Rv, m.triangles).volume == pytest.approx(s0.volume, rel=1e-12)
    assert measures(Rv, m.triangles).area != pytest.approx(s0.area, rel=1e-6)


def _distorted_curved_mesh(axes, level, rng, amplitude=0.2):
    """The 6-node mesh of the ellipsoid ``axes`` with its vertices moved tangentially by
    ``amplitude`` times the mesh size (random, then put back on the ellipsoid) and its edge
    nodes on the ellipsoid at the points nearest their edges' midpoints: a curved mesh of the
    exact surface with poor triangles. Returns (mesh, points)."""
    from vesifem.geometry.mesh import edge_node_parents

    m = ellipsoid_meshes(axes, level, 2)
    P = np.asarray(m.points)
    v = m.vertex_indices()
    h = np.sqrt(measures(P, m.triangles).area / len(v))
    n = vertex_normals(P, np.asarray(m.triangles), m.n_points)
    d = np.zeros_like(P)
    d[v] = amplitude * h * rng.normal(size=(len(v), 3))
    d -= np.einsum("ij,ij->i", d, n)[:, None] * n
    Q = project_to_ellipsoid(P + d, axes)
    e, i, j = edge_node_parents(m.triangles)
    Q[e] = project_to_ellipsoid(0.5 * (Q[i] + Q[j]), axes)
    return m, Q


def _ellipsoid_distance(X, axes):
    """Largest |r - 1| of the points X (K, 3), r the ellipsoidal radius |X / axes|."""
    return float(np.abs(np.sqrt(((X / axes) ** 2).sum(axis=1)) - 1.0).max())


def _interpolation_error(points, triangles, axes, rng, samples=10):
    """Largest ellipsoidal distance of the curved surface at random points of each triangle:
    the surface's own interpolation error of the ellipsoid."""
    from vesifem.geometry.reference import lagrange_basis

    tri = np.asarray(triangles)
    rs = rng.random((len(tri) * samples, 2))
    out = rs.sum(axis=1) > 1
    rs[out] = 1.0 - rs[out]
    N, _ = lagrange_basis(2, rs)
    x = np.einsum("kn,knd->kd", N, points[np.repeat(tri, samples, axis=0)])
    return _ellipsoid_distance(x, axes)


@pytest.mark.parametrize("axes", [(1.5, 0.45, 1.5), (0.8, 0.8, 1.9)], ids=["oblate", "prolate"])
def test_curved_smoothing_moves_the_nodes_along_the_curved_surface(axes):
    """On 6-node meshes the smoothing puts the moved nodes back on the curved surface, so
    after a fixed number of passes (10 at β = 0.5, from a mesh distorted by 0.2 h) the
    nodes are off the exact ellipsoid by an error of the order of the P2 interpolation,
    O(h³): fitted order over 642 and 2562 nodes >= 2.5, and at 2562 nodes at most one
    interpolation error of the distorted surface per pass (each pass samples the surface it
    starts from). Measured: orders 3.7 (oblate) and 2.7 (prolate), 4.2e-4 and 1.8e-4 at
    2562 nodes; before (the vertices moved at the vertex mesh's accuracy, the scenes
    refused it) orders 1.3 and 1.7, 2.4e-2 and 9.0e-3."""
    axes = np.asarray(axes)
    rng = np.random.default_rng(1)
    hs, errors = [], []
    for level in (2, 3):
        m, Q = _distorted_curved_mesh(axes, level, rng)
        R = Q
        for _ in range(10):
            R = tangential_smoothing(m, R, 0.5)
        hs.append(np.sqrt(measures(Q, m.triangles).area / len(m.vertex_indices())))
        errors.append(_ellipsoid_distance(R, axes))
        q0, q1 = mesh_quality(Q, np.asarray(m.corners)), mesh_quality(R, np.asarray(m.corners))
        assert q1[0] > q0[0] + 5 and q1[1] < q0[1], (q0, q1)
    order = np.log(errors[0] / errors[1]) / np.log(hs[0] / hs[1])
    assert order >= 2.5, (order, errors)
    assert errors[1] <= 10 * _interpolation_error(Q, m.triangles, axes, rng), errors


def test_curved_smoothing_is_continuous_at_no_move():
    """A pass with β → 0 moves no node (in particular no edge node jumps): the smoothing is
    an O(β) change of a step's result. (An edge-node placement that was not was an O(1)
    error of every step, and the adaptive steps of a fem-p2 run collapsed to dt_min.)"""
    axes = np.array([0.8, 0.8, 1.9])
    m, Q = _distorted_curved_mesh(axes, 2, np.random.default_rng(2))
    h = np.sqrt(measures(Q, m.triangles).area / len(m.vertex_indices()))
    moves = [np.abs(tangential_smoothing(m, Q, b) - Q).max() for b in (1e-4, 1e-6)]
    assert moves[1] < 1e-5 * h and moves[1] < 0.02 * moves[0], moves
@pytest.mark.parametrize("name", ["fem-p1-lumped", "loop"])
def test_conserved_measures_are_the_triangles_and_their_exact_gradients(name):
    """The area and volume that a run conserves (one definition for the solve, the
    restoration and the monitor): those of the flat triangles through the surface points, with
    gradients with respect to the operator's points (Loop: control points, through the limit
    matrix) that match central differences to O(ε²)."""
    from vesifem.geometry import area_volume
    from vesifem.loop import subdivision_sphere
    from vesifem.operators import make_operator

    m = subdivision_sphere(2)
    m = m.with_points(np.asarray(m.points) * [1.3, 1.0, 0.7])
    op = make_operator(name, m)
    X = op.fit_control_points(np.asarray(m.points))
    A, V, gA, gV = op.conserved_measures(X)
    assert (A, V) == pytest.approx(area_volume(op.surface_points(X), m.triangles), rel=1e-14)
    d = np.random.default_rng(3).normal(size=X.shape)
    d /= np.linalg.norm(d)  # a unit direction: the O(ε²) term of the cubic volume stays small
    eps = 1e-5
    Ap, Vp = op.conserved_measures(X + eps * d)[:2]
    Am, Vm = op.conserved_measures(X - eps * d)[:2]
    assert (Ap - Am) / (2 * eps) == pytest.approx(np.vdot(gA, d), rel=1e-8)
    assert (Vp - Vm) / (2 * eps) == pytest.approx(np.vdot(gV, d), rel=1e-8)


def _edge_energy(X, edges, rest, eps, rho):
    """Σ_e [(1 - ε) ℓ²/2 + ε ψ(ℓ)], the energy of the regularize docstring: ψ the spring
    (ℓ - L0)²/2 down to ℓ_c = L0/(1 + ρ), continued below with ψ' = -ρℓ (ρ = 0:
    max(ℓ - L0, 0)²/2)."""
    ln = np.linalg.norm(X[edges[:, 1]] - X[edges[:, 0]], axis=1)
    lc = rest / (1 + rho)
    psi = np.where(ln >= lc, (ln - rest) ** 2 / 2, (lc - rest) ** 2 / 2 - rho * (ln**2 - lc**2) / 2)
    return float(((1 - eps) * ln**2 / 2 + eps * psi).sum())


@pytest.mark.parametrize("rho", [0.0, 0.5, 1.0], ids=["one-sided", "half", "two-sided"])
def test_edge_weights_are_the_gradient_of_the_edge_energy(rng, rho):
    """w_e (X_j - X_i) summed over the edges at i is -∂E/∂X_i for the spring energy with
    repulsion ρ (central differences, O(h²)), every branch of the spring exercised (rest
    lengths chosen for it); ε = 0 is the umbrella (every weight 1); weights in
    [1 - ε(1 + ρ), 1]."""
    m = ellipsoid_meshes([0.85, 0.85, 1.9], 2)
    X = np.asarray(m.points) + 0.01 * rng.normal(size=(m.n_points, 3))
    e = np.asarray(m.topology.edges)
    d = X[e[:, 1]] - X[e[:, 0]]
    ln = np.linalg.norm(d, axis=1)
    # a rest length with edges above L0 and, for ρ > 0, below L0/(1 + ρ) (the three branches)
    eps = 0.9
    rest = 0.9 * ln.max() if rho > 0 else float(np.median(ln))
    assert (ln > rest).any() and (ln < rest / (1 + rho)).any()
    w = edge_weights(ln, rest, eps, rho)
    assert w.min() >= 1 - eps * (1 + rho) - 1e-15 and w.max() <= 1.0
    assert np.isclose(w.min(), 1 - eps * (1 + rho))  # the repulsive branch's bound is reached
    force = np.zeros_like(X)
    np.add.at(force, e[:, 0], w[:, None] * d)
    np.add.at(force, e[:, 1], -w[:, None] * d)
    h = 1e-6
    grad = np.zeros_like(X)
    for i in range(X.shape[0]):
        for k in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[i, k] += h
            Xm[i, k] -= h
            grad[i, k] = (_edge_energy(Xp, e, rest, eps, rho)
                          - _edge_energy(Xm, e, rest, eps, rho)) / (2 * h)
    assert np.abs(-grad - force).max() < 1e-6 * np.abs(force).max()
    assert np.array_equal(edge_weights(np.linalg.norm(d, axis=1), rest, 0.0), np.ones(e.shape[0]))


@pytest.mark.parametrize("axes", [[0.85, 0.85, 1.9], [1.5, 0.45, 1.5]], ids=["prolate", "oblate"])
def test_length_equalisation_lowers_the_edge_ratio_and_keeps_the_shape(axes):
    """The umbrella's own fixed point on a spheroid keeps long and short edges apart (on the
    prolate the ratio grows from 3.0 to 4.7 in 400 passes); the one-sided spring (ε = 0.9,
    ρ = 0) settles at a lower edge-length ratio (2.8 on the prolate) and the two-sided one
    (ρ = 1) lower still (measured 2.1 prolate, 1.7 oblate, against 2.8 and 2.0), with every
    angle above the issue's 15° floor, and both change the shape by less than the
    discretisation error of the next coarser mesh of the family."""
    axes = np.asarray(axes)
    m = ellipsoid_meshes(axes, 3)
    P = np.asarray(m.points)
    corners = np.asarray(m.corners)
    exact = measures(P, m.triangles)
    m2 = ellipsoid_meshes(axes, 2)
    coarse = measures(np.asarray(m2.points), m2.triangles)
    disc = max(abs(coarse.area - exact.area), abs(coarse.volume - exact.volume))
    U, R, S = P, P, P
    for _ in range(400):
        U = tangential_smoothing(m, U, 0.5)
        R = tangential_smoothing(m, R, 0.5, length_equalisation=0.9)
        S = tangential_smoothing(m, S, 0.5, length_equalisation=0.9, length_repulsion=1.0)
    qu, qr, qs = mesh_quality(U, corners), mesh_quality(R, corners), mesh_quality(S, corners)
    assert qs[1] < qr[1] < qu[1], (qu, qr, qs)
    assert qr[1] < mesh_quality(P, corners)[1], qr
    assert min(qr[0], qs[0]) >= 15.0, (qr, qs)
    for Y in (R, S):
        good = measures(Y, m.triangles)
        assert abs(good.area - exact.area) < disc
        assert abs(good.volume - exact.volume) < disc
        r = np.sqrt(((Y / axes) ** 2).sum(axis=1))
        assert np.abs(r - 1).max() < 0.02


@pytest.mark.parametrize("value", [-0.1, 1.0])
def test_length_equalisation_out_of_range_is_refused(value):
    """ε = 1 would drop the umbrella part (the weights of edges shorter than L0 vanish)."""
    from vesifem.dynamics.scene import Scene, SceneError

    with pytest.raises(SceneError, match="length_equalisation"):
        Scene.from_dict({"model": {"operator": "fem-p1-lumped", "length_equalisation": value}})


@pytest.mark.parametrize("value", [-0.1, 1.5])
def test_length_repulsion_out_of_range_is_refused(value):
    """ρ > 1 would let weights fall below -1 (the β ≤ 1/2 bound assumes |w| ≤ 1)."""
    from vesifem.dynamics.scene import Scene, SceneError

    with pytest.raises(SceneError, match="length_repulsion"):
        Scene.from_dict({"model": {"operator": "fem-p1-lumped", "length_repulsion": value}})
    m = ellipsoid_meshes([1.0, 1.0, 1.0], 1)
    with pytest.raises(ValueError, match="length repulsion"):
        tangential_smoothing(m, np.asarray(m.points), 0.5, length_equalisation=0.5,
                             length_repulsion=value)


def _fitted_ellipsoid_residual(P: np.ndarray) -> float:
    """Largest |Σ c_i x_i² - 1| over the points (M, 3), c fitted by least squares: 0 for
    points on one axis-aligned ellipsoid about the origin."""
    A = P**2
    c = np.linalg.lstsq(A, np.ones(len(P)), rcond=None)[0]
    return float(np.abs(A @ c - 1.0).max())


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("kind", ["prolate", "oblate"])
def test_the_initial_spheroid_mesh_is_smoothed_on_the_exact_spheroid(kind, order):
    """``[shape] smoothing_passes``: the icosahedral mesh mapped onto the v = 0.635 prolate
    violates the mesh-quality issue's bounds before any step (smallest angle below 15°, edge
    ratio above 5); after the flips and the spring on the exact spheroid it starts where the
    issue says the relaxed meshes should (≥ 20°, ratio ≤ 5), every node (edge nodes
    included) still on one spheroid and the discrete reduced volume still v."""
    from vesifem.dynamics.prepare import spheroid_mesh

    v = 0.635
    plain = spheroid_mesh(v, kind, 3, order)
    smooth = spheroid_mesh(v, kind, 3, order, smoothing_passes=200)
    q0 = mesh_quality(np.asarray(plain.points), np.asarray(plain.corners))
    q1 = mesh_quality(np.asarray(smooth.points), np.asarray(smooth.corners))
    if kind == "prolate":
        assert q0[0] < 15.0 and q0[1] > 5.0, q0  # the defect it repairs
    assert q1[0] >= 20.0 and q1[1] <= 5.0, q1
    assert q1[0] > q0[0] and q1[1] < q0[1]
    assert smooth.n_points == plain.n_points and smooth.order == order
    assert _fitted_ellipsoid_residual(np.asarray(smooth.points)) < 1e-10
    assert measures(smooth.points, smooth.triangles).reduced_volume == pytest.approx(v,
                                                                                     abs=1e-9)



def test_loop_smoothing_moves_the_limit_surface_along_itself():
    """Smoothing a Loop surface moves its limit vertices on the limit surface: one pass at
    the scenes' fraction (β = regularize × dt = 2 × 0.05) changes the bending energy by less
    than the limit surface's own discretisation error in the energy (against the exact
    spheroid's, :func:`~vesifem.geometry.spheroid.spheroid_energy`), and keeps the limit
    vertices on the spheroid to within the limit surface's distance from it. (Smoothing the
    control points instead changed the energy by 7× that error and moved the vertices off by
    1.7× that distance: measured, see :func:`smooth_surface_points`.)"""
    import vesifem
    from vesifem.geometry import spheroid_for_reduced_volume
    from vesifem.geometry.spheroid import spheroid_energy
    from vesifem.loop import subdivision_sphere

    axes = spheroid_for_reduced_volume(0.635, "prolate")
    m = subdivision_sphere(3)
    P = np.asarray(m.points) * axes
    # a twist about the axis and a shear along it, then back onto the spheroid: the same
    # shape on a distorted mesh (edge-length ratio 6.7)
    ang = 0.6 * P[:, 2] / axes[2]
    P = np.stack([np.cos(ang) * P[:, 0] - np.sin(ang) * P[:, 1],
                  np.sin(ang) * P[:, 0] + np.cos(ang) * P[:, 1],
                  P[:, 2] + 0.15 * axes[2] * P[:, 0]], axis=1)
    P /= np.sqrt(((P / axes) ** 2).sum(axis=1))[:, None]
    op = vesifem.make_operator("loop", m)
    X = op.fit_control_points(P)
    pos = op.quadrature_points(X)[0]
    off_surface = np.abs(np.sqrt(((pos / axes) ** 2).sum(axis=1)) - 1.0).max()
    e_disc = abs(op.energy(X) - spheroid_energy(axes[0], axes[2]))
    Y = smooth_surface_points(op, X, 0.1)
    S = op.surface_points(Y)
    assert np.abs(S - P).max() > 1e-3  # the vertices did move
    assert abs(op.energy(Y) - op.energy(X)) < e_disc
    assert np.abs(np.sqrt(((S / axes) ** 2).sum(axis=1)) - 1.0).max() < off_surface
