"""Loop elements: the derived box spline, exact evaluation near extraordinary vertices,
continuity across elements, and the quadrature rules."""

import numpy as np
import pytest

from vesifem.geometry import MeshError, SurfaceMesh, icosphere
from vesifem.loop import limit_matrix, subdivide
from vesifem.loop.patches import (
    _regular_lattice,
    box_spline_coefficients,
    build_elements,
    evaluate_basis,
    monomials,
)
from vesifem.loop.quadrature import subpatch_rule


def flip_edge_mesh():
    """icosphere(2) with one edge flipped (valences 5 and 7 appear), subdivided once so that no
    triangle touches two extraordinary vertices."""
    m = icosphere(2)
    tri = np.array(m.triangles)
    val = m.topology.valence
    for e, (a, b) in enumerate(m.topology.edges):
        t0, t1 = m.topology.edge_tris[e]
        c = next(v for v in tri[t0] if v not in (a, b))
        d = next(v for v in tri[t1] if v not in (a, b))
        if max(val[[a, b, c, d]]) == 6 and min(val[[a, b, c, d]]) == 6:
            break
    # triangle t0 contains a->b in its orientation or b->a; rebuild both consistently
    r0 = list(tri[t0])
    i = r0.index(a)
    if r0[(i + 1) % 3] != b:
        a, b = b, a
    # t0 = (a, b, c), t1 = (b, a, d)  ->  (c, a, d), (d, b, c)
    tri[t0] = [c, a, d]
    tri[t1] = [d, b, c]
    flipped = SurfaceMesh(m.points, tri)
    assert sorted(set(flipped.topology.valence.tolist())) == [5, 6, 7]
    return subdivide(flipped)


@pytest.fixture(scope="module")
def meshes():
    tet = SurfaceMesh(np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]),
                      np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]))
    octa = SurfaceMesh(np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1],
                                 [0, 0, -1]]),
                       np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5],
                                 [1, 2, 5], [3, 1, 5], [0, 3, 5]]))
    return {3: subdivide(tet, 2), 4: subdivide(octa, 2), 5: icosphere(2), 7: flip_edge_mesh()}


def test_box_spline_limit_mask_and_symmetry():
    C = box_spline_coefficients()
    b0 = monomials(0.0, 0.0) @ C.T
    # at a regular vertex the box spline is Loop's limit mask: 1/2 and 1/12 on the ring
    assert np.allclose(b0[:7], [0.5] + [1 / 12] * 6, atol=1e-13)
    assert np.allclose(b0[7:], 0.0, atol=1e-13)
    # the three corners are symmetric: each corner value is 1/2
    for uv in ([1.0, 0.0], [0.0, 1.0]):
        b = monomials(*uv) @ C.T
        assert b.max() == pytest.approx(0.5, abs=1e-13)
    # non-negative quartic box spline
    g = np.random.default_rng(0).random((400, 2))
    g = g[g.sum(1) <= 1]
    assert (monomials(g[:, 0], g[:, 1]) @ C.T >= -1e-13).all()


def test_regular_parametric_linear_precision():
    corners, tri = _regular_lattice()
    from vesifem.loop.patches import _Fans, canonical_patch

    patch = canonical_patch(_Fans(corners), *tri)
    # lattice coordinates (i, j) of the patch points: the centre triangle is (0,0),(1,0),(0,1)
    pts = {}
    radius = 4
    for i in range(-radius, radius + 1):
        for j in range(-radius, radius + 1):
            if abs(i + j) <= radius:
                pts[len(pts)] = (i, j)
    P = np.array([pts[p] for p in patch], dtype=float)
    C = box_spline_coefficients()
    g = np.random.default_rng(1).random((50, 2))
    g = g[g.sum(1) <= 1]
    x = monomials(g[:, 0], g[:, 1]) @ C.T @ P
    assert np.allclose(x, g, atol=1e-12)


@pytest.mark.parametrize("valence", [3, 4, 5, 7])
def test_partition_of_unity_and_derivatives(meshes, valence):
    m = meshes[valence]
    el = build_elements(m)
    val = m.topology.valence
    irr = [e for e in range(el.n_elements)
           if el.irregular[e] >= 0 and val[el.corners[e, 0]] == valence]
    reg = np.flatnonzero(el.irregular < 0)
    assert irr
    rng = np.random.default_rng(valence)
    uv = rng.random((30, 2))
    uv = uv[uv.sum(1) < 1]
    uv = np.vstack([uv, [[1e-5, 2e-5], [3e-9, 1e-9]]])  # deep in the corner recursion
    for e in [irr[0], int(reg[0])]:
        B = evaluate_basis(el, e, uv)
        n = el.patch_size[e]
        assert np.allclose(B[:, 0, :n].sum(axis=1), 1.0, atol=1e-12)
        # derivative sums vanish relative to the size of the terms (which grow like 2^level
        # deep in the corner recursion)
        scale = np.abs(B[:, 1:3, :n]).sum(axis=2)
        assert (np.abs(B[:, 1:3, :n].sum(axis=2)) <= 1e-10 * scale + 1e-12).all()
        # finite-difference check of first and second derivatives
        h = 1e-6
        for u, v in uv[:4]:
            b = evaluate_basis(el, e, [[u + h, v], [u - h, v], [u, v + h], [u, v - h], [u, v]])
            assert np.allclose((b[0, 0] - b[1, 0]) / (2 * h), b[4, 1], atol=1e-6)
            assert np.allclose((b[2, 0] - b[3, 0]) / (2 * h), b[4, 2], atol=1e-6)
            assert np.allclose((b[0, 1] - b[1, 1]) / (2 * h), b[4, 3], atol=1e-4)
            assert np.allclose((b[2, 1] - b[3, 1]) / (2 * h), b[4, 4], atol=1e-4)
            assert np.allclose((b[2, 2] - b[3, 2]) / (2 * h), b[4, 5], atol=1e-4)


@pytest.mark.parametrize("valence", [3, 4, 5, 7])
def test_affine_invariance_and_limit_positions(meshes, valence):
    """Extraordinary patches: the surface of affinely mapped control points is the affine map
    of the surface, and element corners reproduce Loop's limit positions (limit mask)."""
    m = meshes[valence]
    el = build_elements(m)
    rng = np.random.default_rng(2)
    X = np.asarray(m.points) + 0.05 * rng.normal(size=(m.n_points, 3))
    A = rng.normal(size=(3, 3))
    t = rng.normal(size=3)
    LX = limit_matrix(m) @ X
    uv = np.array([[0.2, 0.3], [0.01, 0.02], [0.6, 0.1]])
    for e in np.flatnonzero(el.irregular >= 0)[:5]:
        n = el.patch_size[e]
        P = X[el.patch[e, :n]]
        B = evaluate_basis(el, int(e), uv)[:, 0, :n]
        assert np.allclose(B @ (P @ A.T + t), (B @ P) @ A.T + t, atol=1e-12)
        c = evaluate_basis(el, int(e), [[1e-13, 1e-13]])[0, 0, :n] @ P
        assert np.allclose(c, LX[el.corners[e, 0]], atol=1e-10)


def test_evaluation_agrees_with_subdivision(meshes):
    """x(u, v) on an irregular element equals the subdivided control mesh's surface at the
    same point: evaluation is exact, not an approximation that drops the extraordinary
    vertex."""
    m = meshes[5]
    rng = np.random.default_rng(3)
    X = np.asarray(m.points) * (1 + 0.1 * rng.random((m.n_points, 1)))
    mx = m.with_points(X)
    fine = subdivide(mx)
    el, elf = build_elements(mx), build_elements(fine)
    # children of triangle t are rows 4t..4t+3 of the subdivided mesh (split_triangles order)
    from vesifem.loop.patches import CHILD_CORNERS

    Xf = np.asarray(fine.points)
    checked = 0
    for e in np.flatnonzero(el.irregular >= 0)[:6]:
        t = el.triangle_of_element[e]
        tri = list(m.triangles[t])
        shift = tri.index(el.corners[e, 0])  # element corners are the triangle rotated
        for j in (1, 2, 3):
            child = 4 * t + [0, 1, 2, 3][j]
            # child corners in the *triangle's* parameters
            cc = CHILD_CORNERS[j]
            xi_child = np.array([0.3, 0.25])
            xi_tri = cc[0] + xi_child[0] * (cc[1] - cc[0]) + xi_child[1] * (cc[2] - cc[0])
            # triangle coordinates -> element coordinates (cyclic rotation by `shift`)
            bary = np.array([1 - xi_tri.sum(), *xi_tri])
            be = np.roll(bary, -shift)
            n = el.patch_size[e]
            x_coarse = evaluate_basis(el, int(e), [be[1:]])[0, 0, :n] @ X[el.patch[e, :n]]
            # the child element on the fine mesh, in its own rotation
            ef = child
            ftri = list(fine.triangles[child])
            fs = ftri.index(elf.corners[ef, 0])
            fb = np.roll(np.array([1 - xi_child.sum(), *xi_child]), -fs)
            nf = elf.patch_size[ef]
            x_fine = evaluate_basis(elf, ef, [fb[1:]])[0, 0, :nf] @ Xf[elf.patch[ef, :nf]]
            assert np.allclose(x_coarse, x_fine, atol=1e-12)
            checked += 1
    assert checked == 18


@pytest.mark.parametrize("valence", [5, 7])
def test_c1_continuity_across_edges(meshes, valence):
    m = meshes[valence]
    el = build_elements(m)
    rng = np.random.default_rng(4)
    X = np.asarray(m.points) + 0.03 * rng.normal(size=(m.n_points, 3))
    corners = el.corners
    # element-local parameter of a point on edge (p, q) at fraction s from p
    def on_edge(e, p, q, s):
        c = list(corners[e])
        bary = np.zeros(3)
        bary[c.index(p)] = 1 - s
        bary[c.index(q)] = s
        return bary[1:]
    worst_pos, worst_n = 0.0, 0.0
    topo = m.topology
    irr_elems = set(np.flatnonzero(el.irregular >= 0).tolist())
    edges = [k for k in range(len(topo.edges))
             if set(topo.edge_tris[k]) & irr_elems][:40] + list(range(20))
    for k in edges:
        p, q = topo.edges[k]
        e0, e1 = topo.edge_tris[k]
        for s in (0.13, 0.5, 0.91):
            res = []
            for e in (e0, e1):
                n = el.patch_size[e]
                B = evaluate_basis(el, int(e), [on_edge(e, p, q, s)])[0][:, :n]
                P = X[el.patch[e, :n]]
                x, xu, xv = B[0] @ P, B[1] @ P, B[2] @ P
                nn = np.cross(xu, xv)
                res.append((x, nn / np.linalg.norm(nn)))
            worst_pos = max(worst_pos, np.abs(res[0][0] - res[1][0]).max())
            worst_n = max(worst_n, np.abs(res[0][1] - res[1][1]).max())
    assert worst_pos < 1e-12
    assert worst_n < 1e-10


def test_two_extraordinary_vertices_refused():
    with pytest.raises(MeshError, match="subdivide the control mesh once"):
        build_elements(icosphere(0))


def test_quadrature_rule_orders():
    """basix's rule of degree d integrates degree-d monomials exactly on the reference
    triangle, and so does the sub-patch rule (a composite of exact rules)."""
    from math import factorial

    from vesifem.geometry.reference import triangle_quadrature

    for d in (4, 6, 8):
        for rule in (triangle_quadrature(d), subpatch_rule(d, 4)):
            pts, w = rule
            assert w.sum() == pytest.approx(0.5, abs=1e-14)
            for p in range(d + 1):
                for q in range(d + 1 - p):
                    exact = factorial(p) * factorial(q) / factorial(p + q + 2)
                    assert (w * pts[:, 0] ** p * pts[:, 1] ** q).sum() == pytest.approx(
                        exact, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("valence", [3, 4, 5, 7])
def test_tangent_masks_span_the_limit_tangent_plane(meshes, valence):
    """The tangents of :func:`tangent_aspect` (cos/sin first harmonic of the control ring)
    span the limit surface's tangent plane at the vertex: the exact evaluation's normal
    x_u × x_v next to the extraordinary vertex and at a regular element's corner is parallel
    to t1 × t2 on randomly perturbed control points. Next to the vertex (u + v = 3e-12, the
    k = 38th level of the corner recursion) the normal's deviation from the limit normal
    decays like (μ/λ)^k, λ = 3/8 + cos(2π/n)/4 the subdominant eigenvalue of the local
    subdivision matrix and μ the next one (3/8 + cos(4π/n)/4, or 1/8): μ/λ ≤ 0.61 for
    n = 3 … 7, so the bound is 10 · 0.61^38 ≈ 7e-8."""
    from vesifem.loop.patches import _Fans

    m = meshes[valence]
    el = build_elements(m)
    X = np.asarray(m.points) * (1 + 0.1 * np.random.default_rng(4).random((m.n_points, 1)))
    fans = _Fans(np.asarray(m.triangles))
    val = m.topology.valence
    irr = [e for e in range(el.n_elements)
           if el.irregular[e] >= 0 and val[el.corners[e, 0]] == valence][:3]
    reg = [int(e) for e in np.flatnonzero(el.irregular < 0)[:3]]
    assert irr and reg
    bound = 10 * 0.61 ** 38
    for e, uv in [(e, [1e-12, 2e-12]) for e in irr] + [(e, [0.0, 0.0]) for e in reg]:
        n = el.patch_size[e]
        B = evaluate_basis(el, e, [uv])[0]
        P = X[el.patch[e, :n]]
        normal = np.cross(B[1, :n] @ P, B[2, :n] @ P)
        v, first = (int(i) for i in el.corners[e, :2])
        ring = X[fans.ring(v, first)]
        th = 2 * np.pi * np.arange(ring.shape[0]) / ring.shape[0]
        masks = np.cross(np.cos(th) @ ring, np.sin(th) @ ring)
        s = np.linalg.norm(np.cross(normal, masks)) / (np.linalg.norm(normal)
                                                        * np.linalg.norm(masks))
        assert s < bound, (valence, e, s)


def test_tangent_aspect_is_the_condition_of_the_ring_map():
    """On the regular icosahedron every ring is a regular pentagon (aspect 1); stretched by s
    along x, the four vertices whose tangent plane contains the x axis (x = 0) get exactly s,
    the others less; a ring folded onto a line has no tangent plane (∞)."""
    from vesifem.loop import subdivision_sphere, tangent_aspect

    m = subdivision_sphere(0)
    P, T = np.asarray(m.points), np.asarray(m.triangles)
    assert np.allclose(tangent_aspect(P, T), 1.0, atol=1e-12)
    s = 3.0
    a = tangent_aspect(P * [s, 1.0, 1.0], T)
    on_axis = np.abs(P[:, 0]) < 1e-12
    assert on_axis.sum() == 4
    assert np.allclose(a[on_axis], s, rtol=1e-12)
    assert (a[~on_axis] < s).all() and (a[~on_axis] > 1.0).all()
    Q = P.copy()
    Q[:, 1] = 0.0
    Q[:, 2] = 0.0  # every point on the x axis: all tangents parallel
    assert np.isinf(tangent_aspect(Q, T)).all() or (tangent_aspect(Q, T) > 1e12).all()
