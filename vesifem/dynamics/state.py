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
    """

    points: np.ndarray
    tension: np.ndarray
    t: float = 0.0
    step: int = 0
    past: tuple = ()
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _frozen(self.points))
        object.__setattr__(self, "tension", _frozen(self.tension))
        object.__setattr__(self, "past", tuple((float(t), _frozen(p)) for t, p in self.past))

    def replace(self, **changes) -> VesicleState:
        return replace(self, **changes)
