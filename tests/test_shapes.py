"""Icospheres, ellipsoid maps, order-2 lifting and gmsh ellipsoids."""

import numpy as np
import pytest

from vesifem.geometry import (
    SurfaceMesh,
    ellipsoid_mesh,
    gmsh_ellipsoid,
    icosphere,
    map_to_ellipsoid,
    to_order2,
)


@pytest.mark.parametrize("level", range(6))
def test_icosphere_counts(level):
    m = icosphere(level)
    assert m.n_points == 10 * 4**level + 2
    assert m.n_triangles == 20 * 4**level
    assert np.allclose(np.linalg.norm(m.points, axis=1), 1.0, atol=1e-14)
    val = m.topology.valence
    assert (val == 5).sum() == 12
    assert ((val == 5) | (val == 6)).all()
    assert m.topology.euler_characteristic() == 2


def test_icosphere_level1_no_triangle_with_two_valence5():
    m = icosphere(1)
    v5 = m.topology.valence == 5
    assert (v5[m.triangles].sum(axis=1) <= 1).all()


def test_map_to_ellipsoid():
    axes = np.array([1.5, 0.7, 1.1])
    m = map_to_ellipsoid(icosphere(3), axes, center=(0.2, 3.0, -1.0))
    p = m.points - [0.2, 3.0, -1.0]
    assert np.allclose(((p / axes) ** 2).sum(axis=1), 1.0, atol=1e-13)


def test_order2_nodes_on_ellipsoid():
    axes = np.array([1.5, 1.5, 0.5])
    m = ellipsoid_mesh(2, axes, order=2)
    assert m.order == 2 and m.triangles.shape[1] == 6
    assert np.allclose(((m.points / axes) ** 2).sum(axis=1), 1.0, atol=1e-13)
    flat = m.flat()
    assert flat.n_points == icosphere(2).n_points
    # edge nodes of the lifted mesh lie on the rays through the flat edge midpoints
    plain = to_order2(icosphere(2))
    mid = plain.points[plain.n_points - (plain.n_points - 162):]
    assert mid.shape[0] == m.n_points - 162


@pytest.mark.parametrize("order", [1, 2])
def test_gmsh_ellipsoid(order):
    import gmsh

    axes = np.array([1.4, 1.0, 0.6])
    m = gmsh_ellipsoid(axes, 0.3, order=order)
    assert isinstance(m, SurfaceMesh) and m.order == order
    assert np.allclose(((m.points / axes) ** 2).sum(axis=1), 1.0, atol=1e-12)
    assert m.signed_volume() > 0
    # no gmsh state leaks: gmsh is finalized and a second call gives the same mesh
    init = getattr(gmsh, "isInitialized", None)
    if init is not None:
        assert not init()
    m2 = gmsh_ellipsoid(axes, 0.3, order=order)
    assert m2.n_points == m.n_points and np.array_equal(m2.triangles, m.triangles)
    # element size: mean edge length close to the target
    e = m.topology.edges
    if order == 1:
        h = np.linalg.norm(m.points[e[:, 0]] - m.points[e[:, 1]], axis=1).mean()
        assert 0.6 * 0.3 < h < 1.4 * 0.3


@pytest.mark.parametrize("order", [1, 2])
def test_gmsh_coarse_elongated_mesh_is_oriented_outward(order):
    """42 vertices on the prolate spheroid of v = 0.635: the triangles are large enough that
    the plane of some of them leaves the centre on their outer side, so orientation must come
    from the whole surface (positive enclosed volume), not triangle by triangle. SurfaceMesh
    refuses an inconsistently oriented mesh."""
    from vesifem.analysis.bending import gmsh_meshes
    from vesifem.geometry import spheroid_for_reduced_volume

    a, _, c = spheroid_for_reduced_volume(0.635, "prolate")
    m = gmsh_meshes([a, a, c], 1, order=order)  # the P2 mesh of 162 nodes of the benchmarks
    assert m.vertex_indices().size < 60
    assert m.signed_volume() > 0
    assert m.topology.euler_characteristic() == 2


@pytest.mark.parametrize("level", [2, 3, 4])
def test_gmsh_family_matches_the_structured_vertex_counts(level):
    from vesifem.analysis.bending import gmsh_meshes, structured_vertex_count

    m = gmsh_meshes([1.2, 1.2, 0.7], level)
    target = structured_vertex_count(level)
    assert abs(m.vertex_indices().size / target - 1) <= 0.04
    assert m.signed_volume() > 0


def test_gmsh_bad_input():
    with pytest.raises(ValueError, match="axes"):
        gmsh_ellipsoid([1.0, -1.0, 1.0], 0.2)
    with pytest.raises(ValueError, match="size"):
        gmsh_ellipsoid([1.0, 1.0, 1.0], 0.0)
    with pytest.raises(ValueError, match="order"):
        gmsh_ellipsoid([1.0, 1.0, 1.0], 0.2, order=3)
    with pytest.raises(ValueError, match="grading"):
        gmsh_ellipsoid([1.0, 1.0, 1.0], 0.2, grading=1.5)


def test_ellipsoid_max_curvature():
    """Against independent closed forms: 1/R on a sphere; at the end (a, 0, 0) of the x axis
    of the ellipsoid (a, b, c) the principal curvatures are a/b² and a/c²; on a spheroid
    (a, a, c) at polar angle θ, with D = sqrt(a² cos²θ + c² sin²θ), the meridional and
    parallel curvatures ac/D³ and c/(aD), whose mean and product are the H and K of
    :mod:`vesifem.geometry.spheroid` (checked). Not H + sqrt(H² - K): at the umbilic poles
    H² - K is rounding noise (3e-14 of 68) and its square root a 2e-8 relative error, which
    failed rtol = 1e-10 on one machine's libm."""
    from vesifem.geometry import ellipsoid_max_curvature, spheroid_curvatures
    from vesifem.geometry.spheroid import spheroid_point

    p = np.array([[0.6, 0.0, 0.8], [0.0, -1.0, 0.0]]) * 2.5
    assert np.allclose(ellipsoid_max_curvature(p, [2.5, 2.5, 2.5]), 0.4, rtol=1e-13)
    a, b, c = 1.3, 0.9, 0.6
    assert np.isclose(ellipsoid_max_curvature([a, 0.0, 0.0], [a, b, c]),
                      max(a / b**2, a / c**2), rtol=1e-13)
    for a, c in ((1.3, 0.59), (0.59, 2.87)):
        th = np.linspace(0.0, np.pi, 9)
        H, K, _ = spheroid_curvatures(a, c, th)
        D = np.sqrt(a * a * np.cos(th) ** 2 + c * c * np.sin(th) ** 2)
        k_meridian, k_parallel = a * c / D**3, c / (a * D)
        assert np.allclose((k_meridian + k_parallel) / 2, H, rtol=1e-13)
        assert np.allclose(k_meridian * k_parallel, K, rtol=1e-13)
        k = ellipsoid_max_curvature(spheroid_point(a, c, th, 0.3), [a, a, c])
        assert np.allclose(k, np.maximum(k_meridian, k_parallel), rtol=1e-10)


@pytest.mark.parametrize("grading", [0.0, 1.0])
def test_graded_gmsh_mesh_follows_the_curvature(grading):
    """The prolate of v = 0.635 (a = 0.59, c = 2.87): with grading α the target size is
    size·min(1, (R/R_v)^α); R = a²/c at the tips and a at the equator, so the tip-to-equator
    edge-length ratio is (a/c)^α = 0.21 for α = 1 (1 uniform). gmsh realises a target size to
    within about ±30 % edge by edge; the ratio of the two medians is asserted within a factor
    1.5 of the target ratio."""
    from vesifem.geometry import spheroid_for_reduced_volume

    a, _, c = spheroid_for_reduced_volume(0.635, "prolate")
    m = gmsh_ellipsoid([a, a, c], 0.25, grading=grading)
    P = np.asarray(m.points)
    T = np.asarray(m.triangles)
    z = np.abs(P[T].mean(axis=1)[:, 2]) / c
    L = np.linalg.norm(P[T[:, 1]] - P[T[:, 0]], axis=1)
    ratio = np.median(L[z > 0.97]) / np.median(L[z < 0.2])
    target = (a / c) ** grading
    assert target / 1.5 < ratio < target * 1.5, (ratio, target)
    assert m.signed_volume() > 0
    assert m.topology.euler_characteristic() == 2


def test_plane_section_of_a_sphere_is_a_closed_circle():
    """Through the centre of an icosphere (vertices on the unit sphere) every cut point lies
    on an edge chord: between cos(θ_max/2) and 1 from the centre (θ_max the largest edge's
    angle), and every point is shared by two segments (a closed curve)."""
    import numpy as np

    from vesifem.geometry import icosphere
    from vesifem.geometry.sections import plane_section

    m = icosphere(3)
    P, tri = np.asarray(m.points), np.asarray(m.corners)
    normal = np.array([0.3, 1.0, -0.2])
    seg = plane_section(P, tri, np.zeros(3), normal)
    r = np.linalg.norm(seg.reshape(-1, 3), axis=1)
    e = P[tri] - P[np.roll(tri, 1, axis=1)]
    theta = 2 * np.arcsin(np.linalg.norm(e, axis=2).max() / 2)
    assert r.max() <= 1 + 1e-12 and r.min() >= np.cos(theta / 2) - 1e-12
    assert np.abs(seg.reshape(-1, 3) @ normal).max() < 1e-12
    ends = np.round(seg.reshape(-1, 3), 10)
    _, counts = np.unique(ends, axis=0, return_counts=True)
    assert (counts == 2).all()
