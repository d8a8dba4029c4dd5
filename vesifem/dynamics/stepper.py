"""One accepted step: integrate, check, regularise and correct, check again.

:class:`Stepper` is what the relaxation phase and the main run share: the integrator of the
scene, the post-step corrections (tangential regularisation, volume correction) and the
:class:`~vesifem.dynamics.monitor.Monitor`, so that both phases keep the same invariants.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vesifem.dynamics.integrators import StepInfo
from vesifem.dynamics.integrators import step as integrate
from vesifem.dynamics.model import VesicleModel
from vesifem.dynamics.monitor import Monitor, as_fault
from vesifem.dynamics.regularize import project_area_volume, tangential_smoothing
from vesifem.dynamics.state import VesicleState


@dataclass(frozen=True)
class Corrections:
    """Post-step corrections.

    Attributes:
        smoothing: fraction β of the tangential umbrella move per step (0: off).
        area0: the total area to restore (None: off).
        volume0: the volume to restore (None: off); both by
            :func:`~vesifem.dynamics.regularize.project_area_volume`.
    """

    smoothing: float = 0.0
    area0: float | None = None
    volume0: float | None = None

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

    def correct(self, X: np.ndarray) -> np.ndarray:
        """Tangential regularisation, then the area/volume projection (each if on)."""
        c = self.corrections
        op = self.op
        if c.smoothing > 0:
            X = tangential_smoothing(op.mesh, X, c.smoothing, surface=op.surface_points(X))
        if c.area0 is not None or c.volume0 is not None:
            P = project_area_volume(op.surface_points(X), op.mesh.triangles, c.area0, c.volume0)
            X = op.fit_control_points(P)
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
                new = new.replace(points=self.correct(np.array(new.points)))
            self.last_drifts = self.monitor.accept(self.op.surface_points(new.points), t_new,
                                                   vmax)
        except BaseException as exc:
            fault = as_fault(exc, t_new)
            if fault is None:
                raise
            raise fault from exc
        return new, info
