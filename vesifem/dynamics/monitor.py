"""Invariants checked after every step, and the faults that end a run.

A fault is a :class:`SimulationError` with a short ``reason`` tag:

=============  =====================================================================
reason         what happened
=============  =====================================================================
nan            NaN or infinite coordinates or velocity (or a floating-point error)
blow-up        a velocity beyond ``[stop] max_velocity``
inverted       a triangle turned over
area-drift     total area beyond ``[stop] area_tol`` of the initial one
volume-drift   enclosed volume beyond ``[stop] volume_tol``
wall           a node on or below the wall y = 0
gap            the gap to the wall below ``[stop] min_gap``
solver         a linear or nonlinear solve did not converge, or a singular matrix
memory         the machine ran out of memory
dt-min         an adaptive step fell below ``[time] dt_min``
mesh           the surface mesh became invalid for an operator, or a triangle angle fell
               below ``[stop] min_angle``
interrupted    SIGINT or SIGTERM (the run is resumable from its last checkpoint)
=============  =====================================================================
"""

from __future__ import annotations

import numpy as np

from vesifem.bem import WallContactError
from vesifem.conventions import WALL_AXIS
from vesifem.dynamics.model import SolverError
from vesifem.dynamics.scene import StopSpec
from vesifem.geometry import area_volume
from vesifem.geometry.mesh import MeshError
from vesifem.linalg import KrylovError

REASONS = ("nan", "blow-up", "inverted", "area-drift", "volume-drift", "wall", "gap", "solver",
           "memory", "dt-min", "mesh", "interrupted")


class SimulationError(RuntimeError):
    """A run stopped on a fault; ``t`` is the reported time, ``reason`` one of
    :data:`REASONS`."""

    def __init__(self, reason: str, message: str, t: float):
        super().__init__(f"{message} (at {t:.6g})")
        self.reason = reason
        self.message = message
        self.t = t


class Interrupted(Exception):
    """Raised by the SIGTERM handler of a run (SIGINT raises KeyboardInterrupt)."""


#: Exceptions a step may raise, in the order they are matched, and their reasons.
_FAULTS: tuple[tuple[type[BaseException], str], ...] = (
    (WallContactError, "wall"),
    (SolverError, "solver"),
    (KrylovError, "solver"),
    (np.linalg.LinAlgError, "solver"),
    (FloatingPointError, "nan"),
    (MemoryError, "memory"),
    (MeshError, "mesh"),
    (KeyboardInterrupt, "interrupted"),
    (Interrupted, "interrupted"),
)


def as_fault(exc: BaseException, t: float) -> SimulationError | None:
    """The :class:`SimulationError` an anticipated exception raised during a step stands for
    (None for anything else: a programming error, which propagates with its traceback).

    The exception's causes count too: a signal that arrives while a compiled library calls
    back into Python (numba loading a cached kernel) surfaces as that library's SystemError
    raised *from* :class:`Interrupted`."""
    for link in _chain(exc):
        if isinstance(link, SimulationError):
            return link
        for typ, reason in _FAULTS:
            if isinstance(link, typ):
                what = {"interrupted": "interrupted by a signal",
                        "memory": "out of memory"}.get(reason, str(link) or type(link).__name__)
                return SimulationError(reason, what, t)
    return None


def _chain(exc: BaseException):
    """``exc`` and the exceptions it was raised from or during, innermost last."""
    seen: set[int] = set()
    link: BaseException | None = exc
    while link is not None and id(link) not in seen:
        seen.add(id(link))
        yield link
        link = link.__cause__ or (None if link.__suppress_context__ else link.__context__)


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


def face_normals(P: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(T, 3) unnormalised normals of the flat corner triangles."""
    p = P[corners]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def conserved_measure(op):
    """surface points -> (area, volume) conserved by operator ``op``
    (:meth:`~vesifem.operators.SurfaceOperator.conserved_measures` at the fitted points)."""
    return lambda P: op.conserved_measures(op.fit_control_points(P))[:2]


class Monitor:
    """Checks the invariants of :data:`REASONS` on the surface points after every step.

    Args:
        stop: the tolerances.
        wall: whether there is a wall at y = 0.
        triangles: (T, 3) or (T, 6) triangles of the surface mesh.
        area0, volume0: the reference area and volume.
        normals0: (T, 3) face normals of the reference orientation.
        measure: surface points (N, 3) -> (area, volume) whose drifts are checked (default:
            those of the triangles; a run passes its operator's conserved measures).
        control: surface points (N, 3) -> the operator's control net on the same triangles,
            or None (:meth:`~vesifem.operators.SurfaceOperator.control_net`); the
            ``min_angle`` floor holds for it too.
    """

    def __init__(self, stop: StopSpec, wall: bool, triangles: np.ndarray, area0: float,
                 volume0: float, normals0: np.ndarray, measure=None, control=None):
        self.stop = stop
        self.wall = wall
        self.triangles = np.asarray(triangles)
        self.corners = self.triangles[:, :3]
        self.area0, self.volume0 = area0, volume0
        self.normals = normals0
        self.measure = measure or (lambda P: area_volume(P, self.triangles))
        self.control = control or (lambda P: None)

    def check_points(self, P: np.ndarray, t: float, vmax: float) -> None:
        """Finite, no blow-up, no inverted triangle (against the last accepted state), above
        the wall."""
        st = self.stop
        if not np.isfinite(P).all() or not np.isfinite(vmax):
            raise SimulationError("nan", "NaN or infinite node coordinates or velocity", t)
        if vmax > st.max_velocity:
            raise SimulationError("blow-up", f"velocity {vmax:.3g} exceeds max_velocity "
                                  f"{st.max_velocity:g}: numerical blow-up (an explicit scheme: "
                                  "reduce dt or use a semi-implicit integrator; a semi-implicit "
                                  "one: a degenerating mesh, see [stop] min_angle)", t)
        n = face_normals(P, self.corners)
        flipped = np.einsum("ij,ij->i", n, self.normals) <= 0
        if flipped.any():
            raise SimulationError("inverted", f"{int(flipped.sum())} triangle(s) inverted "
                                  f"(first: triangle {int(np.flatnonzero(flipped)[0])})", t)
        if self.wall:
            ymin = float(P[:, WALL_AXIS].min())
            if ymin <= 0:
                raise SimulationError("wall", f"a node crossed the wall y = 0 (y = {ymin:.3g})",
                                      t)
            if ymin < st.min_gap:
                raise SimulationError("gap", f"gap to the wall {ymin:.3g} below min_gap "
                                      f"{st.min_gap:g}", t)

    def drifts(self, P: np.ndarray, t: float) -> tuple[float, float]:
        """Relative area and volume drifts; a fault beyond the tolerances."""
        area, volume = self.measure(P)
        da, dv = area / self.area0 - 1, volume / self.volume0 - 1
        st = self.stop
        if not (abs(da) <= st.area_tol):
            raise SimulationError("area-drift", f"area drift {da:+.2%} beyond area_tol "
                                  f"{st.area_tol:.1%}", t)
        if not (abs(dv) <= st.volume_tol):
            raise SimulationError("volume-drift", f"volume drift {dv:+.2%} beyond volume_tol "
                                  f"{st.volume_tol:.1%}", t)
        return da, dv

    def accept(self, P: np.ndarray, t: float, vmax: float) -> tuple[float, float]:
        """All checks on an accepted state; it becomes the orientation reference."""
        self.check_points(P, t, vmax)
        drifts = self.drifts(P, t)
        self.check_angles(P, t)
        self.normals = face_normals(P, self.corners)
        return drifts

    def check_angles(self, P: np.ndarray, t: float) -> None:
        """The fault ``mesh`` when a triangle of the surface points P (N, 3), or of the
        operator's control net, has an angle below ``[stop] min_angle`` (0: off)."""
        floor = self.stop.min_angle
        if floor <= 0:
            return
        amin, _ = mesh_quality(P, self.corners)
        if amin < floor:
            raise SimulationError("mesh", f"smallest triangle angle {amin:.3g} deg below "
                                  f"[stop] min_angle = {floor:g} (mesh quality: see "
                                  "[model] flip_angle and regularize)", t)
        X = self.control(P)
        if X is None:
            return
        amin, _ = mesh_quality(X, self.corners)
        if amin < floor:
            raise SimulationError("mesh", f"smallest angle of the control net {amin:.3g} deg "
                                  f"below [stop] min_angle = {floor:g} (Loop: its net "
                                  "distorts around a valence-5 vertex in long shear runs; "
                                  "README, \"loop in long shear runs\")", t)
