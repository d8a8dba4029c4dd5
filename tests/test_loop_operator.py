"""The Loop operator: exact energy gradient, invariances, divergence, and convergence of the
energy and of the bending force against the analytic spheroid and torus forces."""

import numpy as np
import pytest
from conftest import fit_order, random_rotation

from vesifem.geometry import SurfaceMesh, scale_to_ellipsoid, spheroid_for_reduced_volume
from vesifem.geometry.spheroid import spheroid_bending_force, spheroid_energy
from vesifem.loop import subdivision_sphere
from vesifem.operators import make_operator


@pytest.fixture(scope="module")
def ellipsoid_op():
    m = scale_to_ellipsoid(subdivision_sphere(2), [1.3, 1.0, 0.7])
    op = make_operator("loop", m)
    return op, op.fit_control_points(np.asarray(m.points))


def test_gradient_against_finite_differences(ellipsoid_op):
    op, X = ellipsoid_op
    g = op.energy_gradient(X)
    rng = np.random.default_rng(0)
    h = 1e-6
    for i in rng.choice(op.n_nodes, 8, replace=False):
        for k in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[i, k] += h
            Xm[i, k] -= h
            fd = (op.energy(Xp) - op.energy(Xm)) / (2 * h)
            assert abs(fd - g[i, k]) <= 1e-6 * np.abs(g).max()
    # and along a random direction, relative to the directional derivative itself
    d = rng.normal(size=X.shape)
    fd = (op.energy(X + h * d) - op.energy(X - h * d)) / (2 * h)
    assert fd == pytest.approx(float((g * d).sum()), rel=1e-6)


def test_force_is_minus_mass_inverse_gradient(ellipsoid_op):
    op, X = ellipsoid_op
    st = op.evaluate(X)
    assert np.allclose(st.mass @ st.force, -st.gradient, atol=1e-10 * np.abs(st.gradient).max())


def test_invariances_and_zero_total_force_and_torque(ellipsoid_op, rng):
    op, X = ellipsoid_op
    E = op.energy(X)
    R = random_rotation(rng)
    assert op.energy(X + [0.3, -2.0, 1.0]) == pytest.approx(E, rel=1e-12)
    assert op.energy(X @ R.T) == pytest.approx(E, rel=1e-12)
    assert op.energy(2.5 * X) == pytest.approx(E, rel=1e-12)
    st = op.evaluate(X)
    # ∫f dS = Σ_a (M f)_a = -Σ ∇E and ∫x × f dS = -Σ X_a × ∇E_a vanish by invariance
    scale = np.abs(st.gradient).sum()
    assert np.abs(st.gradient.sum(axis=0)).max() < 1e-12 * scale
    assert np.abs(np.cross(X, st.gradient).sum(axis=0)).max() < 1e-12 * scale * np.abs(X).max()


def test_bending_hessian_is_the_energy_of_the_surface_laplacian(ellipsoid_op):
    """K₂ = ∫ΔsN_aΔsN_b dS. Δs x = -2H n on any surface, so ½ Σ_k X_kᵀK₂X_k = ∫2H² dS = E/κ
    at the discrete level too (the same quadrature: equal to round-off); K₂ is symmetric
    and positive semi-definite, with the constants in its null space (Δs 1 = 0)."""
    op, X = ellipsoid_op
    K2 = op.bending_hessian(X)
    E = op.energy(X) / op.kappa
    assert 0.5 * float(np.einsum("ik,ik->", X, K2 @ X)) == pytest.approx(E, rel=1e-10)
    assert abs(K2 - K2.T).max() < 1e-12 * abs(K2).max()
    assert np.abs(K2 @ np.ones(op.n_nodes)).max() < 1e-10 * abs(K2).max()
    assert np.linalg.eigvalsh(K2.toarray()).min() > -1e-10 * abs(K2).max()


def test_divergence_operator(ellipsoid_op, rng):
    op, X = ellipsoid_op
    st = op.evaluate(X)
    D = st.divergence
    scale = np.abs(D).sum() / D.shape[0]
    for c in np.eye(3):  # rigid translations
        assert np.abs(D @ np.tile(c, op.n_nodes)).max() < 1e-12 * scale
    w = rng.normal(size=3)  # rigid rotation v = w × x (coefficients w × X_a)
    assert np.abs(D @ np.cross(w, X).ravel()).max() < 1e-12 * scale
    # v = x has ∇s·v = 2: D X = 2 ∫ N_a dS = 2 M 1
    assert np.allclose(D @ X.ravel(), 2 * st.mass @ np.ones(op.n_nodes), atol=1e-12 * scale)
    # uniform tension: -Dᵀ1 = -∫ 2H n·φ (Laplace law); total force of it vanishes
    ft = st.tension_force(np.ones(op.n_nodes))
    assert np.abs(st.mass @ ft).sum(axis=0).max() > 0
    assert np.abs((st.mass @ ft).sum(axis=0)).max() < 1e-10


def test_every_kind_of_call_uses_one_compilation_of_the_loop_kernels(ellipsoid_op):
    """The Loop element kernels compile once, whatever array the caller passes: the refit's
    F-ordered writable points, a copy in C order, read-only state points (before
    2026-12-22 a test run compiled ``element_arrays`` eight times, about 10 s each)."""
    from vesifem.loop import kernels

    op, X = ellipsoid_op
    frozen = np.array(X)
    frozen.setflags(write=False)
    for P in (np.asfortranarray(X), np.ascontiguousarray(X), frozen):
        op.evaluate(P)
        op.evaluate(P, divergence=False)
        op.energy(P)
        op.energy_gradient(P)
        op.stiffness(P)
        op.bending_hessian(P)
        op.area_volume(P)
    for kernel in (kernels.element_arrays, kernels.laplacian_arrays,
                   kernels.surface_quadrature):
        assert len(kernel.signatures) == 1, kernel.signatures


def test_fit_interpolates_targets():
    m = scale_to_ellipsoid(subdivision_sphere(3), [1.5, 1.5, 0.5])
    op = make_operator("loop", m)
    X = op.fit_control_points(np.asarray(m.points))
    assert np.allclose(op.surface_points(X), m.points, atol=1e-13)


def sphere_case(level):
    m = subdivision_sphere(level)
    op = make_operator("loop", m)
    return m, op, op.fit_control_points(np.asarray(m.points))


def test_sphere_energy_converges_to_8pi():
    """E -> 8πκ. Measured relative errors 3.3e-5, 1.7e-5, 3.6e-6, 7.1e-7 for 162, 642, 2562,
    10242 control points: pre-asymptotic on the coarsest mesh, order 2.3 in h over the last
    three (the fit asserted here)."""
    h, err = [], []
    for level in (3, 4, 5):
        m, op, X = sphere_case(level)
        h.append(np.sqrt(4 * np.pi / m.n_points))
        err.append(abs(op.energy(X) / (8 * np.pi) - 1))
    assert fit_order(h, err) > 2.0
    assert err[-1] < 1e-6


def _ev_distance(m, pts):
    ev = np.flatnonzero(m.topology.valence != 6)
    u = pts / np.linalg.norm(pts, axis=1)[:, None]
    return np.min(np.linalg.norm(u[:, None, :] - u[None, ev, :], axis=2), axis=1)


def spheroid_errors(kind, levels):
    a, _, c = spheroid_for_reduced_volume(0.635, kind)
    rows = []
    for level in levels:
        sph = subdivision_sphere(level)
        m = scale_to_ellipsoid(sph, [a, a, c])
        op = make_operator("loop", m)
        P = np.asarray(m.points)
        X = op.fit_control_points(P)
        st = op.evaluate(X, divergence=False)
        f = op.values_at_nodes(st.force)
        fex = spheroid_bending_force(P, a, c)
        err = np.linalg.norm(f - fex, axis=1)
        ref = np.linalg.norm(fex, axis=1)
        far = _ev_distance(m, np.asarray(sph.points)) > 0.4
        rows.append(dict(
            h=np.sqrt(4 * np.pi / m.n_points),
            energy=abs(st.energy / spheroid_energy(a, c) - 1),
            far_l2=np.sqrt((err[far] ** 2).sum() / (ref[far] ** 2).sum()),
            far_max=err[far].max() / ref.max(),
            all_max=err.max() / ref.max(),
            worst_node_ev_distance=_ev_distance(m, np.asarray(sph.points))[np.argmax(err)],
        ))
    return rows


@pytest.mark.parametrize("kind", ["oblate", "prolate"])
def test_spheroid_force_converges_away_from_extraordinary_vertices(kind):
    """Analytic Helfrich force of the v = 0.635 spheroids (icosahedral Loop control meshes of
    642, 2562, 10242 points, affinely mapped, fitted so that their limit vertices lie on the
    spheroid).

    Measured away from the 12 valence-5 vertices (parametric chord distance > 0.4), relative
    L2 error of f: oblate 9.4e-2, 2.2e-2, 4.4e-3 (order 2.2), prolate 2.2e-1, 3.0e-2, 3.9e-3
    (order 2.9); relative max error there: oblate order 1.55, prolate 3.2; energy error:
    oblate 3.4e-5 -> 1.6e-6 (order 2.2), prolate 3.5e-5 -> 8.2e-7 (order 2.7). The global max
    error does *not* fall (oblate 7.7e-2, 2.4e-1, 1.5): Loop's limit surface has a curvature
    defect at valence-5 vertices (the subsubdominant eigenvalues lie below λ1², a flat spot),
    so the force, a fourth derivative, grows like h^-2 there. The test asserts the convergence
    and bounds the defect (a fix must not fail it).
    """
    rows = spheroid_errors(kind, (3, 4, 5))
    h = [r["h"] for r in rows]
    assert fit_order(h, [r["far_l2"] for r in rows]) >= 2.0
    assert fit_order(h, [r["far_max"] for r in rows]) >= 1.5
    assert fit_order(h, [r["energy"] for r in rows]) >= 2.0
    assert rows[-1]["far_l2"] < 1e-2 and rows[-1]["energy"] < 1e-5
    # the finding (a known defect, asserted as a bound to be improved, measured 2026-12-14 at
    # 10242 control points: global max 1.5 oblate, 0.12 prolate, against 7.5e-3 / 2.4e-3 away
    # from the valence-5 vertices): where the global max error exceeds the far-field one, it
    # sits at a valence-5 vertex
    worst, far = rows[-1]["all_max"], rows[-1]["far_max"]
    assert worst < 2.0
    if worst > 3 * far:
        assert rows[-1]["worst_node_ev_distance"] < 2.5 * rows[-1]["h"]


def torus_mesh(n, R=2.0, r=0.8):
    """Regular (all valence 6) triangulation of a torus, 2n x n vertices."""
    nu, nv = 2 * n, n
    u = np.arange(nu) * 2 * np.pi / nu
    v = np.arange(nv) * 2 * np.pi / nv
    U, V = np.meshgrid(u, v, indexing="ij")
    P = np.stack([(R + r * np.cos(V)) * np.cos(U), (R + r * np.cos(V)) * np.sin(U),
                  r * np.sin(V)], -1).reshape(-1, 3)
    idx = lambda i, j: (i % nu) * nv + (j % nv)  # noqa: E731
    T = []
    for i in range(nu):
        for j in range(nv):
            T += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)],
                  [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
    return SurfaceMesh(P, np.array(T)), U.ravel(), V.ravel()


def torus_force(U, V, R=2.0, r=0.8):
    """Exact f = κ[2ΔsH + 4H(H² - K)] n on the torus: κ1 = 1/r, κ2 = cos v/ρ, ρ = R + r cos v,
    ΔsH = (1/(rρ)) d/dv(ρ/r dH/dv) with dH/dv = -R sin v/(2ρ²)."""
    rho = R + r * np.cos(V)
    H = 0.5 * (1 / r + np.cos(V) / rho)
    K = np.cos(V) / (r * rho)
    # d/dv [ρ/r · (-R sin v / (2ρ²))] = d/dv [-R sin v / (2 r ρ)]
    d = -R / (2 * r) * (np.cos(V) * rho + np.sin(V) * r * np.sin(V)) / rho**2
    lap = d / (r * rho)
    n = np.stack([np.cos(V) * np.cos(U), np.cos(V) * np.sin(U), np.sin(V)], -1)
    return (2 * lap + 4 * H * (H * H - K))[:, None] * n


def test_torus_force_converges_at_fourth_order():
    """On a regular control mesh (no extraordinary vertex) the Loop force converges fast:
    measured relative max errors 6.1e-3, 3.3e-4, 1.6e-5 for 288, 1152, 4608 points (order 4.3
    in h)."""
    h, emax, el2 = [], [], []
    for n in (12, 24, 48):
        m, U, V = torus_mesh(n)
        op = make_operator("loop", m)
        X = op.fit_control_points(np.asarray(m.points))
        f = op.values_at_nodes(op.force(X))
        fex = torus_force(U, V)
        err = np.linalg.norm(f - fex, axis=1)
        h.append(1.0 / n)
        emax.append(err.max() / np.linalg.norm(fex, axis=1).max())
        el2.append(np.sqrt((err**2).mean() / (np.linalg.norm(fex, axis=1) ** 2).mean()))
    assert fit_order(h, emax) > 3.5 and fit_order(h, el2) > 3.5
    assert emax[-1] < 5e-5
