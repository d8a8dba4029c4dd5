"""Shared pytest set-up: quiet loggers, a fixed random seed, small helpers."""

from __future__ import annotations

import logging
import os

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
logging.getLogger("ffcx").setLevel(logging.WARNING)
logging.getLogger("UFL").setLevel(logging.WARNING)
logging.getLogger("root").setLevel(logging.WARNING)
logging.getLogger().setLevel(logging.WARNING)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def fit_order(h, err) -> float:
    """Slope of log(err) against log(h) (np.polyfit), the observed convergence order."""
    return float(np.polyfit(np.log(np.asarray(h, float)), np.log(np.asarray(err, float)), 1)[0])


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def oblate_saddle_system(operator: str = "fem-p1-lumped", dt: float = 0.05,
                         own_hessian: bool = False):
    """The semi-implicit saddle system of the 162-node oblate (v = 0.635) at h0 = 1.1 over
    the wall, Ca = 2, volume constrained (Loop: the control points fitted to the mesh);
    ``own_hessian``: the operator's bending Hessian instead of the mixed K M⁻¹K form."""
    from vesifem.dynamics.model import VesicleModel
    from vesifem.dynamics.prepare import spheroid_mesh
    from vesifem.dynamics.semi_implicit import SaddleSystem
    from vesifem.operators import MassSolver, make_operator

    mesh = spheroid_mesh(0.635, "oblate", 2, 1)
    op = make_operator(operator, mesh)
    X = np.asarray(mesh.points).copy()
    if operator == "loop":
        X = op.fit_control_points(X)
    X[:, 1] += 1.1 - X[:, 1].mean()
    model = VesicleModel(op, wall=True, shear_rate=2.0, volume_constraint=True)
    state = op.evaluate(X)
    return SaddleSystem(model.single_layer(X), op.stiffness(X).tocsr(),
                        MassSolver(state.mass, method="direct"),
                        model.constraints(X, state)[0], model.values3, dt,
                        op.bending_hessian(X) if own_hessian else None)
