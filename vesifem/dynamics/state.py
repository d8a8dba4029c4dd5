"""Immutable simulation state."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class VesicleState:
    """A vesicle at one instant.

    Attributes:
        points: (N, 3) the operator's points (mesh nodes; Loop control points).
        tension: (n_t,) the tension γ of the last solve (the Krylov warm start of the next).
        t: simulation time in units of ηR0³/κ (the reported time is γ̇t = Ca·t for Ca > 0).
        step: number of steps taken.
        past: earlier accepted states ((t, points (N, 3)), newest first) that a multistep
            scheme (semi-implicit-2) needs; empty for one-step schemes.
        solutions: the last semi-implicit saddle solutions ((t, z), newest first; z
            (3N + n_c,) the velocity and the multipliers, t the time the step ended at) that
            warm-start the next saddle solve (:func:`extrapolate`); empty for the explicit
            schemes and after a restart.
    """

    points: np.ndarray
    tension: np.ndarray
    t: float = 0.0
    step: int = 0
    past: tuple = ()
    solutions: tuple = ()
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _frozen(self.points))
        object.__setattr__(self, "tension", _frozen(self.tension))
        object.__setattr__(self, "past", tuple((float(t), _frozen(p)) for t, p in self.past))
        object.__setattr__(self, "solutions",
                           tuple((float(t), _frozen(z)) for t, z in self.solutions))

    def replace(self, **changes) -> VesicleState:
        return replace(self, **changes)


def extrapolate(history: tuple, t: float) -> np.ndarray | None:
    """The Lagrange polynomial through ``history`` ((t_k, z_k), newest first; all of them,
    up to three) evaluated at t: the warm start of a Krylov solve from the solutions of the
    earlier ones; None where the history is empty or its vectors differ in length (the
    system changed). Of solutions at the same time the newest counts."""
    if not history or len({zk.shape for _, zk in history}) > 1:
        return None
    pts: list = []
    for tk, zk in history:
        if all(tk != tj for tj, _ in pts):
            pts.append((tk, zk))
    out = np.zeros_like(pts[0][1])
    for k, (tk, zk) in enumerate(pts):
        w = 1.0
        for j, (tj, _) in enumerate(pts):
            if j != k:
                w *= (t - tj) / (tk - tj)
        out += w * zk
    return out
