"""Boundary integrals: Green's functions, the single layer on spheres (P1, P2, Loop), near and
singular quadrature, and the resistance of a rigid sphere near the wall."""

import numpy as np
import pytest
from conftest import fit_order

from vesifem.bem import BemOptions, BemSurface, WallContactError, single_layer
from vesifem.bem.green import BLAKE, OSEEN, blake, evaluate, green_block, oseen
from vesifem.fem import FemSurface
from vesifem.geometry import icosphere, to_order2


def unit_sphere(level, order):
    m = icosphere(level)
    if order == 2:
        m = to_order2(m, lambda p: p / np.linalg.norm(p, axis=1)[:, None])
    return m


# -- Green's functions ---------------------------------------------------------------------


def test_blake_vanishes_on_wall_and_is_reciprocal(rng):
    for _ in range(20):
        y = rng.normal(size=3)
        y[1] = abs(y[1]) + 0.05
        x = rng.normal(size=3)
        x[1] = 0.0
        assert np.abs(evaluate(blake, x, y)).max() < 1e-14  # no slip at y = 0
        x[1] = abs(rng.normal()) + 0.05
        assert np.allclose(evaluate(blake, x, y), evaluate(blake, y, x).T, atol=1e-13)
        assert np.allclose(evaluate(oseen, x, y), evaluate(oseen, y, x).T, atol=1e-13)


@pytest.mark.parametrize("green", [oseen, blake])
def test_velocity_field_is_divergence_free(green, rng):
    h = 1e-5
    for _ in range(5):
        y = rng.normal(size=3)
        y[1] = abs(y[1]) + 0.3
        x = y + rng.normal(size=3)
        x[1] = abs(x[1]) + 0.1
        div = sum((evaluate(green, x + h * e, y)[i] - evaluate(green, x - h * e, y)[i]) / (2 * h)
                  for i, e in enumerate(np.eye(3)))
        assert np.abs(div).max() < 1e-7 * np.abs(evaluate(green, x, y)).max()


def test_far_field_decay():
    """Free space: |u| ~ 1/r. Above the wall at fixed heights, a force parallel to the wall
    decays like r⁻³ and a normal one like r⁻⁴ (Blake 1971)."""
    y = np.array([0.0, 1.0, 0.0])
    rho = np.array([20.0, 40.0, 80.0, 160.0])
    def slope(green, F):
        u = [np.linalg.norm(evaluate(green, np.array([r, 1.0, 0.3 * r]), y) @ F) for r in rho]
        return fit_order(rho, u)
    assert slope(oseen, [1.0, 0, 0]) == pytest.approx(-1.0, abs=1e-3)
    assert slope(blake, [1.0, 0, 0]) == pytest.approx(-3.0, abs=0.03)
    assert slope(blake, [0, 1.0, 0]) == pytest.approx(-4.0, abs=0.03)


def test_blake_tends_to_oseen_away_from_wall():
    d, hs = [], np.array([10.0, 20.0, 40.0, 80.0])
    for h in hs:
        y = np.array([0.0, h, 0.0])
        x = y + np.array([0.5, 0.3, -0.2])
        d.append(np.abs(evaluate(blake, x, y) - evaluate(oseen, x, y)).max())
    assert fit_order(hs, d) == pytest.approx(-1.0, abs=0.02)  # the image decays like 1/h
    assert d[-1] < 0.02


# -- single layer on a sphere --------------------------------------------------------------


def test_uniform_density_gives_stokes_drag_velocity():
    """A uniform force density f on a sphere of radius a gives the uniform velocity 2af/(3η)
    (Stokes drag F = 6πηaU with F = 4πa² f). P1 (flat, linear) and P2 (curved, quadratic) at
    162, 642, 2562 nodes: measured max errors P1 1.2e-2, 2.8e-3, 7.0e-4 (order 2.0 in h),
    P2 1.3e-3, 5.5e-5, 4.0e-6 (order 4.2); P2 is more accurate at equal node count."""
    f = np.array([0.3, -1.0, 0.5])
    U = 2 * f / 3
    res = {1: [], 2: []}
    for order, levels in ((1, (2, 3, 4)), (2, (1, 2, 3))):
        for level in levels:
            m = unit_sphere(level, order)
            u = single_layer(m).apply(np.tile(f, (m.n_points, 1)))
            res[order].append((m.n_points, np.abs(u - U).max() / np.linalg.norm(U)))
    n1, e1 = np.array(res[1]).T
    n2, e2 = np.array(res[2]).T
    assert np.array_equal(n1, n2)
    h = 1 / np.sqrt(n1)
    assert fit_order(h, e1) > 1.8
    assert fit_order(h, e2) > 3.5
    assert (e2 < e1).all()
    assert e2[-1] < 1e-5


def test_rigid_rotation():
    """f = 3η(Ω × x)/a is the traction of a sphere rotating at Ω: velocity Ω × x. Measured
    relative max errors: P1 2.5e-2, 6.2e-3, 1.5e-3 (order 2.0), P2 1.7e-3, 1.3e-4, 1.0e-5
    (order 3.7) for 162, 642, 2562 nodes."""
    Om = np.array([0.2, 1.0, -0.4])
    for order, levels, p_min, finest in ((1, (2, 3, 4), 1.8, 2e-3), (2, (1, 2, 3), 3.3, 2e-5)):
        h, err = [], []
        for level in levels:
            m = unit_sphere(level, order)
            x = np.asarray(m.points)
            u = single_layer(m).apply(3 * np.cross(Om, x))
            h.append(1 / np.sqrt(m.n_points))
            err.append(np.abs(u - np.cross(Om, x)).max() / np.linalg.norm(Om))
        assert fit_order(h, err) > p_min
        assert err[-1] < finest


@pytest.mark.parametrize("kind, green", [(OSEEN, oseen), (BLAKE, blake)])
def test_block_kernel_equals_the_scalar_green_function(kind, green, rng):
    # the vectorised far-field kernel computes the same tensors (fastmath reassociates: the
    # bound is a few ulps of the largest entry) on a sub-range of the sources
    n = 300
    P = np.empty((4, n))
    P[:3] = rng.normal(size=(3, n))
    P[1] = np.abs(P[1]) + 0.05
    P[3] = rng.random(n)
    x = np.array([0.3, 0.7, -0.2])
    g = np.full((9, 210), np.nan)
    green_block(kind, x, P, 50, 250, g, 10)
    ref = np.array([P[3, k] * evaluate(green, x, P[:3, k]).ravel() for k in range(50, 250)]).T
    assert np.isnan(g[:, :10]).all()  # the columns before the offset are left alone
    assert np.abs(g[:, 10:] - ref).max() <= 1e-13 * np.abs(ref).max()


def test_matrix_and_apply_agree(rng):
    m = unit_sphere(2, 2)
    m = m.with_points(np.asarray(m.points) + [0.0, 1.6, 0.0])
    for wall in (False, True):
        S = single_layer(m, wall=wall, viscosity=2.0)
        f = rng.normal(size=(m.n_points, 3))
        A = S.matrix()
        assert A.shape == (3 * m.n_points, 3 * m.n_points)
        assert np.allclose(A @ f.ravel(), S.apply(f).ravel(), atol=1e-13)


@pytest.mark.parametrize("wall", [False, True])
def test_shared_far_sources_equal_the_same_rule_per_element(wall, rng):
    """Flat P1 triangles evaluate the far field once per edge midpoint, a point the edge's
    two triangles share (BemSurface.far_shared). The same midpoint rule evaluated per
    element (each triangle its own three sources) is the same operator: matrix and applied
    velocities agree to rounding, with one far evaluation per edge instead of one per
    element point, and both modes leave out the near elements' shares alike (the targets of
    a 642-node sphere 0.1 above the wall have elements of both kinds at every distance)."""
    from dataclasses import replace

    from vesifem.bem import BemSurface

    m = unit_sphere(3, 1)
    m = m.with_points(np.asarray(m.points) + [0.0, 1.1, 0.0])
    surf = BemSurface.from_mesh(m)
    pts, w, _, n_edges = surf.far_shared
    assert n_edges == m.topology.edges.shape[0] == 3 * m.n_points - 6
    E = m.n_triangles
    own = replace(surf, far_shared=(pts, w, np.arange(3 * E).reshape(E, 3), 3 * E))
    shared, per_element = surf.single_layer(m.points, wall), own.single_layer(m.points, wall)
    A, B = shared.matrix(), per_element.matrix()
    assert np.abs(A - B).max() < 1e-13 * np.abs(B).max()
    assert shared.kernel_evaluations[0] == m.n_points * n_edges
    assert per_element.kernel_evaluations[0] == m.n_points * 3 * E
    f = rng.normal(size=(m.n_points, 3))
    u = np.abs(A @ f.ravel()).max()
    assert np.abs(shared.apply(f) - per_element.apply(f)).max() < 1e-13 * u
    assert np.abs(shared.apply(f).ravel() - A @ f.ravel()).max() < 1e-13 * u


def test_the_flat_singular_rule_needs_few_radial_points():
    """On a flat 3-node triangle with the target at a corner, the Duffy Jacobian s cancels the
    Oseen tensor's 1/r exactly and the linear basis is linear in s along each ray, so one
    radial Gauss point integrates the free-space singular elements exactly: the operator
    equals the 8 × 8 rule's to rounding with 1/8 of the singular evaluations. At the wall the
    image part is smooth on the scale of the distance to the image; targets at least
    FLAT_RADIAL_IMAGE_RATIO diameters from their image get 3 radial points, the others the
    full rule. On a sphere 0.1 above the wall (the lowest targets' images 1.4 element
    diameters away) the operator then moves by less than 1 % of the full rule's own error
    against a refined reference (every rule refined), and 2 points would not be within it."""
    from vesifem.bem.quadrature import FLAT_RADIAL_IMAGE_RATIO

    m = unit_sphere(3, 1)
    m = m.with_points(np.asarray(m.points) + [0.0, 1.1, 0.0])
    f = np.random.default_rng(3).normal(size=(m.n_points, 3))

    def apply(wall, **kw):
        S = single_layer(m, wall, options=BemOptions(**kw))
        return S.apply(f), S.kernel_evaluations[3]

    fine = dict(n_duffy=16, n_duffy_flat_radial=None, near_ratio=3.0, far_ratio=8.0,
                mid_degree=8, leaf_degree=8)
    one, n1 = apply(False)
    full, n8 = apply(False, n_duffy_flat_radial=None)
    assert n8 == 8 * n1
    assert np.abs(one - full).max() < 1e-13 * np.abs(full).max()

    three, n3 = apply(True)
    full, n8 = apply(True, n_duffy_flat_radial=None)
    error = np.linalg.norm(full - apply(True, **fine)[0])
    h = np.linalg.norm(m.points[m.triangles[:, 0]] - m.points[m.triangles[:, 1]], axis=1).max()
    near_image = 2.0 * np.asarray(m.points)[:, 1] < FLAT_RADIAL_IMAGE_RATIO * h
    assert near_image.any() and not near_image.all()
    assert n3 < 0.5 * n8
    assert np.linalg.norm(three - full) < 0.01 * error
    two, _ = apply(True, n_duffy_flat_radial=2)
    assert np.linalg.norm(two - full) > 0.01 * error

    m2 = unit_sphere(2, 2)  # curved elements keep the full rule
    counts = [single_layer(m2, False, options=BemOptions(n_duffy_flat_radial=r))
              for r in (3, None)]
    for S in counts:
        S.apply(np.ones((m2.n_points, 3)))
    assert counts[0].kernel_evaluations[3] == counts[1].kernel_evaluations[3]


@pytest.mark.parametrize("order", [1, 2])
def test_near_singular_off_surface_targets(order):
    """"Near" is closer than the element's near_ratio (1.0 element diameters for flat P1
    triangles, 1.5 for curved P2: BemSurface.near_ratio): those pairs are subdivided
    adaptively. Off-surface velocities of a uniform density (exact: uniform inside,
    the translating-sphere field outside) keep the accuracy of the discretisation from half
    an element down to 1e-3 element sizes from the surface."""
    m = unit_sphere(3, order)
    S = single_layer(m)
    f = np.array([1.0, 0.0, 0.0])
    U = 2 * f / 3
    d = np.random.default_rng(5).normal(size=(40, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    h = np.sqrt(4 * np.pi / m.n_points)
    base = np.abs(S.apply(np.tile(f, (m.n_points, 1))) - U).max()
    for delta in (0.5, 1e-1, 1e-2, 1e-3):
        xi = d * (1 - delta * h)
        xo = d * (1 + delta * h)
        ui = S.evaluate(xi, np.tile(f, (m.n_points, 1)))
        uo = S.evaluate(xo, np.tile(f, (m.n_points, 1)))
        R = np.linalg.norm(xo, axis=1)[:, None]
        xd = xo @ U
        ue = (0.75 * (U / R + xd[:, None] * xo / R**3)
              + 0.25 * (U / R**3 - 3 * xd[:, None] * xo / R**5))
        assert np.abs(ui - U).max() < 2.5 * base
        assert np.abs(uo - ue).max() < 2.5 * base


def test_the_element_sets_the_adaptive_radius_unless_the_options_do():
    """Flat P1 triangles take the adaptive rule within 1.0 diameters, curved P2 and Loop
    elements within 1.5 (BemSurface.near_ratio); BemOptions.near_ratio overrides both, and
    the P1 operator at 1.0 stays within the discretisation error of the one at 1.5 (on the
    642-node sphere the P1 rotation error is 6.2e-3, test above; the two differ by far
    less)."""
    from vesifem.loop import subdivision_sphere
    from vesifem.operators import make_operator

    p1, p2 = unit_sphere(3, 1), unit_sphere(2, 2)
    loop = make_operator("loop", subdivision_sphere(2)).bem_surface()
    assert single_layer(p1).near_ratio == 1.0
    assert single_layer(p2).near_ratio == 1.5
    assert loop.near_ratio == 1.5
    assert single_layer(p1, options=BemOptions(near_ratio=1.5)).near_ratio == 1.5
    Om = np.array([0.2, 1.0, -0.4])
    f = 3 * np.cross(Om, np.asarray(p1.points))  # the rigid rotation's density
    u1 = single_layer(p1).apply(f)
    u15 = single_layer(p1, options=BemOptions(near_ratio=1.5)).apply(f)
    assert np.abs(u1 - u15).max() < 0.1 * 6.2e-3 * np.linalg.norm(Om)


def test_the_element_sets_the_far_radius_unless_the_options_do():
    """Flat P1 triangles take the far rule beyond 3 diameters, curved P2 and Loop elements
    beyond 4 (BemSurface.far_ratio); BemOptions.far_ratio overrides both, and the P1
    operator at 3 stays within a tenth of the discretisation error of the one at 4 (the P1
    rotation error on the 642-node sphere, 6.2e-3, as in the test above), at about half the
    intermediate rule's kernel evaluations."""
    from vesifem.loop import subdivision_sphere
    from vesifem.operators import make_operator

    p1, p2 = unit_sphere(3, 1), unit_sphere(2, 2)
    loop = make_operator("loop", subdivision_sphere(2)).bem_surface()
    assert single_layer(p1).far_ratio == 3.0
    assert single_layer(p2).far_ratio == 4.0
    assert loop.far_ratio == 4.0
    S4 = single_layer(p1, options=BemOptions(far_ratio=4.0))
    assert S4.far_ratio == 4.0
    Om = np.array([0.2, 1.0, -0.4])
    f = 3 * np.cross(Om, np.asarray(p1.points))  # the rigid rotation's density
    S3 = single_layer(p1)
    u3, u4 = S3.apply(f), S4.apply(f)
    assert np.abs(u3 - u4).max() < 0.1 * 6.2e-3 * np.linalg.norm(Om)
    assert S3.kernel_evaluations[1] < 0.7 * S4.kernel_evaluations[1]  # the 7-point rule


def test_loop_surface_single_layer():
    """The Loop limit surface goes through the same quadrature loop (Loop evaluator)."""
    from vesifem.loop import subdivision_sphere
    from vesifem.operators import make_operator

    errs = []
    for level in (2, 3):
        m = subdivision_sphere(level)
        op = make_operator("loop", m)
        X = op.fit_control_points(np.asarray(m.points))
        S = op.bem_surface().single_layer(X)
        f = np.array([0.0, 0.0, 1.0])
        u = S.apply(np.tile(f, (m.n_points, 1)))  # Loop coefficients of a uniform field
        errs.append(np.abs(u - 2 * f / 3).max())
    assert errs[1] < errs[0] < 2e-3


def test_every_kind_of_call_uses_one_compilation_of_the_quadrature_kernels():
    """The single-layer kernels compile once, whatever the inputs: read-only (the meshes'
    and states' arrays) or writable points and densities, P1, P2 or Loop elements, wall or
    free space, a float32 or float64 matrix, apply, off-surface evaluation and near blocks.
    Each further argument type would be another compilation of minutes on a cold cache
    (six of ``single_layer_kernel`` in one test run before 2026-12-21)."""
    from vesifem.bem.quadrature import pair_blocks_kernel, single_layer_kernel, tabulate
    from vesifem.geometry import SurfaceMesh
    from vesifem.loop import subdivision_sphere
    from vesifem.operators import make_operator

    p1, p2 = unit_sphere(1, 1), unit_sphere(1, 2)
    writable = np.array(p1.points) * 1.01
    m = subdivision_sphere(1)
    op = make_operator("loop", m)
    loop_points = op.fit_control_points(np.asarray(m.points)) + [0.0, 3.0, 0.0]
    raised = SurfaceMesh(np.asarray(p1.points) + [0.0, 3.0, 0.0], p1.triangles)
    layers = [single_layer(p1), single_layer(raised, wall=True),
              single_layer(p2), op.bem_surface().single_layer(loop_points, wall=True),
              BemSurface.from_mesh(p1).single_layer(writable + [0.0, 3.0, 0.0], wall=True)]
    for S in layers:
        n = S.surface.n_dofs
        for dtype in (np.float32, np.float64):
            S.matrix(np.empty(S.shape, dtype=dtype))
        f = np.ones((n, 3))
        f.setflags(write=False)
        S.apply(f)
        S.apply(np.ones((n, 3)))
        S.evaluate(np.array([[0.0, 0.0, 0.0]]) + S.targets.mean(axis=0), np.ones((n, 3)))
        S.pair_blocks(np.array([0] + [1] * S.targets.shape[0]), np.zeros(1, dtype=np.int64))
    for kernel in (single_layer_kernel, pair_blocks_kernel, tabulate):
        assert len(kernel.signatures) == 1, kernel.signatures


def test_wall_contact_raises():
    m = unit_sphere(1, 1)
    with pytest.raises(WallContactError, match="below the wall"):
        single_layer(m.with_points(np.asarray(m.points) + [0, 0.5, 0]), wall=True)


def test_loop_wall_contact_is_decided_by_the_limit_surface():
    """Loop's control points lie outside the limit surface: a control net that dips below the
    wall while every limit point lies above it is no contact (a coarse prolate run was ended
    with its limit surface 0.37 above the wall); a limit point below it is."""
    from vesifem.loop import subdivision_sphere
    from vesifem.operators import make_operator

    m = subdivision_sphere(2)
    op = make_operator("loop", m)
    X = op.fit_control_points(np.asarray(m.points))
    gap = 0.5 * (np.linalg.norm(X, axis=1).max() - 1.0)  # between net and limit surface
    assert gap > 0
    lift = 1.0 + gap  # lowest limit point at y = gap > 0, lowest control point below 0
    Xs = X + [0.0, lift, 0.0]
    assert Xs[:, 1].min() < 0 < op.surface_points(Xs)[:, 1].min()
    op.bem_surface().single_layer(Xs, wall=True)
    with pytest.raises(WallContactError, match="below the wall"):
        op.bem_surface().single_layer(X + [0.0, 0.5, 0.0], wall=True)


# -- a rigid sphere near the wall ----------------------------------------------------------


def brenner_normal(h_over_a):
    """Exact drag correction F/(6πηaU) of a sphere moving normal to a plane wall, H. Brenner,
    Chem. Eng. Sci. 16, 242 (1961), eq. (2.19), with cosh α = h/a (h the centre height)."""
    al = np.arccosh(h_over_a)
    n = np.arange(1, min(200, int(300 / al)))  # terms fall like exp(-2nα); no overflow
    num = 2 * np.sinh((2 * n + 1) * al) + (2 * n + 1) * np.sinh(2 * al)
    den = 4 * np.sinh((n + 0.5) * al) ** 2 - (2 * n + 1) ** 2 * np.sinh(al) ** 2
    return 4 / 3 * np.sinh(al) * np.sum(n * (n + 1) / ((2 * n - 1) * (2 * n + 3)) * (num / den - 1))


def faxen_parallel(h_over_a):
    """Drag correction of a sphere translating (without rotation) parallel to a wall, method
    of reflections to O((a/h)⁵): Faxén (1923), as in Happel & Brenner, "Low Reynolds number
    hydrodynamics" (1965) eq. 7-4.28. Its truncation error is below 3e-4 for h/a >= 3, where
    it agrees with Goldman, Cox & Brenner (1967)."""
    x = 1 / h_over_a
    return 1 / (1 - 9 / 16 * x + x**3 / 8 - 45 / 256 * x**4 - x**5 / 16)


@pytest.mark.parametrize("h_over_a", [1.5, 2.0, 3.0, 5.0])
def test_sphere_resistance_near_wall(h_over_a):
    """Solve S f = U for the traction of a rigid sphere (radius 1, 642 nodes, P2) translating
    at U, centre height h, and compare the drag ∫f dS with Brenner's exact normal value at
    every height (measured error < 1e-4) and with Faxén's series parallel to the wall at
    h/a = 3 and 5 (measured 2.4e-4, 4e-5). Required: 1 %."""
    m = unit_sphere(2, 2)
    weights = np.asarray(FemSurface(m).mass().sum(axis=1)).ravel()  # ∫ N_a dS
    mm = m.with_points(np.asarray(m.points) + [0.0, h_over_a, 0.0])
    A = single_layer(mm, wall=True).matrix()
    drag = []
    for U in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        f = np.linalg.solve(A, np.tile(U, m.n_points)).reshape(-1, 3)
        drag.append(float((weights[:, None] * f).sum(axis=0) @ U / (6 * np.pi)))
    assert drag[1] == pytest.approx(brenner_normal(h_over_a), rel=1e-3)
    if h_over_a >= 3:
        assert drag[0] == pytest.approx(faxen_parallel(h_over_a), rel=1e-3)
    # parallel drag grows toward the wall but less than the normal one
    assert 1.0 < drag[0] < drag[1]
