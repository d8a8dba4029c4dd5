"""The coarse correction of the near-field LU preconditioner
(:class:`vesifem.dynamics.semi_implicit.CoarseCorrected`): its smooth modes, its batched
product, its reproducibility (a resumed run rebuilds it) and what it saves."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import oblate_saddle_system

from vesifem.dynamics.semi_implicit import (
    COARSE_TENSION_MODES,
    COARSE_VELOCITY_MODES,
    CoarseCorrected,
    near_field_lu,
    smooth_modes,
)

#: unit roundoff of float32
U32 = 2.0**-24


def test_smooth_modes_are_mass_orthonormal_eigenvectors_and_reproducible():
    """The lowest Laplace-Beltrami modes of the 162-node oblate: M-orthonormal, eigenvectors
    of (K, M) to the solver's precision (ARPACK's default: machine precision), the constant
    first, and bitwise the same when computed again (a resumed run's factorisation)."""
    system = oblate_saddle_system()
    K, M = system.K, system.mass.M
    U = smooth_modes(K, M, COARSE_VELOCITY_MODES)
    assert U.shape == (system.n, COARSE_VELOCITY_MODES)
    G = U.T @ (M @ U)
    assert np.abs(G - np.eye(U.shape[1])).max() < 1e-10
    lam = np.diag(U.T @ (K @ U))
    residual = K @ U - (M @ U) * lam[None, :]
    assert np.abs(residual).max() < 1e-9 * abs(K).max()
    assert abs(lam[0]) < 1e-9 * lam[1] and np.all(np.diff(lam) > -1e-9 * lam[-1])
    assert np.ptp(U[:, 0]) < 1e-8 * np.abs(U[:, 0]).max()  # the constant
    assert np.array_equal(smooth_modes(K, M, COARSE_VELOCITY_MODES), U)


def test_saddle_matmat_is_the_dense_system_to_float32_rounding(rng):
    """:meth:`SaddleSystem.matmat` (one float32 product of the stored single layer for all
    columns) against the double-precision dense system with the same entries: the velocity
    rows within the float32 bound of a sum of 3N products, (3N + 1) u |G| |load| (the load
    rounded to float32 once, then 3N roundings of the sum), the constraint rows exact."""
    system = oblate_saddle_system()
    n3 = 3 * system.n
    Z = rng.normal(size=(system.size, 7))
    AZ = system.matmat(Z)
    ref = system.dense() @ Z
    G = system.G.dense().astype(np.float64)
    load = np.column_stack([
        (system.dt_kappa * system.bilaplacian(Z[:n3, j].reshape(-1, 3))
         - system.tension_force(Z[n3:, j])).ravel() for j in range(Z.shape[1])])
    bound = (n3 + 1) * U32 * (np.abs(G) @ np.abs(load))
    assert np.all(np.abs(AZ[:n3] - ref[:n3]) <= bound + 1e-12 * np.abs(ref[:n3]).max())
    assert np.abs(AZ[n3:] - ref[n3:]).max() <= 1e-12 * np.abs(ref[n3:]).max()


def test_the_coarse_space_is_block_diagonal_with_few_tension_modes():
    """Z: the smooth modes per velocity component, fewer tension modes (the coarse saddle
    problem stays inf-sup stable: 36 velocity modes with 100 tension modes diverged at 642
    nodes), a unit vector for the volume multiplier; full column rank."""
    system = oblate_saddle_system()
    cc = CoarseCorrected(near_field_lu, np.arange(system.n))
    Z = cc.space(system)
    n3, mv, mt = 3 * system.n, COARSE_VELOCITY_MODES, COARSE_TENSION_MODES
    assert Z.shape == (system.size, 3 * mv + mt + 1)
    assert np.linalg.matrix_rank(Z) == Z.shape[1]
    assert not Z[n3:, :3 * mv].any() and not Z[:n3, 3 * mv:].any()
    for k in range(3):  # component k of the velocity only
        other = [c for c in range(3) if c != k]
        assert not Z[:n3].reshape(system.n, 3, -1)[:, other, k * mv:(k + 1) * mv].any()
    assert Z[-1, -1] == 1.0 and not Z[-1, :-1].any()


def test_a_rebuilt_coarse_correction_gives_the_same_bits(rng):
    """Two factorisations of the same system apply bitwise alike (a resumed run rebuilds its
    lagged preconditioners from their geometry and must make the same iterates)."""
    system = oblate_saddle_system()
    r = rng.normal(size=system.size)
    cc = CoarseCorrected(near_field_lu, np.arange(system.n))
    assert np.array_equal(cc(system)(r), cc(system)(r))


def test_without_a_stored_matrix_the_near_field_lu_is_left_alone(rng):
    """Where the single layer stores no matrix (matrix-free corrected backend, FMM) the
    product A Z would cost k applies: the factoriser returns the near-field LU itself."""
    from dataclasses import replace

    system = oblate_saddle_system()
    G = _matrix_free(system)
    assert G.dense() is None
    bare = replace(system, G=G)
    r = rng.normal(size=system.size)
    cc = CoarseCorrected(near_field_lu, np.arange(system.n))
    assert np.array_equal(cc(bare)(r), near_field_lu(bare)(r))


def _matrix_free(system):
    """The system's single layer as the corrected backend without a stored matrix."""
    from vesifem.bem.backends import CorrectedBackend

    return CorrectedBackend(system.G.layer, False)


@pytest.mark.parametrize("operator", ["fem-p1-lumped", "fem-p2", "loop"])
def test_the_coarse_correction_cuts_the_near_field_iterations(operator):
    """The semi-implicit step of the 162-node oblate at the wall (dt = 0.05, GMRES to 1e-8)
    preconditioned by the near-field LU with and without the coarse correction: the same
    velocity (to 100 times the tolerance, as the dense and near-field LU in
    tests/test_bem_backends.py) in at least a quarter fewer iterations (measured 11 / 19,
    12 / 19, 18 / 29 for P1, P2, Loop; 2562 nodes: median 18 against 32)."""
    from vesifem.dynamics.model import VesicleModel
    from vesifem.dynamics.prepare import spheroid_mesh
    from vesifem.operators import make_operator

    mesh = spheroid_mesh(0.635, "oblate", 2, 2 if operator == "fem-p2" else 1)
    op = make_operator(operator, mesh)
    X = np.asarray(mesh.points).copy()
    if operator == "loop":
        X = op.fit_control_points(X)
    X[:, 1] += 1.1 - X[:, 1].mean()
    rtol = 1e-8
    fields = [VesicleModel(op, wall=True, shear_rate=2.0, volume_constraint=True,
                           dense_lu_max=0, gmres_rtol=rtol,
                           coarse_modes=m).solve_semi_implicit(X, 0.05)
              for m in (0, COARSE_VELOCITY_MODES)]
    near, coarse = (f.gmres_iterations for f in fields)
    assert coarse <= 0.75 * near
    v0, v1 = fields[0].velocity, fields[1].velocity
    assert np.abs(v0 - v1).max() < 100 * rtol * np.abs(v1).max()


def test_a_coarse_level_that_cannot_be_built_leaves_the_near_field_lu(monkeypatch, caplog, rng):
    """ARPACK not converging, or a singular Galerkin matrix (here: a coarse space with a
    repeated column), is logged and the near-field LU is used alone, instead of a step that
    fails."""
    import scipy.sparse.linalg as sla

    from vesifem.dynamics import semi_implicit as si

    system = oblate_saddle_system()
    r = rng.normal(size=system.size)
    alone = near_field_lu(system)(r)

    def no_convergence(*args, **kwargs):
        raise sla.ArpackNoConvergence("no convergence (test)", np.zeros(0), np.zeros((0, 0)))

    with monkeypatch.context() as m:
        m.setattr(si, "smooth_modes", no_convergence)
        with caplog.at_level("WARNING", logger="vesifem.dynamics.semi_implicit"):
            got = CoarseCorrected(near_field_lu, np.arange(system.n))(system)(r)
    assert np.array_equal(got, alone)
    assert "did not converge" in caplog.text

    class Repeated(CoarseCorrected):
        def space(self, system):
            Z = super().space(system)
            return np.hstack([Z, Z[:, :1]])

    caplog.clear()
    with caplog.at_level("WARNING", logger="vesifem.dynamics.semi_implicit"):
        got = Repeated(near_field_lu, np.arange(system.n))(system)(r)
    assert np.array_equal(got, alone)
    assert "singular" in caplog.text


def test_the_explicit_tension_solve_gets_the_coarse_correction_too():
    """The explicit schemes' tension solve (162 nodes, near-field preconditioner forced,
    GMRES to 1e-8): at least a quarter fewer iterations with the coarse correction (measured
    10 against 18; 2562 nodes 18 against 43), the same velocity to 100 times the
    tolerance."""
    from vesifem.bem import BemOptions
    from vesifem.dynamics.model import VesicleModel
    from vesifem.dynamics.prepare import spheroid_mesh
    from vesifem.operators import make_operator

    mesh = spheroid_mesh(0.635, "oblate", 2, 1)
    op = make_operator("fem-p1-lumped", mesh)
    X = np.asarray(mesh.points).copy()
    X[:, 1] += 1.1 - X[:, 1].mean()
    rtol = 1e-8
    fields = [VesicleModel(op, wall=True, shear_rate=2.0, volume_constraint=True,
                           bem_options=BemOptions(backend="corrected"),
                           tension_near_field_min=0, gmres_rtol=rtol,
                           coarse_modes=m).solve(X)
              for m in (0, COARSE_VELOCITY_MODES)]
    near, coarse = (f.gmres_iterations for f in fields)
    assert coarse <= 0.75 * near
    v0, v1 = fields[0].velocity, fields[1].velocity
    assert np.abs(v0 - v1).max() < 100 * rtol * np.abs(v1).max()
