"""One accepted step: integrate, check, regularise and correct, check again.

:class:`Stepper` is what the relaxation phase and the main run share: the integrator of the
scene, the post-step corrections (tangential regularisation, area/volume projection) and the
:class:`~vesifem.dynamics.monitor.Monitor`, so that both phases keep the same invariants.

:meth:`Stepper.advance_adaptive` chooses the step from the integrator's local error estimate
(:meth:`~vesifem.dynamics.integrators.Integrator.step_with_error`): a step whose estimate
exceeds ``tol`` (judged before any check of the trial state), or that fails with a fault a
smaller step can cure (a solver that does not converge, NaN, blow-up, an inverted triangle,
drift), is rejected and retried smaller; the next
step is dt · min(grow, max(shrink, safety (tol/err)^(1/(p+1)))), p the order of the estimated
solution. A step that would end past ``t_stop`` (the next output, checkpoint or the end) is
clipped to end exactly there. A step below ``dt_min`` is the fault "dt-min".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vesifem.dynamics.integrators import StepInfo, StepOptions, integrator
from vesifem.dynamics.integrators import step as integrate
from vesifem.dynamics.model import VesicleModel
from vesifem.dynamics.monitor import Monitor, SimulationError, as_fault
from vesifem.dynamics.regularize import restore_area_volume, smooth_surface_points
from vesifem.dynamics.state import VesicleState


@dataclass(frozen=True)
class Corrections:
    """Post-step corrections.

    Attributes:
        smoothing: tangential smoothing rate per simulation time: a step of dt moves the
            fraction β = smoothing × dt of the umbrella vector (0: off).
        length_equalisation: ε of :func:`~vesifem.dynamics.regularize.tangential_smoothing`
            (0: the umbrella alone).
        length_repulsion: its ρ (0: the one-sided spring).
        area0: the total area to restore (None: off).
        volume0: the volume to restore (None: off); both those of the operator
            (:meth:`~vesifem.operators.SurfaceOperator.conserved_measures`), by
            :func:`~vesifem.dynamics.regularize.restore_area_volume`.
    """

    smoothing: float = 0.0
    area0: float | None = None
    volume0: float | None = None
    length_equalisation: float = 0.0
    length_repulsion: float = 0.0

    @property
    def active(self) -> bool:
        return self.smoothing > 0 or self.area0 is not None or self.volume0 is not None


class Stepper:
    """Advances a state by one step of ``dt`` (simulation time) and checks it.

    Args:
        model: the velocity model.
        method, trap_tol, trap_maxiter: integrator (:func:`vesifem.dynamics.integrators.step`).
        corrections: post-step corrections.
        monitor: invariants checked on the surface points after every step.
        time_scale: reported time per simulation time (fault times are reported).
    """

    def __init__(self, model: VesicleModel, method: str, corrections: Corrections,
                 monitor: Monitor, time_scale: float, trap_tol: float = 1e-6,
                 trap_maxiter: int = 30):
        self.model = model
        self.op = model.op
        self.method = method
        self.trap_tol, self.trap_maxiter = trap_tol, trap_maxiter
        self.corrections = corrections
        self.monitor = monitor
        self.time_scale = time_scale
        self.last_drifts = (0.0, 0.0)

    def correct(self, X: np.ndarray, dt: float) -> np.ndarray:
        """Tangential regularisation, then the area/volume projection (each if on)."""
        c = self.corrections
        op = self.op
        if c.smoothing > 0:
            X = smooth_surface_points(op, X, c.smoothing * dt, c.length_equalisation,
                                      c.length_repulsion)
        if c.area0 is not None or c.volume0 is not None:
            X = restore_area_volume(X, op.conserved_measures, c.area0, c.volume0)
        return X

    def advance(self, state: VesicleState, dt: float) -> tuple[VesicleState, StepInfo]:
        """The next accepted state and what the step measured.

        Raises:
            SimulationError: on any fault (see :mod:`vesifem.dynamics.monitor`).
        """
        t_new = (state.t + dt) * self.time_scale
        try:
            new, info = integrate(self.model, state, dt, self.method, self.trap_tol,
                                  self.trap_maxiter)
            vmax = float(np.abs(info.field.velocity).max())
            self.monitor.check_points(self.op.surface_points(new.points), t_new, vmax)
            if self.corrections.active:
                new = new.replace(points=self.correct(np.array(new.points), dt))
            self.last_drifts = self.monitor.accept(self.op.surface_points(new.points), t_new,
                                                   vmax)
        except BaseException as exc:
            fault = as_fault(exc, t_new)
            if fault is None:
                raise
            raise fault from exc
        return new, info


#: Fault reasons a smaller step may cure: an adaptive step that hits one is retried smaller.
RETRY_REASONS = frozenset({"solver", "nan", "blow-up", "inverted", "area-drift",
                           "volume-drift"})


@dataclass(frozen=True)
class StepControl:
    """Adaptive step-size control (simulation time; see the module docstring)."""

    tol: float
    dt_min: float
    dt_max: float
    safety: float = 0.9
    grow: float = 2.0
    shrink: float = 0.2
    retry_shrink: float = 0.25

    def factor(self, err: float, order: int) -> float:
        if err <= 0:
            return self.grow
        return min(self.grow, max(self.shrink, self.safety * (self.tol / err) ** (1 / (order + 1))))


@dataclass(frozen=True)
class Attempt:
    """One tried step: start time and size (simulation time), error estimate, outcome
    ("accepted", "error" for an estimate above tol, or a fault reason)."""

    t: float
    dt: float
    error: float
    outcome: str


def advance_adaptive(stepper: Stepper, state: VesicleState, dt_try: float, t_stop: float,
                     control: StepControl) -> tuple[VesicleState, StepInfo, float, list[Attempt]]:
    """One accepted adaptive step of ``stepper`` (see the module docstring).

    Returns:
        (new state, its StepInfo, the proposed next step, every attempt made).

    Raises:
        SimulationError: a fault no smaller step cures, or "dt-min".
    """
    integ = integrator(stepper.method)
    options = StepOptions(stepper.trap_tol, stepper.trap_maxiter)
    ts = stepper.time_scale
    attempts: list[Attempt] = []
    while True:
        remaining = t_stop - state.t
        clipped = dt_try >= remaining * (1 - 1e-12)
        dt = remaining if clipped else (0.5 * remaining if dt_try > 0.8 * remaining else dt_try)
        if dt < control.dt_min and not clipped:
            raise SimulationError("dt-min", f"the adaptive step fell to {dt * ts:.3g} below "
                                  f"dt_min = {control.dt_min * ts:g} (attempts: "
                                  f"{', '.join(a.outcome for a in attempts[-5:])})",
                                  state.t * ts)
        t_new = t_stop if clipped else state.t + dt
        try:
            new, info = integ.step_with_error(stepper.model, state, dt, options)
            err = info.error_estimate
            if np.isfinite(err) and err > control.tol:
                # rejected on its error estimate before any check of the trial state: a
                # step too large may end anywhere (through the wall, below min_gap),
                # which is no fault of the vesicle
                attempts.append(Attempt(state.t, dt, err, "error"))
                dt_try = dt * control.factor(err, integ.error_order)
                continue
            vmax = float(np.abs(info.field.velocity).max())
            stepper.monitor.check_points(stepper.op.surface_points(new.points), t_new * ts, vmax)
        except BaseException as exc:
            fault = as_fault(exc, t_new * ts)
            if fault is None:
                raise
            if fault.reason not in RETRY_REASONS:
                raise fault from exc
            attempts.append(Attempt(state.t, dt, float("nan"), fault.reason))
            dt_try = dt * control.retry_shrink
            continue
        if not err <= control.tol:  # NaN estimate of a finite state
            attempts.append(Attempt(state.t, dt, err, "error"))
            dt_try = dt * control.factor(err, integ.error_order)
            continue
        try:
            if stepper.corrections.active:
                new = new.replace(points=stepper.correct(np.array(new.points), dt))
            stepper.last_drifts = stepper.monitor.accept(stepper.op.surface_points(new.points),
                                                         t_new * ts, vmax)
        except BaseException as exc:
            fault = as_fault(exc, t_new * ts)
            if fault is None:
                raise
            raise fault from exc
        attempts.append(Attempt(state.t, dt, err, "accepted"))
        dt_next = dt * control.factor(err, integ.error_order)
        if clipped:
            dt_next = max(dt_next, dt_try)
        return (new.replace(t=t_new), info, min(dt_next, control.dt_max), attempts)
