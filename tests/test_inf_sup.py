"""Well-posedness of the tension system: the discrete inf-sup constant of each operator's
velocity/tension pairing,

    β_h = min_γ max_v (γ, D v) / (|γ|_Q |v|_A),   A = (K + M) ⊗ I₃ (H¹ velocity), Q the tension
    mass (L² tension),

computed as the square root of the smallest eigenvalue of D A⁻¹ Dᵀ γ = λ Q γ (dense, 162 and
642 nodes, the oblate spheroid of v = 0.635). A pairing is stable when β_h stays bounded away
from 0 as the mesh is refined (then the tension has no spurious, mesh-scale modes).

Measured (this machine): fem-p2 (P2 velocity / P1 tension, Taylor-Hood-like) 0.468 -> 0.465;
the equal-order pairings decay like h^0.8: loop 0.177 -> 0.104, fem-p1 0.072 -> 0.039,
fem-p1-lumped 0.038 -> 0.022 (their tension is rough at the mesh scale; the velocity stays
well defined because the surface divergence has no exact null mode at these sizes).
"""

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp

from vesifem.analysis.bending import ellipsoid_meshes
from vesifem.geometry import spheroid_for_reduced_volume
from vesifem.operators import make_operator, operator_traits


def inf_sup(name: str, level: int) -> float:
    a, _, c = spheroid_for_reduced_volume(0.635, "oblate")
    order = operator_traits(name).mesh_order
    m = ellipsoid_meshes([a, a, c], level - (order == 2), order)
    op = make_operator(name, m)
    X = op.fit_control_points(np.asarray(m.points))
    D = op.evaluate(X).divergence.toarray()
    A = sp.kron(op.stiffness(X) + op.mass(X), sp.eye(3)).toarray()
    Q = op.tension_mass(X).toarray()
    lam = la.eigh(D @ la.solve(A, D.T), Q, eigvals_only=True, subset_by_index=[0, 0])[0]
    return float(np.sqrt(max(lam, 0.0)))


def test_p2_p1_pairing_is_inf_sup_stable():
    """Taylor-Hood-like pairing: β_h independent of h (Brezzi-Fortin theory for P2/P1; the
    10 % allowance covers the change of geometry between the two meshes)."""
    b2, b3 = inf_sup("fem-p2", 2), inf_sup("fem-p2", 3)
    assert b3 > 0.9 * b2 > 0.1


@pytest.mark.parametrize("name,bound", [("loop", 0.08), ("fem-p1", 0.03),
                                        ("fem-p1-lumped", 0.015)])
def test_equal_order_pairings_stay_well_posed(name, bound):
    """Known defect, asserted as a bound to be improved: equal-order velocity/tension pairings
    are not uniformly stable (β_h ~ h^0.8, module docstring); at 642 nodes β_h must not fall
    below about 3/4 of its measured value (no new near-null tension mode)."""
    assert inf_sup(name, 3) > bound
