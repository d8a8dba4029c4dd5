"""Time integrators: ``step(model, state, dt) -> (VesicleState, StepInfo)``.

All schemes advance the operator's points with the membrane velocity (nodes advect with the
fluid; Loop control points with the velocity coefficients). ``dt`` is in simulation time
(units ηR0³/κ).

* ``euler``: X_{n+1} = X_n + dt v(X_n) (first order).
* ``rk2``: Heun's method, X* = X_n + dt v(X_n), X_{n+1} = X_n + dt/2 [v(X_n) + v(X*)].
* ``trapezoidal``: the paper's rule X_{n+1} = X_n + dt/2 [v(X_n) + v(X_{n+1})], solved by
  fixed-point iteration from the Euler predictor until the increment is below
  ``trap_tol`` x |dt v(X_n)| (reported: iterations, last relative increment); more than
  ``trap_maxiter`` iterations raise :class:`SolverError`. The iteration contracts only for
  dt |∂v/∂X| small, so its step limit scales like the explicit schemes' (the h³ bending
  stiffness) and is smaller still: measured ≈ 1/6 of Euler's (demos/demo_stability.py, 162
  and 642 nodes); its gain is second-order accuracy.
* ``semi-implicit``: bending force linearised at X_n with the discrete bi-Laplacian of the
  current surface and solved implicitly together with the tension constraint
  (:meth:`VesicleModel.solve_semi_implicit`); first order, the step is limited by accuracy,
  not by the h³ stiffness.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np

from vesifem.dynamics.model import SolverError, VelocityField, VesicleModel
from vesifem.dynamics.state import VesicleState

INTEGRATORS = ("euler", "rk2", "trapezoidal", "semi-implicit")


@dataclass
class StepInfo:
    """What a step measured: the velocity field at the start of the step, Krylov iterations and
    residual of the tension solves, fixed-point iterations (trapezoidal), timings."""

    field: VelocityField
    gmres_iterations: int
    gmres_residual: float
    fixed_point_iterations: int = 0
    fixed_point_increment: float = 0.0
    seconds: float = 0.0
    timings: dict = dc_field(default_factory=dict)


def _advance(state: VesicleState, X, gamma, dt) -> VesicleState:
    return VesicleState(X, gamma, state.t + dt, state.step + 1)


def _sum_timings(*fields: VelocityField) -> dict:
    out: dict = {}
    for f in fields:
        for k, v in f.timings.items():
            out[k] = out.get(k, 0.0) + v
    return out


def step(model: VesicleModel, state: VesicleState, dt: float, method: str = "euler",
         trap_tol: float = 1e-6, trap_maxiter: int = 30) -> tuple[VesicleState, StepInfo]:
    """Advance ``state`` by ``dt`` with ``method`` (one of :data:`INTEGRATORS`)."""
    if not dt > 0:
        raise ValueError(f"time step must be > 0, got {dt!r}")
    t0 = time.perf_counter()
    X = state.points
    if method == "semi-implicit":
        f0 = model.solve_semi_implicit(X, dt, state.tension)
        X1 = X + dt * f0.velocity
        info = StepInfo(f0, f0.gmres_iterations, f0.gmres_residual, timings=f0.timings)
        new = _advance(state, X1, f0.tension, dt)
    else:
        f0 = model.solve(X, state.tension)
        iters, res = f0.gmres_iterations, f0.gmres_residual
        if method == "euler":
            X1, gamma, fields, fp, inc = X + dt * f0.velocity, f0.tension, [f0], 0, 0.0
        elif method == "rk2":
            Xs = X + dt * f0.velocity
            f1 = model.solve(Xs, f0.tension)
            X1 = X + 0.5 * dt * (f0.velocity + f1.velocity)
            gamma, fields, fp, inc = f1.tension, [f0, f1], 0, 0.0
            iters += f1.gmres_iterations
            res = max(res, f1.gmres_residual)
        elif method == "trapezoidal":
            scale = max(float(np.abs(dt * f0.velocity).max()), 1e-300)
            Xk = X + dt * f0.velocity
            gamma = f0.tension
            fields = [f0]
            inc = np.inf
            for fp in range(1, trap_maxiter + 1):
                fk = model.solve(Xk, gamma)
                fields.append(fk)
                iters += fk.gmres_iterations
                res = max(res, fk.gmres_residual)
                gamma = fk.tension
                Xn = X + 0.5 * dt * (f0.velocity + fk.velocity)
                inc = float(np.abs(Xn - Xk).max()) / scale
                Xk = Xn
                if not np.isfinite(inc):
                    break
                if inc < trap_tol:
                    break
            else:
                fp = trap_maxiter
            if not (inc < trap_tol):
                raise SolverError(
                    f"the trapezoidal fixed-point iteration did not converge in {fp} "
                    f"iterations (relative increment {inc:.2e} > {trap_tol:.0e}); reduce dt "
                    "(its step limit is the explicit one) or use the semi-implicit scheme")
            X1 = Xk
        else:
            raise ValueError(f"unknown integrator {method!r}; choose one of {INTEGRATORS}")
        info = StepInfo(f0, iters, res, fp, inc, timings=_sum_timings(*fields))
        new = _advance(state, X1, gamma, dt)
    info.seconds = time.perf_counter() - t0
    return new, info
