"""Running a scene: initial shape, time loop, diagnostics, outputs, checkpoints, faults.

``run(scene, out=DIR)`` writes, incrementally:

* ``diagnostics.csv`` - one row per output step (t in reported units, area, volume, reduced
  volume, energy, L1-L3, β, θ, D_xy, h, lift velocity dh/dt, drifts, mesh quality, Krylov
  iterations and residual, step wall time);
* ``frames/frame_NNNNN.vtu`` and ``vesicle.vtu.series`` (ParaView's file-series index) with
  point data tension, bending_force, tension_force, velocity;
* ``checkpoint.npz`` (atomically replaced every ``checkpoint_every``), from which
  ``run(scene, out=DIR, resume=True)`` continues exactly where it stopped;
* ``summary.json`` (scene, versions, status, transition time t_tr where β crosses 0, timings),
  ``final.vtu`` (the last shape, readable as ``[shape] kind = "file"``) and PNG plots.

Faults (NaN or blow-up, area or volume drift beyond tolerance, inverted triangles, a node on
or below the wall or a gap below ``min_gap``, a solver that does not converge) stop the run with
a :class:`SimulationError` that names what happened and when; the last checkpoint is kept.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vesifem.bem import WallContactError
from vesifem.conventions import WALL_AXIS
from vesifem.dynamics.integrators import step as integrate
from vesifem.dynamics.model import SolverError, VesicleModel
from vesifem.dynamics.scene import Scene
from vesifem.dynamics.state import VesicleState
from vesifem.geometry import measures, spheroid_for_reduced_volume
from vesifem.geometry.mesh import MeshError, SurfaceMesh
from vesifem.io.tables import read_csv
from vesifem.operators import make_operator

logger = logging.getLogger(__name__)

COLUMNS = ["t", "step", "area", "volume", "reduced_volume", "energy", "L1", "L2", "L3", "beta",
           "theta", "taylor_dxy", "height", "lift_velocity", "area_drift", "volume_drift",
           "min_angle_deg", "edge_ratio", "gmres_iterations", "solver_residual", "step_seconds",
           "bending_s", "bem_s", "tension_s", "io_s"]


class SimulationError(RuntimeError):
    """A run stopped on a fault; ``t`` is the reported time, ``reason`` a short tag."""

    def __init__(self, reason: str, message: str, t: float):
        super().__init__(f"{message} (at {t:.6g})")
        self.reason = reason
        self.t = t


@dataclass
class Result:
    """Diagnostics table (dict of columns), final state, operator and summary."""

    diagnostics: dict
    state: VesicleState
    operator: object
    summary: dict
    out: Path | None = None
    rows: list = field(default_factory=list)


# -- initial shape -----------------------------------------------------------------------------


def _stretch_preserving(mesh: SurfaceMesh, eps: float) -> np.ndarray:
    """Points stretched by 1 + eps along x, with y and z scaled to keep area and volume."""
    from scipy.optimize import fsolve

    from vesifem.geometry import area_volume

    P = np.asarray(mesh.points)
    c = P.mean(axis=0)
    A0, V0 = area_volume(P, mesh.triangles)

    def res(s):
        Q = c + (P - c) * np.array([1 + eps, s[0], s[1]])
        A, V = area_volume(Q, mesh.triangles)
        return [A / A0 - 1, V / V0 - 1]

    s, _, ok, msg = fsolve(res, [1 - eps / 2, 1 - eps / 2], full_output=True, xtol=1e-13)
    if ok != 1 or np.abs(res(s)).max() > 1e-10:
        raise ValueError(f"cannot elongate by {eps} keeping area and volume: {msg}")
    return c + (P - c) * np.array([1 + eps, s[0], s[1]])


def initial_mesh(scene: Scene) -> SurfaceMesh:
    """The initial surface (nodes on the surface), centred at (0, h0, 0) (wall) or 0."""
    from vesifem.analysis.bending import ellipsoid_meshes
    from vesifem.io import read_mesh

    sh = scene.shape
    order = 2 if scene.model.operator == "fem-p2" else 1
    if sh.kind == "file":
        mesh, _ = read_mesh(scene.resolve(sh.file))
        if mesh.order != order:
            raise MeshError(f"{sh.file}: order-{mesh.order} mesh, but operator "
                            f"{scene.model.operator} needs order {order}")
    else:
        a, _, c = spheroid_for_reduced_volume(sh.reduced_volume, sh.kind)
        # oblate: flat on the wall (short axis along y); prolate: long axis along the flow
        axes = np.array([a, c, a]) if sh.kind == "oblate" else np.array([c, a, a])
        mesh = ellipsoid_meshes(axes, sh.level - (1 if order == 2 else 0), order)
    s = measures(mesh.points, mesh.triangles)
    # R0 = 1 exactly for the discrete surface, centroid at the origin
    P = (np.asarray(mesh.points) - s.centroid) / s.r0
    mesh = mesh.with_points(P)
    if sh.perturbation:
        mesh = mesh.with_points(_stretch_preserving(mesh, sh.perturbation))
    return mesh


def place(points: np.ndarray, mesh: SurfaceMesh, scene: Scene) -> np.ndarray:
    s = measures(points, mesh.triangles)
    target = np.zeros(3)
    if scene.model.wall:
        target[WALL_AXIS] = scene.model.height
    return points - s.centroid + target


# -- mesh quality and faults -------------------------------------------------------------------


def mesh_quality(P: np.ndarray, corners: np.ndarray) -> tuple[float, float]:
    """Minimum triangle angle (degrees) and max/min edge-length ratio of the flat corners."""
    p = P[corners]
    e = [p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]]
    ln = np.stack([np.linalg.norm(x, axis=1) for x in e], axis=1)
    ang = []
    for i in range(3):
        a, b = -e[(i + 2) % 3], e[i]
        cosv = np.einsum("ij,ij->i", a, b) / (ln[:, (i + 2) % 3] * ln[:, i])
        ang.append(np.degrees(np.arccos(np.clip(cosv, -1, 1))))
    return float(np.min(ang)), float(ln.max() / ln.min())


def _normals(P, corners):
    p = P[corners]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


class _Monitor:
    """Checks invariants after every step; raises SimulationError on a fault."""

    def __init__(self, scene: Scene, mesh: SurfaceMesh, area0: float, volume0: float,
                 normals0: np.ndarray):
        self.scene = scene
        self.corners = np.asarray(mesh.corners)
        self.area0, self.volume0 = area0, volume0
        self.normals = normals0

    def check(self, P: np.ndarray, t: float, vmax: float, update: bool = True) -> None:
        st = self.scene.stop
        if not np.isfinite(P).all() or not np.isfinite(vmax):
            raise SimulationError("nan", "NaN or infinite node coordinates or velocity", t)
        if vmax > st.max_velocity:
            raise SimulationError("blow-up", f"velocity {vmax:.3g} exceeds max_velocity "
                                  f"{st.max_velocity:g}: numerical blow-up (reduce dt or use "
                                  "the semi-implicit integrator)", t)
        n = _normals(P, self.corners)
        flipped = np.einsum("ij,ij->i", n, self.normals) <= 0
        if flipped.any():
            raise SimulationError("inverted", f"{int(flipped.sum())} triangle(s) inverted "
                                  f"(first: triangle {int(np.flatnonzero(flipped)[0])})", t)
        if update:
            self.normals = n
        if self.scene.model.wall:
            ymin = float(P[:, WALL_AXIS].min())
            if ymin <= 0:
                raise SimulationError("wall", f"a node crossed the wall y = 0 (y = {ymin:.3g})",
                                      t)
            if ymin < st.min_gap:
                raise SimulationError("gap", f"gap to the wall {ymin:.3g} below min_gap "
                                      f"{st.min_gap:g}", t)

    def drifts(self, area: float, volume: float, t: float) -> tuple[float, float]:
        da, dv = area / self.area0 - 1, volume / self.volume0 - 1
        st = self.scene.stop
        if abs(da) > st.area_tol:
            raise SimulationError("area-drift", f"area drift {da:+.2%} beyond area_tol "
                                  f"{st.area_tol:.1%}", t)
        if abs(dv) > st.volume_tol:
            raise SimulationError("volume-drift", f"volume drift {dv:+.2%} beyond volume_tol "
                                  f"{st.volume_tol:.1%}", t)
        return da, dv


# -- outputs -----------------------------------------------------------------------------------


def _atomic_write(path: Path, data: bytes | str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def versions() -> dict:
    import numba
    import scipy

    import vesifem

    out = {"vesifem": vesifem.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
           "numba": numba.__version__}
    try:
        import dolfinx

        out["dolfinx"] = dolfinx.__version__
    except ImportError:  # pragma: no cover
        pass
    return out


def transition_time(t: np.ndarray, beta: np.ndarray) -> float | None:
    """First time β crosses 0 from below (linear interpolation), or None."""
    t, beta = np.asarray(t, float), np.asarray(beta, float)
    idx = np.flatnonzero((beta[:-1] < 0) & (beta[1:] >= 0))
    if idx.size == 0:
        return None
    i = idx[0]
    return float(t[i] - beta[i] * (t[i + 1] - t[i]) / (beta[i + 1] - beta[i]))


class _Writer:
    def __init__(self, out: Path, scene: Scene, mesh: SurfaceMesh, resume_step: int | None):
        self.out = out
        self.scene = scene
        self.mesh = mesh
        (out / "frames").mkdir(parents=True, exist_ok=True)
        self.csv_path = out / "diagnostics.csv"
        self.series_path = out / "vesicle.vtu.series"
        self.frames: list[dict] = []
        if resume_step is None:
            with open(self.csv_path, "w", newline="") as f:
                csv.writer(f).writerow(COLUMNS)
        else:  # keep the rows up to the checkpoint
            rows = read_csv(self.csv_path)
            keep = [r for r in rows if int(float(r["step"])) <= resume_step]
            with open(self.csv_path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=COLUMNS)
                w.writeheader()
                w.writerows(keep)
            if self.series_path.exists():
                s = json.loads(self.series_path.read_text())
                self.frames = [fr for fr in s.get("files", []) if fr["step"] <= resume_step]
        _atomic_write(out / "scene.toml", scene.to_toml())

    def row(self, row: dict) -> None:
        with open(self.csv_path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=COLUMNS).writerow(row)
            f.flush()
            os.fsync(f.fileno())

    def frame(self, step: int, t: float, P: np.ndarray, data: dict) -> None:
        from vesifem.io import write_mesh

        name = f"frames/frame_{step:07d}.vtu"
        write_mesh(self.out / name, self.mesh.with_points(P), data)
        self.frames = [fr for fr in self.frames if fr["step"] != step]
        self.frames.append({"name": name, "time": t, "step": step})
        series = {"file-series-version": "1.0",
                  "files": [{"name": f["name"], "time": f["time"], "step": f["step"]}
                            for f in self.frames]}
        _atomic_write(self.series_path, json.dumps(series, indent=1))


def read_diagnostics(path) -> dict:
    """diagnostics.csv as a dict of float arrays."""
    rows = read_csv(path)
    return {c: np.array([float(r[c]) if r[c] not in ("", "None") else np.nan for r in rows])
            for c in COLUMNS}


# -- the run -----------------------------------------------------------------------------------


def _point_data(op, field, state) -> dict:
    """Nodal fields at the surface nodes (Loop coefficients mapped to their values)."""
    n = op.n_nodes
    tension = np.full(n, np.nan)
    tension[op.tension_nodes] = op.values_at_nodes(field.tension) if op.name == "loop" \
        else field.tension
    if op.mesh.order == 2:  # edge nodes: mean of their edge's vertices
        tri = np.asarray(op.mesh.triangles)
        for k, (i, j) in enumerate(((0, 1), (1, 2), (2, 0))):
            tension[tri[:, 3 + k]] = 0.5 * (tension[tri[:, i]] + tension[tri[:, j]])
    return {"tension": tension,
            "bending_force": op.values_at_nodes(field.bending_force),
            "tension_force": op.values_at_nodes(field.tension_force),
            "velocity": field.collocation_velocity}


def _relax(op, model_kwargs, X, scene: Scene) -> np.ndarray:
    """Ca = 0 free-space relaxation for relax_time (not recorded)."""
    sh = scene.shape
    if sh.relax_time <= 0:
        return X
    model = VesicleModel(op, wall=False, shear_rate=0.0, **model_kwargs)
    st = VesicleState(X, np.zeros(op.tension_nodes.size))
    nsteps = max(1, round(sh.relax_time / sh.relax_dt))
    for _ in range(nsteps):
        st, _ = integrate(model, st, sh.relax_time / nsteps, scene.time.integrator,
                          scene.time.trap_tol, scene.time.trap_maxiter)
        if not np.isfinite(st.points).all():
            raise SimulationError("nan", "the initial relaxation blew up", 0.0)
    return np.array(st.points)


def _post_step(op, mesh, state: VesicleState, scene: Scene, volume0: float) -> VesicleState:
    """Tangential regularisation and volume correction (both optional)."""
    from vesifem.dynamics.regularize import (
        tangential_smoothing,
        vertex_normals,
        volume_correction,
    )

    m = scene.model
    X = np.array(state.points)
    if m.regularize > 0:
        beta = min(0.5, m.regularize * scene.time.dt)
        X = tangential_smoothing(op.mesh, X, beta, surface=op.surface_points(X))
    if m.volume_correction:
        P = op.surface_points(X)
        s = measures(P, mesh.triangles)
        X = volume_correction(X, vertex_normals(P, np.asarray(op.mesh.triangles), op.n_nodes),
                              s.volume, s.area, volume0)
    if m.regularize > 0 or m.volume_correction:
        return state.replace(points=X)
    return state


def run(scene: Scene, out=None, resume: bool = False, progress: bool = True,
        max_steps: int | None = None) -> Result:
    """Run ``scene``; write outputs to ``out`` (a directory) if given.

    Args:
        scene: the set-up.
        out: output directory (created); None keeps everything in memory.
        resume: continue from ``out/checkpoint.npz``.
        progress: show a tqdm progress bar.
        max_steps: stop after this many steps (tests and benchmarks).

    Raises:
        SimulationError: on a fault (after writing the summary; the checkpoint is kept).
    """
    t_start = time.perf_counter()
    out = Path(out) if out is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    m = scene.model
    mesh = initial_mesh(scene)
    op = make_operator(m.operator, mesh, kappa=m.kappa)
    model_kwargs: dict[str, Any] = dict(viscosity=m.viscosity, gmres_rtol=m.gmres_rtol,
                                        area_relaxation=m.area_relaxation)
    ts = scene.time_scale
    dt = scene.time.dt / ts
    t_end = scene.time.end / ts
    out_every = max(1, round(scene.output.every / scene.time.dt))
    ckpt_every = max(1, round(scene.output.checkpoint_every / scene.time.dt))
    n_total = round(t_end / dt)
    ckpt_path = out / "checkpoint.npz" if out is not None else None

    if resume:
        if ckpt_path is None or not ckpt_path.exists():
            raise FileNotFoundError(f"no checkpoint to resume from in {out}")
        ck = np.load(ckpt_path, allow_pickle=False)
        state = VesicleState(ck["points"], ck["tension"], float(ck["t"]), int(ck["step"]))
        area0, volume0 = float(ck["area0"]), float(ck["volume0"])
        h_prev, t_prev = float(ck["h_prev"]), float(ck["t_prev"])
        e_prev = float(ck["e_prev"])
        ref_area = float(ck["reference_area"]) if np.isfinite(ck["reference_area"]) else None
        logger.info("resuming at step %d (t = %g)", state.step, state.t * ts)
    else:
        P0 = np.asarray(mesh.points)
        X0 = op.fit_control_points(P0)
        X0 = _relax(op, model_kwargs, X0, scene)
        P0 = place(op.surface_points(X0), mesh, scene)
        X0 = op.fit_control_points(P0)
        state = VesicleState(X0, np.zeros(op.tension_nodes.size), 0.0, 0)
        s0 = measures(P0, mesh.triangles)
        area0, volume0 = s0.area, s0.volume
        h_prev, t_prev, e_prev = s0.height, 0.0, np.nan
        ref_area = area0
    model = VesicleModel(op, wall=m.wall, shear_rate=m.ca, **model_kwargs)
    model.reference_area = ref_area
    P = op.surface_points(state.points)
    monitor = _Monitor(scene, mesh, area0, volume0, _normals(P, np.asarray(mesh.corners)))
    writer = _Writer(out, scene, mesh, state.step if resume else None) if out else None
    rows: list[dict] = []
    summary = {"scene": scene.to_dict(), "versions": versions(), "status": "running",
               "time_unit": scene.time_label}
    timing = {"bending": 0.0, "bem": 0.0, "tension": 0.0, "io": 0.0}

    def save_checkpoint(st):
        if ckpt_path is None:
            return
        t0 = time.perf_counter()
        import io as _io

        buf = _io.BytesIO()
        np.savez(buf, points=st.points, tension=st.tension, t=st.t, step=st.step,
                 area0=area0, volume0=volume0, h_prev=h_prev, t_prev=t_prev, e_prev=e_prev,
                 reference_area=(model.reference_area if model.reference_area is not None
                                 else np.nan))
        _atomic_write(ckpt_path, buf.getvalue())
        # the next step refactorises, in a resumed run as in this one: identical results
        if model._si_cache is not None:
            model._si_cache["age"] = model.refactor_every
        timing["io"] += time.perf_counter() - t0

    def finish(status, error=None):
        summary["status"] = status
        if error is not None:
            summary["error"] = {"reason": error.reason, "message": str(error), "t": error.t}
        diag = {c: np.array([r[c] for r in rows], float) for c in COLUMNS} if rows else {}
        if out is not None and (out / "diagnostics.csv").exists():
            diag = read_diagnostics(out / "diagnostics.csv")
        tt = transition_time(diag["t"], diag["beta"]) if diag and len(diag["t"]) > 1 else None
        summary["transition_time"] = tt
        summary["steps"] = int(state.step)
        summary["t_final"] = float(state.t * ts)
        summary["wall_seconds"] = time.perf_counter() - t_start
        summary["timings_seconds"] = timing
        if out is not None:
            _atomic_write(out / "summary.json", json.dumps(summary, indent=1, default=float))
            from vesifem.io import write_mesh

            write_mesh(out / "final.vtu", mesh.with_points(op.surface_points(state.points)))
            if scene.output.plots and diag and len(diag["t"]) > 1:
                from vesifem.io.plots import plot_diagnostics

                plot_diagnostics(diag, out, scene.time_label)
        return diag

    if writer is not None and not resume:
        save_checkpoint(state)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, initial=state.step, unit="step", dynamic_ncols=True,
                   desc=scene.name)
    try:
        while state.step < n_total and (max_steps is None or state.step < max_steps):
            t_step = time.perf_counter()
            try:
                new, info = integrate(model, state, dt, scene.time.integrator,
                                      scene.time.trap_tol, scene.time.trap_maxiter)
            except SolverError as exc:
                raise SimulationError("solver", str(exc), state.t * ts) from exc
            except WallContactError as exc:
                raise SimulationError("wall", str(exc), state.t * ts) from exc
            for k in timing:
                timing[k] += info.timings.get(k, 0.0)
            vmax = float(np.abs(info.field.velocity).max())
            monitor.check(op.surface_points(new.points), new.t * ts, vmax, update=False)
            try:
                new = _post_step(op, mesh, new, scene, volume0)
            except (ValueError, MeshError) as exc:
                raise SimulationError("inverted", f"the surface folded: {exc}",
                                      new.t * ts) from exc
            Pn = op.surface_points(new.points)
            monitor.check(Pn, new.t * ts, vmax)
            state = new
            if bar is not None:
                bar.update(1)
            write_now = state.step % out_every == 0 or state.step == n_total
            if write_now:
                t_io = time.perf_counter()
                s = measures(Pn, mesh.triangles)
                da, dv = monitor.drifts(s.area, s.volume, state.t * ts)
                amin, ratio = mesh_quality(Pn, np.asarray(mesh.corners))
                t_rep = state.t * ts
                lift = (s.height - h_prev) / (t_rep - t_prev) if t_rep > t_prev else 0.0
                energy = info.field.state.energy
                row = dict(t=t_rep, step=state.step, area=s.area, volume=s.volume,
                           reduced_volume=s.reduced_volume, energy=energy, L1=s.axes[0],
                           L2=s.axes[1], L3=s.axes[2], beta=s.beta, theta=s.theta,
                           taylor_dxy=s.taylor_dxy, height=s.height, lift_velocity=lift,
                           area_drift=da, volume_drift=dv, min_angle_deg=amin,
                           edge_ratio=ratio, gmres_iterations=info.gmres_iterations,
                           solver_residual=info.gmres_residual,
                           step_seconds=time.perf_counter() - t_step,
                           bending_s=info.timings.get("bending", 0.0),
                           bem_s=info.timings.get("bem", 0.0),
                           tension_s=info.timings.get("tension", 0.0), io_s=0.0)
                if writer is not None:
                    writer.frame(state.step, t_rep, Pn,
                                 _point_data(op, info.field, state)) if scene.output.vtu \
                        else None
                    row["io_s"] = time.perf_counter() - t_io
                    writer.row(row)
                timing["io"] += time.perf_counter() - t_io
                rows.append(row)
                if bar is not None:
                    bar.set_postfix(beta=f"{s.beta:+.4f}", h=f"{s.height:.3f}",
                                    dt=f"{scene.time.dt:g}")
                rate = (abs(energy - e_prev) / (t_rep - t_prev) / energy
                        if np.isfinite(e_prev) and t_rep > t_prev else np.inf)
                h_prev, t_prev, e_prev = s.height, t_rep, energy
                if scene.stop.energy_rate > 0 and rate < scene.stop.energy_rate:
                    logger.info("energy rate %.2e below %.2e: stopping", rate,
                                scene.stop.energy_rate)
                    save_checkpoint(state)
                    break
            if writer is not None and state.step % ckpt_every == 0:
                save_checkpoint(state)
    except SimulationError as exc:
        if bar is not None:
            bar.close()
        logger.error("run stopped: %s", exc)
        finish("failed", exc)
        raise
    if bar is not None:
        bar.close()
    save_checkpoint(state)
    diag = finish("completed")
    return Result(diag, state, op, summary, out, rows)
