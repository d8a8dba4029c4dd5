"""Time integrators: ``step(model, state, dt, method) -> (VesicleState, StepInfo)``.

All schemes advance the operator's points with the membrane velocity (nodes advect with the
fluid; Loop control points with the velocity coefficients), less the tangential part that
``tangential_motion`` removes (:attr:`~vesifem.dynamics.model.VelocityField.advection`).
``dt`` is in simulation time (units ηR0³/κ).

* ``euler``: X_{n+1} = X_n + dt v(X_n) (first order).
* ``rk2``: Heun's method, X* = X_n + dt v(X_n), X_{n+1} = X_n + dt/2 [v(X_n) + v(X*)].
* ``trapezoidal``: the paper's rule X_{n+1} = X_n + dt/2 [v(X_n) + v(X_{n+1})], solved by
  fixed-point iteration from the Euler predictor until the increment is below
  ``trap_tol`` x |dt v(X_n)| (reported: iterations, last relative increment); more than
  ``trap_maxiter`` iterations raise :class:`SolverError`. The iteration contracts only for
  dt |∂v/∂X| small, so its step limit scales like the explicit schemes' (the h³ bending
  stiffness) and is smaller still: measured ≈ 1/6 of Euler's (demos/demo_stability.py, 162
  and 642 nodes); its gain is second-order accuracy.
* ``semi-implicit``: bending force linearised at X_n with the principal part of the bending
  Hessian of the current surface (the operator's own, Loop, or the mixed bi-Laplacian
  M⁻¹KM⁻¹K; :mod:`vesifem.dynamics.semi_implicit`) and solved implicitly together with the
  tension constraint
  (:meth:`VesicleModel.solve_semi_implicit`); first order, the step is limited by accuracy,
  not by the h³ stiffness.
* ``semi-implicit-2``: variable-step semi-implicit BDF2 (SBDF2). With ω = dt_n/dt_{n-1},
  a = (1 + ω)/(1 + 2ω), the extrapolated geometry X* = (1 + ω)X_n - ωX_{n-1} and
  Y = a[(1 + ω)X_n - ω²/(1 + ω) X_{n-1}], the step is X_{n+1} = Y + a dt v, where v solves the
  semi-implicit saddle system at X* with the bending force at X_{n+1} linearised about X*
  (:meth:`VesicleModel.solve_semi_implicit` with w = a, d = Y - X*); the constraint D v = 0
  holds at every tension node of X*. Second order; BDF2 is L-stable and, as a multistep
  method, keeps its order on stiff problems where one-step extrapolation schemes lose it
  (measured here: Richardson-extrapolated semi-implicit Euler fell to order 1.1-1.3 once the
  step exceeds the explicit limit). One saddle solve per step. Its first two steps are
  Richardson extrapolations of ``semi-implicit``; its local error estimate is Milne's device,
  2/11 |X_{n+1} - X_pred| with X_pred the quadratic extrapolation of the last three states.

Every integrator also offers :meth:`Integrator.step_with_error`: the step with a local error
estimate (max nodal displacement difference, R0 units), by step doubling for the plain schemes
(the result is then the two half steps) and by the built-in pair for ``semi-implicit-2``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np

from vesifem.dynamics.model import SolverError, VelocityField, VesicleModel
from vesifem.dynamics.state import VesicleState, extrapolate


@dataclass
class StepInfo:
    """What a step measured: the velocity field at the start of the step, Krylov iterations and
    residual of the tension solves, fixed-point iterations (trapezoidal), timings, and the
    local error estimate (R0 units; NaN where none was computed)."""

    field: VelocityField
    gmres_iterations: int
    gmres_residual: float
    fixed_point_iterations: int = 0
    fixed_point_increment: float = 0.0
    seconds: float = 0.0
    timings: dict = dc_field(default_factory=dict)
    error_estimate: float = float("nan")


@dataclass(frozen=True)
class StepOptions:
    """Options of the trapezoidal fixed-point iteration."""

    trap_tol: float = 1e-6
    trap_maxiter: int = 30


def _advance(state: VesicleState, X, gamma, dt) -> VesicleState:
    return VesicleState(X, gamma, state.t + dt, state.step + 1)


def _sum_timings(*fields: VelocityField) -> dict:
    out: dict = {}
    for f in fields:
        for k, v in f.timings.items():
            out[k] = out.get(k, 0.0) + v
    return out


def _merge(infos: list[StepInfo], first: VelocityField) -> StepInfo:
    """One StepInfo for several sub-steps (the field is that at the start)."""
    timings: dict = {}
    for i in infos:
        for k, v in i.timings.items():
            timings[k] = timings.get(k, 0.0) + v
    return StepInfo(first, sum(i.gmres_iterations for i in infos),
                    max(i.gmres_residual for i in infos),
                    sum(i.fixed_point_iterations for i in infos),
                    max(i.fixed_point_increment for i in infos), 0.0, timings)


class Integrator:
    """A time-stepping scheme of order ``order`` (see the module docstring)."""

    name = ""
    order = 1
    #: whether the scheme solves the semi-implicit saddle system (dense LU preconditioner)
    uses_saddle_lu = False

    def step(self, model: VesicleModel, state: VesicleState, dt: float,
             options: StepOptions) -> tuple[VesicleState, StepInfo]:
        raise NotImplementedError

    @property
    def error_order(self) -> int:
        """Order of the solution whose local error :meth:`step_with_error` estimates (the
        estimate scales like dt^(error_order + 1))."""
        return self.order

    def step_with_error(self, model: VesicleModel, state: VesicleState, dt: float,
                        options: StepOptions) -> tuple[VesicleState, StepInfo]:
        """Step doubling: two half steps (the result) against one full step; the estimate is
        |X_half - X_full| / (2^p - 1), the local error of the half-step solution."""
        full, i_full = self.step(model, state, dt, options)
        mid, i1 = self.step(model, state, 0.5 * dt, options)
        half, i2 = self.step(model, mid, 0.5 * dt, options)
        info = _merge([i1, i2, i_full], i1.field)
        info.error_estimate = float(np.abs(np.asarray(half.points) - full.points).max()
                                    / (2**self.order - 1))
        return VesicleState(half.points, half.tension, state.t + dt, state.step + 1), info


class Euler(Integrator):
    name, order = "euler", 1

    def step(self, model, state, dt, options):
        f0 = model.solve(state.points, state.tension)
        new = _advance(state, state.points + dt * f0.advection, f0.tension, dt)
        return new, StepInfo(f0, f0.gmres_iterations, f0.gmres_residual,
                             timings=_sum_timings(f0))


class Heun(Integrator):
    name, order = "rk2", 2

    def step(self, model, state, dt, options):
        X = state.points
        f0 = model.solve(X, state.tension)
        f1 = model.solve(X + dt * f0.advection, f0.tension)
        new = _advance(state, X + 0.5 * dt * (f0.advection + f1.advection), f1.tension, dt)
        return new, StepInfo(f0, f0.gmres_iterations + f1.gmres_iterations,
                             max(f0.gmres_residual, f1.gmres_residual),
                             timings=_sum_timings(f0, f1))


class Trapezoidal(Integrator):
    name, order = "trapezoidal", 2

    def step(self, model, state, dt, options):
        X = state.points
        f0 = model.solve(X, state.tension)
        iters, res = f0.gmres_iterations, f0.gmres_residual
        scale = max(float(np.abs(dt * f0.advection).max()), 1e-300)
        Xk = X + dt * f0.advection
        gamma = f0.tension
        fields = [f0]
        inc = np.inf
        fp = 0
        for fp in range(1, options.trap_maxiter + 1):
            fk = model.solve(Xk, gamma)
            fields.append(fk)
            iters += fk.gmres_iterations
            res = max(res, fk.gmres_residual)
            gamma = fk.tension
            Xn = X + 0.5 * dt * (f0.advection + fk.advection)
            inc = float(np.abs(Xn - Xk).max()) / scale
            Xk = Xn
            if not np.isfinite(inc) or inc < options.trap_tol:
                break
        if not (inc < options.trap_tol):
            raise SolverError(
                f"the trapezoidal fixed-point iteration did not converge in {fp} "
                f"iterations (relative increment {inc:.2e} > {options.trap_tol:.0e}); reduce dt "
                "(its step limit is below the explicit one) or use a semi-implicit scheme")
        return _advance(state, Xk, gamma, dt), StepInfo(f0, iters, res, fp, inc,
                                                        timings=_sum_timings(*fields))


#: how many earlier saddle solutions a semi-implicit state keeps for the warm start (the
#: quadratic extrapolation; measured, :meth:`VesicleModel.solve_semi_implicit`)
WARM_START_SOLUTIONS = 3


def _guess(state: VesicleState, t: float) -> np.ndarray | None:
    """The warm start of a saddle solve for a step ending at t (None: none known)."""
    return extrapolate(state.solutions, t)


def _solutions(state: VesicleState, t: float, f: VelocityField) -> tuple:
    """The state's saddle solutions with the step's (ending at t) in front."""
    if f.solution is None:
        return ()
    return ((t, f.solution),) + state.solutions[:WARM_START_SOLUTIONS - 1]


class SemiImplicit(Integrator):
    name, order = "semi-implicit", 1
    uses_saddle_lu = True

    def step(self, model, state, dt, options):
        f0 = model.solve_semi_implicit(state.points, dt, state.tension,
                                       guess=_guess(state, state.t + dt))
        new = _advance(state, state.points + dt * f0.advection, f0.tension, dt)
        new = new.replace(solutions=_solutions(state, state.t + dt, f0))
        return new, StepInfo(f0, f0.gmres_iterations, f0.gmres_residual, timings=f0.timings)


class RichardsonSemiImplicit(Integrator):
    """Richardson extrapolation of :class:`SemiImplicit`, 2 X_{1/2,1/2} - X_1, with the
    estimate |X_{1/2,1/2} - X_1| of the first-order solution's local error: the start-up steps
    of :class:`SBDF2` (second order where the step resolves the stiff modes; beyond, it loses
    order, like every extrapolation or Rosenbrock-type one-step scheme)."""

    name, order = "semi-implicit-richardson", 2
    uses_saddle_lu = True
    base = SemiImplicit()

    @property
    def error_order(self) -> int:
        return self.base.order

    def step_with_error(self, model, state, dt, options):
        full, i_full = self.base.step(model, state, dt, options)
        mid, i1 = self.base.step(model, state, 0.5 * dt, options)
        half, i2 = self.base.step(model, mid, 0.5 * dt, options)
        X = 2.0 * np.asarray(half.points) - np.asarray(full.points)
        info = _merge([i1, i2, i_full], i1.field)
        info.error_estimate = float(np.abs(np.asarray(half.points) - full.points).max())
        return VesicleState(X, half.tension, state.t + dt, state.step + 1), info

    def step(self, model, state, dt, options):
        return self.step_with_error(model, state, dt, options)


#: BDF2's error constant and that of the quadratic extrapolation: the local error of a step is
#: about C/(1 - C) (X_{n+1} - X_pred) with C = -2/9 (Milne's device), 2/11 of the difference.
_MILNE = 2.0 / 11.0


class SBDF2(Integrator):
    """Variable-step semi-implicit BDF2 (module docstring)."""

    name, order = "semi-implicit-2", 2
    uses_saddle_lu = True
    startup = RichardsonSemiImplicit()
    startup_steps = 2

    def step(self, model, state, dt, options):
        return self.step_with_error(model, state, dt, options)

    def step_with_error(self, model, state, dt, options):
        X0 = np.asarray(state.points)
        if len(state.past) < self.startup_steps:
            new, info = self.startup.step_with_error(model, state, dt, options)
            past = ((state.t, X0),) + state.past[:1]
            return VesicleState(new.points, new.tension, new.t, new.step, past), info
        t1, X1 = state.past[0]
        w = dt / (state.t - t1)
        a = (1.0 + w) / (1.0 + 2.0 * w)
        Xs = (1.0 + w) * X0 - w * np.asarray(X1)
        Y = a * ((1.0 + w) * X0 - (w * w / (1.0 + w)) * np.asarray(X1))
        f = model.solve_semi_implicit(Xs, dt, state.tension, weight=a, displacement=Y - Xs,
                                      guess=_guess(state, state.t + dt))
        X = Y + (a * dt) * f.advection
        info = StepInfo(f, f.gmres_iterations, f.gmres_residual, timings=f.timings)
        if len(state.past) >= 2:
            t2, X2 = state.past[1]
            ts, tn = (t2, t1, state.t), state.t + dt
            pred = sum(np.asarray(Xk) * np.prod([(tn - tj) / (tk - tj)
                                                 for j, tj in enumerate(ts) if j != k])
                       for k, (tk, Xk) in enumerate(zip(ts, (X2, X1, X0))))
            info.error_estimate = _MILNE * float(np.abs(X - pred).max())
        past = ((state.t, X0),) + state.past[:1]
        return VesicleState(X, f.tension, state.t + dt, state.step + 1, past,
                            _solutions(state, state.t + dt, f)), info


def restart_history(state: VesicleState) -> VesicleState:
    """The state without its multistep history: the next :class:`SBDF2` step is a start-up
    step (the one-step Richardson scheme with its own error estimate).

    For a change of the discrete right-hand side that the history does not know, i.e. edge
    flips (new operators at the same points): a multistep formula assumes one smooth solution
    through its history, and across a discontinuity of the right-hand side the textbook
    remedy is a restart. Kept across the flips, the history makes the BDF2 step and its
    quadratic predictor treat the new operators' fast transient (the mesh-scale modes relaxing
    to the new connectivity) as an error that shrinks only like dt: measured at v = 0.70,
    Ca = 0.155, tol 6.25e-5 (642 nodes), 503 flips at γ̇t 8.937 and the next attempts'
    estimates 4.8e-4 ... 1.1e-4 from γ̇Δt 4.4e-3 down to 1.2e-5 (the dt-min fault; read as a
    transient of ≈ 2.6e-3 R0 relaxing within ≈ 5e-5 γ̇t); restarted, the start-up step was
    accepted at γ̇Δt 1.3e-5 and the step was back at 2.7e-3 by γ̇t 9.3. The transient's time
    scale is the bending time of the mesh scale, ∝ η h³/κ, so in γ̇t it shrinks with Ca: at
    v = 0.725, Ca = 0.0396, tol 2.5e-4 the restarted run needed accepted steps down to
    γ̇Δt 6.5e-6 (hence the default ``[time] dt_min``). One-step schemes have no history: the
    state is returned as it is. The saddle solutions that warm-start the next solve go too
    (after flips their entries belong to the old connectivity)."""
    return state.replace(past=(), solutions=())


_REGISTRY: dict[str, Integrator] = {i.name: i for i in (Euler(), Heun(), Trapezoidal(),
                                                       SemiImplicit(), SBDF2())}
INTEGRATORS = tuple(_REGISTRY)


def integrator(method: str) -> Integrator:
    """The :class:`Integrator` named ``method`` (one of :data:`INTEGRATORS`)."""
    if method not in _REGISTRY:
        raise ValueError(f"unknown integrator {method!r}; choose one of {INTEGRATORS}")
    return _REGISTRY[method]


def step(model: VesicleModel, state: VesicleState, dt: float, method: str = "euler",
         trap_tol: float = 1e-6, trap_maxiter: int = 30) -> tuple[VesicleState, StepInfo]:
    """Advance ``state`` by ``dt`` with ``method`` (one of :data:`INTEGRATORS`)."""
    if not dt > 0:
        raise ValueError(f"time step must be > 0, got {dt!r}")
    t0 = time.perf_counter()
    new, info = integrator(method).step(model, state, dt, StepOptions(trap_tol, trap_maxiter))
    info.seconds = time.perf_counter() - t0
    return new, info
