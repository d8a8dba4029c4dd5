"""Tangential mesh regularisation and the area/volume projection leave the shape unchanged beyond
discretisation error."""

import numpy as np
import pytest

from vesifem.analysis.bending import ellipsoid_meshes
from vesifem.dynamics.regularize import (
    edge_weights,
    equilateral_length,
    project_area_volume,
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


def test_p2_regularisation_is_refused():
    """On 6-node meshes the umbrella smoothing moves vertices at the accuracy of the (coarse)
    vertex mesh, far above the P2 geometric error (measured: 0.3 % in area after 10 passes on
    642 nodes, where P2 itself is at 1e-5), so scenes refuse it."""
    from vesifem.dynamics.scene import Scene, SceneError

    with pytest.raises(SceneError, match="regularize"):
        Scene.from_dict({"model": {"operator": "fem-p2", "regularize": 1.0}})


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


def _edge_energy(X, edges, rest, eps):
    """Σ_e [(1 - ε) ℓ²/2 + ε max(ℓ - L0, 0)²/2], the energy of the regularize docstring."""
    ln = np.linalg.norm(X[edges[:, 1]] - X[edges[:, 0]], axis=1)
    return float(((1 - eps) * ln**2 / 2 + eps * np.maximum(ln - rest, 0.0) ** 2 / 2).sum())


def test_edge_weights_are_the_gradient_of_the_edge_energy(rng):
    """w_e (X_j - X_i) summed over the edges at i is -∂E/∂X_i for the one-sided spring energy
    (central differences, O(h²)); ε = 0 is the umbrella (every weight 1); weights in [0, 1]."""
    m = ellipsoid_meshes([0.85, 0.85, 1.9], 2)
    X = np.asarray(m.points) + 0.01 * rng.normal(size=(m.n_points, 3))
    e = np.asarray(m.topology.edges)
    rest, eps = equilateral_length(X, np.asarray(m.corners)), 0.9
    d = X[e[:, 1]] - X[e[:, 0]]
    w = edge_weights(np.linalg.norm(d, axis=1), rest, eps)
    assert w.min() >= 1 - eps and w.max() <= 1.0
    assert 0 < (w > 1 - eps).sum() < w.size  # both branches of the spring are exercised
    force = np.zeros_like(X)
    np.add.at(force, e[:, 0], w[:, None] * d)
    np.add.at(force, e[:, 1], -w[:, None] * d)
    h = 1e-6
    for i, k in ((0, 0), (7, 1), (100, 2)):
        Xp, Xm = X.copy(), X.copy()
        Xp[i, k] += h
        Xm[i, k] -= h
        grad = (_edge_energy(Xp, e, rest, eps) - _edge_energy(Xm, e, rest, eps)) / (2 * h)
        assert -grad == pytest.approx(force[i, k], rel=1e-6, abs=1e-9)
    assert np.array_equal(edge_weights(np.linalg.norm(d, axis=1), rest, 0.0), np.ones(e.shape[0]))


@pytest.mark.parametrize("axes", [[0.85, 0.85, 1.9], [1.5, 0.45, 1.5]], ids=["prolate", "oblate"])
def test_length_equalisation_lowers_the_edge_ratio_and_keeps_the_shape(axes):
    """The umbrella's own fixed point on a spheroid keeps long and short edges apart (on the
    prolate the ratio grows from 3.0 to 4.7 in 400 passes); the one-sided spring (ε = 0.9)
    settles at a lower edge-length ratio (2.8 on the prolate), with every angle above the
    issue's 15° floor, and changes the shape by less than the discretisation error of the
    next coarser mesh of the family."""
    axes = np.asarray(axes)
    m = ellipsoid_meshes(axes, 3)
    P = np.asarray(m.points)
    corners = np.asarray(m.corners)
    exact = measures(P, m.triangles)
    m2 = ellipsoid_meshes(axes, 2)
    coarse = measures(np.asarray(m2.points), m2.triangles)
    disc = max(abs(coarse.area - exact.area), abs(coarse.volume - exact.volume))
    U, R = P, P
    for _ in range(400):
        U = tangential_smoothing(m, U, 0.5)
        R = tangential_smoothing(m, R, 0.5, length_equalisation=0.9)
    qu, qr = mesh_quality(U, corners), mesh_quality(R, corners)
    assert qr[1] < qu[1], (qu, qr)
    assert qr[1] < mesh_quality(P, corners)[1], qr
    assert qr[0] >= 15.0, qr
    good = measures(R, m.triangles)
    assert abs(good.area - exact.area) < disc
    assert abs(good.volume - exact.volume) < disc
    r = np.sqrt(((R / axes) ** 2).sum(axis=1))
    assert np.abs(r - 1).max() < 0.02


@pytest.mark.parametrize("value", [-0.1, 1.0])
def test_length_equalisation_out_of_range_is_refused(value):
    """ε = 1 would drop the umbrella part (the weights of edges shorter than L0 vanish)."""
    from vesifem.dynamics.scene import Scene, SceneError

    with pytest.raises(SceneError, match="length_equalisation"):
        Scene.from_dict({"model": {"operator": "fem-p1-lumped", "length_equalisation": value}})
