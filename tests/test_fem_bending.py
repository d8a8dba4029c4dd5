"""DOLFINx bending operators (fem-p1, fem-p1-lumped, fem-p2): exact gradients of their discrete
energies, the tension system, and convergence against the analytic spheroid force and Loop."""

import numpy as np
import pytest
import scipy.linalg as sl
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from conftest import fit_order

from vesifem.analysis.bending import ellipsoid_meshes, loop_force_on, operator_errors
from vesifem.geometry import MeshError, icosphere, spheroid_for_reduced_volume
from vesifem.geometry.spheroid import spheroid_bending_force, spheroid_energy
from vesifem.operators import make_operator

FEM = ["fem-p1", "fem-p1-lumped", "fem-p2"]
AXES = np.array([1.3, 1.0, 0.7])


def fem_case(name, level=2):
    m = ellipsoid_meshes(AXES, level - (1 if name == "fem-p2" else 0), 2 if name == "fem-p2" else 1)
    return m, make_operator(name, m)


@pytest.mark.parametrize("name", FEM)
def test_force_is_exact_gradient_of_discrete_energy(name, rng):
    m, op = fem_case(name)
    X = np.asarray(m.points) + 0.01 * rng.normal(size=(m.n_points, 3))
    st = op.evaluate(X, divergence=False)
    h = 1e-6
    for _ in range(3):
        d = rng.normal(size=X.shape)
        fd = (op.energy(X + h * d) - op.energy(X - h * d)) / (2 * h)
        assert fd == pytest.approx(float((st.gradient * d).sum()), rel=1e-6)
    assert np.allclose(st.mass @ st.force, -st.gradient, atol=1e-9 * np.abs(st.gradient).max())
    # translation and rotation invariance of the discrete energy: zero total force and torque
    g = st.gradient
    assert np.abs(g.sum(axis=0)).max() < 1e-10 * np.abs(g).sum()
    assert np.abs(np.cross(X, g).sum(axis=0)).max() < 1e-10 * np.abs(g).sum()


def test_wrong_mesh_order_is_refused():
    with pytest.raises(MeshError, match="order-2 mesh"):
        make_operator("fem-p2", icosphere(2))
    m2 = ellipsoid_meshes(AXES, 1, 2)
    with pytest.raises(MeshError, match="order-1 mesh"):
        make_operator("fem-p1", m2)


@pytest.mark.parametrize("name", FEM)
def test_tension_system(name, rng):
    m, op = fem_case(name)
    X = np.asarray(m.points)
    st = op.evaluate(X)
    D = st.divergence
    N = op.n_nodes
    scale = np.abs(D).sum() / D.shape[0]
    for c in np.eye(3):
        assert np.abs(D @ np.tile(c, N)).max() < 1e-12 * scale
    w = rng.normal(size=3)
    assert np.abs(D @ np.cross(w, X).ravel()).max() < 1e-12 * scale
    # v = x: ∇s·x = 2, so D x = 2 ∫ q_a dS (twice the lumped tension-node area)
    Mq = op.tension_mass(X)
    assert np.allclose(D @ X.ravel(), 2 * np.asarray(Mq.sum(axis=1)).ravel(), atol=1e-12)
    # Dᵀ1 = ∫ ∇s·φ = K X, the weak form of +2H n (surface divergence theorem)
    K = op.surface.stiffness()
    assert np.allclose(D.T @ np.ones(D.shape[0]), (K @ X).ravel(), atol=1e-12)
    # a uniform tension exerts the Laplace force -2γH n (inward)
    ft = st.tension_force(np.ones(D.shape[0]))
    inward = np.einsum("ij,ij->i", ft, X - X.mean(axis=0))
    assert (inward < 0).mean() > 0.95


@pytest.mark.parametrize("name", ["fem-p1", "fem-p2"])
def test_uniform_tension_on_sphere_is_laplace_force(name):
    """-M⁻¹Dᵀ1 -> -2H n = -2 n on the unit sphere (mean error falls with refinement)."""
    errs, hs = [], []
    for level in (2, 3, 4):
        lv = level - (1 if name == "fem-p2" else 0)
        m = ellipsoid_meshes([1.0, 1.0, 1.0], lv, 2 if name == "fem-p2" else 1)
        op = make_operator(name, m)
        X = np.asarray(m.points)
        ft = op.evaluate(X).tension_force(np.ones(op.tension_nodes.size))
        n = X / np.linalg.norm(X, axis=1)[:, None]
        errs.append(np.abs(ft + 2 * n).mean())
        hs.append(1 / np.sqrt(m.n_points))
    assert fit_order(hs, errs) > 1.5


@pytest.mark.parametrize("name", ["fem-p1", "fem-p1-lumped", "fem-p2", "loop"])
def test_tension_schur_complement_has_no_spurious_modes(name):
    """Generalised eigenvalues of (D M⁻¹ Dᵀ) γ = λ M_q γ: the smallest stays bounded away from
    zero under refinement (no spurious tension mode; measured λ_min constant to a few %), the
    largest grows like h⁻² (a second-order operator, -Δs + 4H²)."""
    lmin, lmax, hs = [], [], []
    for level in (2, 3):
        order = 2 if name == "fem-p2" else 1
        m = ellipsoid_meshes(AXES, level - (1 if order == 2 else 0), order)
        op = make_operator(name, m)
        P = np.asarray(m.points)
        X = op.fit_control_points(P)
        st = op.evaluate(X)
        D = st.divergence
        lu = sla.splu(sp.csc_matrix(st.mass))
        DT = D.T.toarray()
        Y = np.empty_like(DT)
        for k in range(3):
            Y[k::3] = lu.solve(DT[k::3])
        S = D @ Y
        S = 0.5 * (S + S.T)
        Mq = op.tension_mass(X).toarray()
        ev = sl.eigh(S, Mq, eigvals_only=True)
        lmin.append(ev[0])
        lmax.append(ev[-1])
        hs.append(1 / np.sqrt(m.n_points))
    assert lmin[1] > 0.5 * lmin[0] > 0
    assert fit_order(hs, lmax) < -1.6


def spheroid_rows(kind, name):
    a, _, c = spheroid_for_reduced_volume(0.635, kind)
    return operator_errors(name, [a, a, c], (2, 3, 4),
                           lambda P: spheroid_bending_force(P, a, c), spheroid_energy(a, c),
                           repeat=1)


# measured on this machine (v = 0.635, 162 / 642 / 2562 nodes), fitted order in h:
#                       energy          nodal force L2     velocity S(f_h - f) L2
#   fem-p1          oblate 1.5, prolate 0.6   -1.6 / -0.9     -0.06 / 0.37
#   fem-p1-lumped   1.9 / 1.8                 -0.03 / 0.46    1.3 / 1.3
#   fem-p2          4.7 / 5.8                 -0.2 / -0.3     1.4 / 1.0
#   loop            2.6 / 2.1                 0.9 / 1.3       2.4 / 2.5
# Finest (2562-node) errors measured 2026-12-14, oblate / prolate: nodal force L2 fem-p1
# 5.85 / 3.33, fem-p1-lumped 0.84 / 0.52, fem-p2 1.10 / 1.28; velocity L2 fem-p1 0.74 / 0.54,
# fem-p1-lumped 0.135 / 0.163, fem-p2 0.15 / 0.26. The nodal-force and fem-p1 velocity
# figures are known defects, asserted as bounds to be improved (they must not get worse), not
# as non-convergence to keep: a better operator passes them.
EXPECTED = {  # (min energy order, max finest nodal-force error, min velocity order,
    #              max finest velocity error)
    "fem-p1": (0.5, 9.0, -0.5, 1.0),
    "fem-p1-lumped": (1.7, 1.3, 1.0, 0.3),
    "fem-p2": (4.0, 2.0, 0.9, 0.4),
    "loop": (2.0, None, 2.0, 0.3),
}


@pytest.mark.parametrize("kind", ["oblate", "prolate"])
@pytest.mark.parametrize("name", ["fem-p1", "fem-p1-lumped", "fem-p2", "loop"])
def test_convergence_against_analytic_spheroid_force(kind, name):
    """Findings asserted per operator (the table above). The *nodal* bending force of the
    DOLFINx operators does not converge on these meshes (zero or negative order): the force is a
    fourth derivative of the surface, the mixed P1/P2 curvature is only second-order accurate
    (P1: not even pointwise, at valence-5 vertices), and M⁻¹ turns the O(h^k) energy gradient of
    a mesh-scale oscillation into an O(1) nodal force (on a sphere, fem-p2 produces |f| ≈ 130 at
    the vertices). What the dynamics sees - the velocity S f - does converge for fem-p1-lumped
    (order 1.3) and fem-p2 (order 1-1.4, 2-2.6 on the two finest meshes) but not for the
    consistent fem-p1, whose velocity error stays at about 70 %. Loop converges in every
    measure; its nodal force error is limited by the valence-5 vertices (test_loop_operator)."""
    rows = spheroid_rows(kind, name)
    h = [r.h for r in rows]
    e_min, f_bound, v_order, v_bound = EXPECTED[name]
    assert fit_order(h, [r.energy for r in rows]) > e_min
    if f_bound is not None:
        assert rows[-1].force_l2 < f_bound
    assert fit_order(h, [r.velocity_l2 for r in rows]) > v_order
    assert rows[-1].velocity_l2 < v_bound


# Velocity errors on the gmsh (unstructured) family at about 2560 nodes, measured
# 2026-12-15 (benchmarks/output/force_candidates.csv), oblate / prolate: fem-p1-lumped
# 0.41 / 0.65, fem-p2 1.17 / 3.06, against 0.135 / 0.163 and 0.15 / 0.26 on the structured
# family of the same size: the mixed curvature loses its accuracy on irregular meshes (nodal
# H error 15x larger for P2). Known defects, asserted as bounds to be improved.
GMSH_VELOCITY_BOUND = {("fem-p1-lumped", "oblate"): 0.5, ("fem-p1-lumped", "prolate"): 0.8,
                       ("fem-p2", "oblate"): 1.5, ("fem-p2", "prolate"): 3.8}


@pytest.mark.parametrize("kind", ["oblate", "prolate"])
@pytest.mark.parametrize("name", ["fem-p1-lumped", "fem-p2"])
def test_velocity_error_on_gmsh_meshes(kind, name):
    from vesifem.analysis.bending import gmsh_meshes

    a, _, c = spheroid_for_reduced_volume(0.635, kind)
    r = operator_errors(name, [a, a, c], (4,), lambda P: spheroid_bending_force(P, a, c),
                        spheroid_energy(a, c), repeat=1, family=gmsh_meshes)[0]
    assert abs(r.n_nodes / 2562 - 1) < 0.05
    assert r.velocity_l2 < GMSH_VELOCITY_BOUND[(name, kind)]


def test_exact_curvature_bound_reaches_loop_on_the_graded_prolate():
    """What limits the DOLFINx forces is their curvature: with the exact H, K and n
    interpolated at the vertices of the curvature-graded gmsh prolate (v = 0.635, 2588
    nodes) and ΔsH by fem-p1-lumped's weak Laplacian, the strong-form force's velocity error
    is within 1.5x Loop's on the structured mesh of the same size (the issue's target ratio).
    Measured 2026-12-17: 0.018 against Loop's 0.026; fem-p1-lumped's own force 0.94 on the
    same graded mesh (benchmarks/output/force_candidates.csv)."""
    from vesifem.analysis.bending import graded_gmsh_meshes, strong_form_force
    from vesifem.geometry.spheroid import spheroid_angles, spheroid_curvatures, spheroid_normal
    from vesifem.operators import make_operator

    a, _, c = spheroid_for_reduced_volume(0.635, "prolate")
    exact = lambda P: spheroid_bending_force(P, a, c)  # noqa: E731
    loop = operator_errors("loop", [a, a, c], (4,), exact, None, repeat=1)[0].velocity_l2
    m = graded_gmsh_meshes([a, a, c], 4)
    X = np.asarray(m.points)
    op = make_operator("fem-p1-lumped", m)
    th, ph = spheroid_angles(X, a, c)
    H, K, _ = spheroid_curvatures(a, c, th)
    f = strong_form_force(op, X, H, K, spheroid_normal(a, c, th, ph))
    S = op.bem_surface().single_layer(X)
    ue = S.apply(exact(X))
    err = np.sqrt(((S.apply(f) - ue) ** 2).sum() / (ue**2).sum())
    assert abs(m.n_points / 2562 - 1) < 0.05
    assert err < 1.5 * loop, (err, loop)


def test_fem_against_loop_on_the_same_meshes():
    """Cross-validation without an analytic force (triaxial ellipsoid 1.3 x 1.0 x 0.7, Loop on
    the same control meshes as reference). Measured relative L2 velocity differences
    S(f_FE - f_Loop) at 162 / 642 / 2562 nodes: fem-p2 0.97, 0.64, 0.34 (order 0.75, it
    converges to Loop); fem-p1-lumped 0.28, 0.21, 0.23 (bounded but not converging on this
    mildly curved shape, where the bending force is small); fem-p1 1.13, 1.27, 1.40 (grows)."""
    from vesifem.bem import single_layer

    diffs = {"fem-p1": [], "fem-p1-lumped": [], "fem-p2": []}
    hs = []
    for level in (2, 3, 4):
        loop = operator_errors("loop", AXES, (level,), velocity=False, repeat=1)[0]
        hs.append(loop.h)
        for name in diffs:
            r = operator_errors(name, AXES, (level,), velocity=False, repeat=1)[0]
            m = ellipsoid_meshes(AXES, level - (1 if name == "fem-p2" else 0),
                                 2 if name == "fem-p2" else 1)
            S = single_layer(m)
            floop = loop_force_on(m, loop.force)
            du = S.apply(r.force - floop)
            diffs[name].append(float(np.sqrt((du**2).sum() / (S.apply(floop) ** 2).sum())))
    assert fit_order(hs, diffs["fem-p2"]) > 0.6 and diffs["fem-p2"][-1] < 0.4
    # known defects, bounds to be improved: fem-p1-lumped does not approach Loop here, fem-p1
    # moves away from it
    assert max(diffs["fem-p1-lumped"]) < 0.3
    assert max(diffs["fem-p1"]) < 2.0
