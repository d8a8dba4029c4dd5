"""Running a scene: prepare, step loop, outputs, checkpoints, faults.

``run(scene, out=DIR)`` writes, incrementally (see :mod:`vesifem.dynamics.outputs`):

* ``diagnostics.csv`` - one row per output step (t in reported units, area, volume, reduced
  volume, energy, L1-L3, β, θ, D_xy, h, lift velocity dh/dt, drifts, mesh quality, Krylov
  iterations and residual, step wall time), every quantity of the state at that time;
* ``frames/frame_NNNNNNN.vtu`` and ``vesicle.vtu.series`` (ParaView's file-series index) from
  step 0 on, with point data tension, bending_force, tension_force, velocity of that shape;
* ``checkpoint.npz`` (atomically replaced every ``checkpoint_every``), from which
  ``run(scene, out=DIR, resume=True)`` continues: the result is bitwise identical to an
  uninterrupted run, also when the resumed scene only moves the end time;
* ``summary.json`` (scene, versions, provenance, status, fault, transition time t_tr where β
  crosses 0, timings; ``wall_seconds`` of this process, ``wall_seconds_total`` of all the
  processes of a resumed run, a process killed before its summary counted up to its last
  checkpoint), ``final.vtu`` (the last shape, readable as ``[shape] kind = "file"``)
  and PNG plots.

Faults (:mod:`vesifem.dynamics.monitor`) stop the run with a :class:`SimulationError` naming
what happened and when, after writing ``summary.json``; the last checkpoint is kept. SIGINT
and SIGTERM end it the same way with status "interrupted" (resumable).
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from vesifem.dynamics.integrators import StepInfo, restart_history
from vesifem.dynamics.model import VelocityField, VesicleModel
from vesifem.dynamics.monitor import (
    Interrupted,
    Monitor,
    SimulationError,
    as_fault,
    conserved_measure,
    face_normals,
    mesh_quality,
)
from vesifem.dynamics.outputs import (
    COLUMNS,
    History,
    Progress,
    Writer,
    atomic_write,
    load_checkpoint,
    load_frozen_edges,
    load_preconditioner,
    load_triangles,
    provenance,
    read_diagnostics,
    save_checkpoint,
    transition_time,
    versions,
)
from vesifem.dynamics.prepare import (
    check_memory,
    check_placement,
    icosahedral_nodes,
    initial_mesh,
    place,
    relax,
)
from vesifem.dynamics.regularize import project_area_volume
from vesifem.dynamics.scene import Scene, SceneError
from vesifem.dynamics.state import VesicleState
from vesifem.dynamics.stepper import Attempt, Corrections, StepControl, Stepper, advance_adaptive
from vesifem.geometry import measures
from vesifem.geometry.flips import flip_mesh, new_edges
from vesifem.geometry.mesh import SurfaceMesh
from vesifem.io.tables import read_csv
from vesifem.operators import SurfaceOperator, make_operator

__all__ = ["COLUMNS", "Result", "SimulationError", "initial_mesh", "mesh_quality",
           "read_diagnostics", "run", "transition_time"]

logger = logging.getLogger(__name__)

#: how long (reported units) an edge that flips made stays frozen at most (_Run.flip_edges):
#: cycling flips undo each other at (nearly) the same points, while a mesh being repaired
#: may need an edge flipped again as it moves (with 0.5, the 162-node tank-treading test's
#: smallest angle fell to 14.5° at γ̇t 0.5, below its 15° bound)
FROZEN_SPAN = 0.05

#: the shortest interval (reported units) between two accepted steps that flip edges
#: (_Run.flip_edges): each flip restarts the multistep history and brings the new operators'
#: mesh-scale transient, which the adaptive steps resolve, so flips after every step keep
#: the steps at the transient's scale. Measured on the 2562-node v = 0.725, Ca = 0.043 wall
#: run (tol 2.5e-4, flips below 10°) after its transition, from its checkpoint at γ̇t 6.0:
#: with flips after every step the smallest angle stayed at 8.8-9.9°, ≈ 30 barely
#: non-Delaunay edges flipped after each step and the steps fell to γ̇Δt 7e-4 (GMRES ≈ 90
#: iterations per step on the lagged preconditioner); without flips they were back at 0.03
#: by γ̇t 6.4 (the smallest angle 8.0-8.1°); with this interval three passes (1566, 280 and
#: 369 flips at γ̇t 6.21, 6.25, 6.28) lifted the smallest angle to 11.2°, and the steps grew
#: again from 6e-4 to 6.8e-3 by 6.31. Shorter than FROZEN_SPAN, so that the next flips still
#: leave the edges that the last ones made
FLIP_INTERVAL = 0.025


@dataclass
class Result:
    """Diagnostics table (dict of columns), final state, operator and summary."""

    diagnostics: dict
    state: VesicleState
    operator: object
    summary: dict
    out: Path | None = None
    rows: list = field(default_factory=list)


class FixedSchedule:
    """Constant steps dt (simulation time); rows every ``out_every`` steps and at the end,
    checkpoints every ``ckpt_every`` steps."""

    def __init__(self, scene: Scene):
        self.time_scale = ts = scene.time_scale
        self.dt = scene.time.dt / ts
        self.n_total = scene.steps(scene.time.end, "[time] end")
        self.out_every = scene.steps(scene.output.every, "[output] every")
        self.ckpt_every = scene.steps(scene.output.checkpoint_every, "[output] checkpoint_every")
        self.dt_next = self.dt

    def done(self, state: VesicleState) -> bool:
        return state.step >= self.n_total

    def is_output(self, state: VesicleState) -> bool:
        return state.step % self.out_every == 0 or state.step == self.n_total

    def is_checkpoint(self, state: VesicleState) -> bool:
        return state.step % self.ckpt_every == 0

    def on_output_grid(self, step: int, t: float) -> bool:
        """Whether a row (step, reported t) is one of the regular outputs."""
        return step % self.out_every == 0

    def progress(self, state: VesicleState) -> int:
        return state.step

    @property
    def progress_total(self) -> int:
        return self.n_total

    def advance(self, stepper: Stepper, state: VesicleState):
        new, info = stepper.advance(state, self.dt)
        return new, info, [Attempt(state.t, self.dt, info.error_estimate, "accepted")]


class AdaptiveSchedule:
    """Steps from the local error estimate (:func:`vesifem.dynamics.stepper.advance_adaptive`);
    every step that would pass an output time (a multiple of ``every``), a checkpoint time or
    the end is clipped to end exactly there."""

    def __init__(self, scene: Scene, dt_next: float | None = None):
        self.time_scale = ts = scene.time_scale
        t = scene.time
        self.t_end = t.end / ts
        self.every = scene.output.every / ts
        self.ckpt = scene.output.checkpoint_every / ts
        self.control = StepControl(t.tol, t.dt_min / ts, t.dt_max / ts)
        self.dt_next = t.dt / ts if dt_next is None or not np.isfinite(dt_next) else dt_next

    @staticmethod
    def _on(t: float, period: float) -> bool:
        k = round(t / period)
        return k > 0 and abs(t - k * period) <= 1e-9 * period

    @staticmethod
    def _next(t: float, period: float) -> float:
        return (np.floor(t / period + 1e-9) + 1) * period

    def done(self, state: VesicleState) -> bool:
        return state.t >= self.t_end * (1 - 1e-12)

    def is_output(self, state: VesicleState) -> bool:
        return self._on(state.t, self.every) or self.done(state)

    def is_checkpoint(self, state: VesicleState) -> bool:
        return self._on(state.t, self.ckpt)

    def on_output_grid(self, step: int, t: float) -> bool:
        return self._on(t / self.time_scale, self.every)

    def progress(self, state: VesicleState) -> int:
        return int(np.floor(state.t / self.every + 1e-9))

    @property
    def progress_total(self) -> int:
        return int(np.ceil(self.t_end / self.every - 1e-9))

    def advance(self, stepper: Stepper, state: VesicleState):
        stop = min(self._next(state.t, self.every), self._next(state.t, self.ckpt), self.t_end)
        new, info, self.dt_next, attempts = advance_adaptive(stepper, state, self.dt_next, stop,
                                                             self.control)
        return new, info, attempts


def schedule(scene: Scene, dt_next: float | None = None) -> FixedSchedule | AdaptiveSchedule:
    """The step schedule of a scene (``dt_next``: the adaptive step to resume with)."""
    return AdaptiveSchedule(scene, dt_next) if scene.time.adaptive else FixedSchedule(scene)


def _model_kwargs(scene: Scene) -> dict[str, Any]:
    m = scene.model
    return dict(viscosity=m.viscosity, gmres_rtol=m.gmres_rtol,
                area_relaxation=m.area_relaxation, volume_constraint=m.volume_constraint,
                bem_options=scene.bem_options(), tangential_motion=m.tangential_motion)


def _build(scene: Scene) -> tuple[SurfaceMesh, SurfaceOperator]:
    """Mesh and operator, after the cheap checks (memory from the node count, placement)."""
    if scene.shape.kind != "file":
        check_memory(scene, icosahedral_nodes(scene.shape.level))
    mesh = initial_mesh(scene)
    check_memory(scene, mesh.n_points)
    check_placement(place(np.asarray(mesh.points), mesh.triangles, scene), scene)
    return mesh, make_operator(scene.model.operator, mesh, kappa=scene.model.kappa)


def _initial_state(scene: Scene, mesh: SurfaceMesh,
                   op: SurfaceOperator) -> tuple[VesicleState, History]:
    """Relaxed, placed initial state and the run's references."""
    X0 = relax(scene, op, op.fit_control_points(np.asarray(mesh.points)), _model_kwargs(scene))
    P0 = place(op.surface_points(X0), mesh.triangles, scene)
    check_placement(P0, scene)
    s0 = measures(P0, mesh.triangles)
    state = VesicleState(op.fit_control_points(P0), np.zeros(op.tension_nodes.size), 0.0, 0)
    area0, volume0 = op.conserved_measures(state.points)[:2]
    return state, History(area0, volume0, s0.height, 0.0, np.nan, np.nan)


def _point_data(op: SurfaceOperator, vf: VelocityField) -> dict:
    """Nodal fields at the surface nodes (Loop coefficients mapped to their values)."""
    return {"tension": op.tension_at_nodes(vf.tension),
            "bending_force": op.values_at_nodes(vf.bending_force),
            "tension_force": op.values_at_nodes(vf.tension_force),
            "velocity": vf.collocation_velocity}


@contextmanager
def _signals():
    """SIGTERM raises :class:`Interrupted` while a run is stepping (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


class _Run:
    """The state of one run between steps: what to write, when, and the summary."""

    def __init__(self, scene: Scene, plan: FixedSchedule | AdaptiveSchedule, mesh: SurfaceMesh,
                 op: SurfaceOperator,
                 out: Path | None, progress: bool, t_start: float):
        self.scene, self.plan, self.mesh, self.op, self.out = scene, plan, mesh, op, out
        self.t_start = t_start
        self.show_progress = progress
        self.rows: list[dict] = []
        self.timing = {"bending": 0.0, "bem": 0.0, "tension": 0.0, "io": 0.0, "remesh": 0.0}
        self.initial_triangles = mesh.triangles
        self.flips = 0  # edge flips made by this process
        self.frozen_edges = np.zeros((0, 2), dtype=np.int64)  # made by recent flips
        self.krylov_iterations = 0  # GMRES iterations of this process's accepted steps
        self.writer: Writer | None = None
        self.pending_frame: tuple[int, float, np.ndarray] | None = None
        self.last_dt = 0.0
        self.t_cross: float | None = None  # when β first crossed 0 (reported units)
        self.beta_prev = np.nan            # β of the last accepted state
        self.rejected = 0
        self.step_log: list = []  # (Attempt, β after it) of this process
        self.earlier_seconds = 0.0  # wall time of the processes before a resume
        self.summary: dict = {"scene": scene.to_dict(), "versions": versions(),
                              "status": "running", "time_unit": scene.time_label,
                              "nodes": int(mesh.n_points)}

    # -- set-up ----------------------------------------------------------------------------
    def start(self, resume: bool) -> None:
        scene, op, plan = self.scene, self.op, self.plan
        ckpt = self.out / "checkpoint.npz" if self.out is not None else None
        if resume:
            if ckpt is None or not ckpt.exists():
                raise SceneError(f"no checkpoint to resume from in {self.out}")
            self.state, self.history = load_checkpoint(ckpt)
            tri = load_triangles(ckpt)
            if tri is not None:  # edge flips had changed the connectivity
                self.rebuild(tri, self.state)
            self.frozen_edges = load_frozen_edges(ckpt)
            self.summary["resumed_from_step"] = self.state.step
            # a process killed after its last checkpoint wrote no summary: the checkpoint
            # then holds the later total (what it ran after that checkpoint is lost)
            self.earlier_seconds = max(_earlier_seconds(ckpt.with_name("summary.json")),
                                       self.history.wall_seconds)
            logger.info("resuming at step %d (t = %g)", self.state.step,
                        self.state.t * plan.time_scale)
            self.plan = plan = schedule(scene, self.history.dt_next)
        else:
            self.state, self.history = _initial_state(scene, self.mesh, op)
        self.rejected = int(self.history.rejected)
        self.make_stepper()
        snapshot = load_preconditioner(ckpt) if resume and ckpt is not None else None
        if snapshot is not None:
            t0 = time.perf_counter()
            self.model.restore_preconditioner(snapshot)
            logger.info("rebuilt %d lagged factorisation(s) in %.1f s",
                        len(snapshot["precond_meta"]), time.perf_counter() - t0)
        self.summary["provenance"] = provenance(self.model.bem_options)
        op = self.op
        P = op.surface_points(self.state.points)
        self.writer = (Writer(self.out, scene, self.mesh, plan.on_output_grid,
                              (self.state.step, self.state.t * plan.time_scale) if resume
                              else None)
                       if self.out is not None else None)
        if resume:  # the steps before the checkpoint (the writer dropped any after it)
            t_end, beta, _, _ = self._attempts()
            self.t_cross = transition_time(t_end, beta) if t_end.size > 1 else None
            self.beta_prev = float(beta[-1]) if beta.size else np.nan
        if self.state.step == 0 or plan.on_output_grid(self.state.step,
                                                       self.state.t * plan.time_scale):
            self.pending_frame = (self.state.step, self.state.t * plan.time_scale, P)
        if not resume:
            initial = Attempt(self.state.t, 0.0, np.nan, "initial")
            beta0 = measures(P, self.mesh.triangles).beta
            self.beta_prev = beta0
            self.step_log.append((initial, beta0))
            if self.writer is not None:
                self.writer.attempts([initial], plan.time_scale, beta0)
            self.checkpoint()

    def make_stepper(self) -> None:
        """Model, monitor and stepper on the current mesh and operator."""
        scene, m, h = self.scene, self.scene.model, self.history
        self.model = VesicleModel(self.op, wall=m.wall, shear_rate=scene.shear_rate,
                                  **_model_kwargs(scene))
        if np.isfinite(h.reference_area):
            self.model.reference_area = h.reference_area
        self.model.reference_volume = h.volume0
        P = self.op.surface_points(self.state.points)
        monitor = Monitor(scene.stop, m.wall, self.mesh.triangles, h.area0, h.volume0,
                          face_normals(P, np.asarray(self.mesh.corners)),
                          conserved_measure(self.op), self.op.control_net)
        corrections = Corrections(m.regularize * self.plan.time_scale,
                                  h.area0 if m.area_correction else None,
                                  h.volume0 if m.volume_correction else None,
                                  m.length_equalisation, m.length_repulsion)
        self.stepper = Stepper(self.model, scene.time.integrator, corrections, monitor,
                               self.plan.time_scale, scene.time.trap_tol,
                               scene.time.trap_maxiter)

    def rebuild(self, triangles: np.ndarray, state: VesicleState) -> None:
        """The mesh with new connectivity on the nodes of ``state`` and its operator."""
        self.mesh = SurfaceMesh(np.asarray(state.points), triangles)
        self.op = make_operator(self.scene.model.operator, self.mesh,
                                kappa=self.scene.model.kappa)
        if self.writer is not None:
            self.writer.mesh = self.mesh

    def flip_edges(self) -> None:
        """Edge flips after an accepted step whose smallest angle is below ``[model]
        flip_angle`` (:mod:`vesifem.geometry.flips`), at least :data:`FLIP_INTERVAL` after the
        last ones (``History.flipped_at``, checkpointed); the area and volume are then restored
        as after a step, the operator and model rebuilt and the multistep history restarted.

        An edge that flips made is not flipped again while the smallest angle stays below
        ``flip_angle``, for at most :data:`FROZEN_SPAN` (reported units; ``frozen_edges``
        and ``History.frozen_since``, checkpointed): on the curved mesh flips can cycle,
        each one a Delaunay improvement of its own pair of triangles, and did, after every
        step, each time restarting the history (measured: v = 0.725, Ca = 0.035, tol 2.5e-4,
        smallest angle 9.93°, the same two edges flipped back and forth after every step
        from γ̇t 4.0 on, the steps down to γ̇Δt 3.6e-5; with only the last flips' edges
        frozen, two such pairs alternated)."""
        limit = self.scene.model.flip_angle
        if limit <= 0:
            return
        P = np.asarray(self.state.points)
        t_rep = self.state.t * self.plan.time_scale
        below = mesh_quality(P, np.asarray(self.mesh.corners))[0] < limit
        if len(self.frozen_edges) and (not below or t_rep >= self.history.frozen_since
                                       + FROZEN_SPAN * (1 - 1e-12)):
            self.frozen_edges = np.zeros((0, 2), dtype=np.int64)
        if not below or t_rep < self.history.flipped_at + FLIP_INTERVAL * (1 - 1e-12):
            return
        t0 = time.perf_counter()
        P, tri, n = flip_mesh(P, self.mesh.triangles, frozen=self.frozen_edges)
        if n:
            self.flips += n
            self.history = replace(self.history, flipped_at=t_rep)
            if not len(self.frozen_edges):
                self.history = replace(self.history, frozen_since=t_rep)
            reference_area = self.model.reference_area
            # the saddle LU of the old connectivity has the same unknowns: still a good
            # preconditioner, kept instead of refactorising at every flip
            lagged = self.model.preconditioner
            lagged.forget_geometry()  # built on the old connectivity: not rebuildable
            c = self.stepper.corrections
            if c.area0 is not None or c.volume0 is not None:
                P = project_area_volume(P, tri, c.area0, c.volume0)
            self.state = self.state.replace(points=P)  # curved meshes moved edge nodes
            before = self.mesh.topology.edges
            self.rebuild(tri, self.state)
            self.frozen_edges = np.unique(np.concatenate(
                [self.frozen_edges, new_edges(before, self.mesh.topology.edges)]), axis=0)
            self.make_stepper()
            self.model.reference_area = reference_area
            self.model.preconditioner = lagged
            # the flips changed the discrete operators, the right-hand side of the ODE: a
            # multistep scheme restarts from its one-step start-up (restart_history)
            self.state = restart_history(self.state)
        self.timing["remesh"] += time.perf_counter() - t0

    def flips_changed(self) -> bool:
        """Whether edge flips changed the connectivity from the run's initial mesh."""
        return not np.array_equal(self.mesh.triangles, self.initial_triangles)

    # -- pieces of a step ------------------------------------------------------------------
    def checkpoint(self) -> None:
        """Save the state and the geometry of the lagged factorisations, which a resumed run
        rebuilds; where they cannot be rebuilt (kept across edge flips), the next
        semi-implicit step refactorises instead, as a resumed run does."""
        if self.out is None:
            return
        t0 = time.perf_counter()
        ref = self.model.reference_area
        self.history = replace(self.history,
                               reference_area=ref if ref is not None else np.nan,
                               dt_next=self.plan.dt_next, rejected=self.rejected,
                               wall_seconds=self.earlier_seconds
                               + time.perf_counter() - self.t_start)
        snapshot = self.model.preconditioner_snapshot()
        save_checkpoint(self.out / "checkpoint.npz", self.state, self.history,
                        self.mesh.triangles if self.flips_changed() else None, snapshot,
                        self.frozen_edges)
        if snapshot is None:
            self.model.invalidate_preconditioner()
        self.timing["io"] += time.perf_counter() - t0

    def write_pending_frame(self, vf: VelocityField) -> None:
        """The frame of the last output state, with the fields computed at it."""
        if self.pending_frame is None or self.writer is None or not self.scene.output.vtu:
            self.pending_frame = None
            return
        t0 = time.perf_counter()
        step, t, P = self.pending_frame
        self.writer.frame(step, t, P, _point_data(self.op, vf))
        self.pending_frame = None
        self.timing["io"] += time.perf_counter() - t0

    def note_beta(self, t0: float, t1: float, beta: float) -> None:
        """Track the first crossing of β through 0 over the accepted step [t0, t1] (reported
        units; linear interpolation, as :func:`transition_time`)."""
        b0 = self.beta_prev
        if self.t_cross is None and b0 < 0 <= beta:
            self.t_cross = t0 - b0 * (t1 - t0) / (beta - b0)
        self.beta_prev = beta

    def record(self, info: StepInfo, t_step: float) -> str | None:
        """The diagnostics row of the current state; the reason to stop here, if any
        (``[stop] energy_rate`` or ``after_transition``)."""
        t_io = time.perf_counter()
        st, op, h = self.state, self.op, self.history
        P = op.surface_points(st.points)
        s = measures(P, self.mesh.triangles)
        da, dv = s.area / h.area0 - 1, s.volume / h.volume0 - 1
        amin, ratio = mesh_quality(P, np.asarray(self.mesh.corners))
        t_rep = st.t * self.plan.time_scale
        lift = (s.height - h.h_prev) / (t_rep - h.t_prev) if t_rep > h.t_prev else 0.0
        energy = op.energy(st.points)
        row = dict(t=t_rep, step=st.step, area=s.area, volume=s.volume,
                   reduced_volume=s.reduced_volume, energy=energy, L1=s.axes[0], L2=s.axes[1],
                   L3=s.axes[2], beta=s.beta, theta=s.theta, taylor_dxy=s.taylor_dxy,
                   height=s.height, lift_velocity=lift, area_drift=da, volume_drift=dv,
                   min_angle_deg=amin, edge_ratio=ratio, gmres_iterations=info.gmres_iterations,
                   solver_residual=info.gmres_residual, step_seconds=t_step,
                   bending_s=info.timings.get("bending", 0.0), bem_s=info.timings.get("bem", 0.0),
                   tension_s=info.timings.get("tension", 0.0), io_s=0.0,
                   dt=self.last_dt * self.plan.time_scale, rejected=self.rejected,
                   error_estimate=info.error_estimate)
        self.pending_frame = (st.step, t_rep, P)
        if self.writer is not None:
            row["io_s"] = time.perf_counter() - t_io
            self.writer.row(row)
        self.rows.append(row)
        self.progress.postfix.update(beta=f"{s.beta:+.4f}", h=f"{s.height:.3f}")
        rate = (abs(energy - h.e_prev) / (t_rep - h.t_prev) / energy
                if np.isfinite(h.e_prev) and t_rep > h.t_prev else np.inf)
        self.history = replace(h, h_prev=s.height, t_prev=t_rep, e_prev=energy)
        self.timing["io"] += time.perf_counter() - t_io
        er, after = self.scene.stop.energy_rate, self.scene.stop.after_transition
        if er > 0 and rate < er:
            logger.info("energy rate %.2e below %.2e: stopping", rate, er)
            return "energy-rate"
        if after > 0 and self.t_cross is not None and t_rep >= self.t_cross + after * (1 - 1e-9):
            logger.info("%g after the transition at %.4g: stopping", after, self.t_cross)
            return "after-transition"
        return None

    # -- the loop --------------------------------------------------------------------------
    def loop(self, max_steps: int | None) -> None:
        plan = self.plan
        self.progress = Progress(plan.progress_total, plan.progress(self.state),
                                 self.scene.name, self.show_progress)
        try:
            while not plan.done(self.state) and (max_steps is None
                                                 or self.state.step < max_steps):
                t0 = time.perf_counter()
                before = self.state
                self.state, info, attempts = plan.advance(self.stepper, self.state)
                self.last_dt = self.state.t - before.t
                self.krylov_iterations += int(info.gmres_iterations)
                self.flip_edges()
                self.rejected += sum(a.outcome != "accepted" for a in attempts)
                beta = measures(self.op.surface_points(self.state.points),
                                self.mesh.triangles).beta
                self.step_log.extend((a, beta if a.outcome == "accepted" else np.nan)
                                     for a in attempts)
                self.note_beta(before.t * plan.time_scale, self.state.t * plan.time_scale, beta)
                if self.writer is not None:
                    self.writer.attempts(attempts, plan.time_scale, beta)
                self.write_pending_frame(info.field)
                for k in self.timing:
                    self.timing[k] += info.timings.get(k, 0.0)
                stop = None
                if plan.is_output(self.state):
                    stop = self.record(info, time.perf_counter() - t0)
                self.progress.update(plan.progress(self.state))
                if stop is not None:
                    self.summary["stopped_by"] = stop
                    break
                if plan.is_checkpoint(self.state):
                    self.checkpoint()
        finally:
            self.progress.close()

    def final_frame(self) -> None:
        """The last output state's frame: one more (explicit) solve at that shape."""
        if self.pending_frame is not None and self.writer is not None and self.scene.output.vtu:
            self.write_pending_frame(self.model.solve(self.state.points, self.state.tension))

    def _attempts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """End times and β of the accepted steps, accepted step sizes (reported units), and
        the outcomes of the rejected attempts, over the whole run (steps.csv) or this process
        (no output directory)."""
        ts = self.plan.time_scale
        if self.out is not None and (self.out / "steps.csv").exists():
            att = read_csv(self.out / "steps.csv")
            acc = [a for a in att if a["outcome"] in ("accepted", "initial")]
            t_end = np.array([float(a["t"]) + float(a["dt"]) for a in acc])
            beta = np.array([float(a["beta"]) for a in acc])
            dts = np.array([float(a["dt"]) for a in acc if a["outcome"] == "accepted"])
            rejected = [a["outcome"] for a in att if a["outcome"] not in ("accepted", "initial")]
        else:
            acc2 = [(a, b) for a, b in self.step_log if a.outcome in ("accepted", "initial")]
            t_end = np.array([(a.t + a.dt) * ts for a, _ in acc2])
            beta = np.array([b for _, b in acc2])
            dts = np.array([a.dt * ts for a, _ in acc2 if a.outcome == "accepted"])
            rejected = [a.outcome for a, _ in self.step_log
                        if a.outcome not in ("accepted", "initial")]
        return t_end, beta, dts, rejected

    def _step_statistics(self, dts: np.ndarray, rejected: list[str]) -> dict:
        out: dict = {"adaptive": self.scene.time.adaptive, "accepted": int(dts.size),
                     "rejected": len(rejected),
                     "rejected_by": {r: rejected.count(r) for r in sorted(set(rejected))}}
        if dts.size:
            out.update(dt_min=float(dts.min()), dt_median=float(np.median(dts)),
                       dt_max=float(dts.max()))
        return out

    def finish(self, status: str, error: SimulationError | None = None) -> dict:
        s = self.summary
        s["status"] = status
        if status == "completed":
            s.setdefault("stopped_by", "end")
        if error is not None:
            s["error"] = {"reason": error.reason, "message": str(error), "t": error.t}
        diag = {c: np.array([r[c] for r in self.rows], float) for c in COLUMNS} \
            if self.rows else {}
        if self.out is not None and (self.out / "diagnostics.csv").exists():
            diag = read_diagnostics(self.out / "diagnostics.csv")
        st = getattr(self, "state", None)
        t_end, beta, dts, rejected = self._attempts()
        # t_tr from β after every accepted step (finer than the rows), from t = 0
        s["transition_time"] = transition_time(t_end, beta) if t_end.size > 1 else None
        s["steps"] = int(st.step) if st is not None else 0
        s["edge_flips"] = self.flips  # made by this process
        model = getattr(self, "model", None)
        s["solver"] = {"gmres_iterations": self.krylov_iterations,  # this process, accepted
                       "factorisations": (model.preconditioner.factorisations
                                          if model is not None else 0)}
        s["t_final"] = float(st.t * self.plan.time_scale) if st is not None else 0.0
        s["wall_seconds"] = time.perf_counter() - self.t_start
        s["wall_seconds_total"] = self.earlier_seconds + s["wall_seconds"]
        s["timings_seconds"] = self.timing
        s["time_stepping"] = self._step_statistics(dts, rejected)
        if self.out is not None:
            atomic_write(self.out / "summary.json", json.dumps(s, indent=1, default=float))
            if st is not None:
                from vesifem.io import write_mesh

                write_mesh(self.out / "final.vtu",
                           self.mesh.with_points(self.op.surface_points(st.points)))
            if self.scene.output.plots and diag and len(diag["t"]) > 1:
                from vesifem.io.plots import plot_diagnostics

                plot_diagnostics(diag, self.out, self.scene.time_label)
        return diag


def _earlier_seconds(summary: Path) -> float:
    """Wall seconds of the run's earlier processes (0 if unknown: killed before any summary)."""
    try:
        s = json.loads(summary.read_text())
    except (OSError, ValueError):
        return 0.0
    return float(s.get("wall_seconds_total", s.get("wall_seconds", 0.0)))


def check_resume(scene: Scene, out: Path) -> Scene:
    """The scene a resumed run continues: the stored one, or ``scene`` if it differs from the
    stored one only in its end time (SceneError otherwise)."""
    stored = Scene.from_toml(out / "scene.toml")
    if scene is None:
        return stored
    if not stored.same_except_end(scene):
        raise SceneError(f"the scene differs from the one of the run in {out} in more than "
                         "[time] end; a resumed run may only move its end time")
    return scene


def run(scene: Scene, out=None, resume: bool = False, progress: bool = True,
        max_steps: int | None = None) -> Result:
    """Run ``scene``; write outputs to ``out`` (a directory) if given.

    Args:
        scene: the set-up.
        out: output directory (created); None keeps everything in memory.
        resume: continue from ``out/checkpoint.npz``; ``scene`` may differ from the stored
            one only in [time] end (use :func:`check_resume`).
        progress: show progress (a tqdm bar on a terminal, plain lines otherwise).
        max_steps: stop after this many steps (tests and benchmarks).

    Raises:
        SceneError: bad input found before stepping (memory, placement, mesh file: MeshError).
        SimulationError: on a fault (after writing the summary; the checkpoint is kept).
    """
    t_start = time.perf_counter()
    out = Path(out) if out is not None else None
    plan = schedule(scene)
    mesh, op = _build(scene)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    r = _Run(scene, plan, mesh, op, out, progress, t_start)
    try:
        with _signals():
            r.start(resume)
            r.loop(max_steps)
            r.final_frame()
    except SceneError:
        raise
    except BaseException as exc:
        fault = as_fault(exc, r.state.t * plan.time_scale if hasattr(r, "state") else 0.0)
        if fault is None:
            raise
        logger.info("run stopped: %s", fault)
        r.finish("interrupted" if fault.reason == "interrupted" else "failed", fault)
        raise fault from exc
    diag = r.finish("completed")
    return Result(diag, r.state, r.op, r.summary, out, r.rows)
