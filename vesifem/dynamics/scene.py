"""Scenes: what to simulate, as a TOML file or the same dataclass in Python.

Example (demos/scenes/wall_shear.toml)::

    [shape]
    kind = "oblate"          # "oblate", "prolate" or "file"
    reduced_volume = 0.635
    level = 3                # icosahedral mesh: 10·4^level + 2 nodes
    relax_time = 2.0         # Ca = 0 relaxation before the flow starts (simulation time)
    perturbation = 0.0       # initial elongation along x, area and volume kept (0.04 = 4 %)
    smoothing_passes = 0     # even the spheroid mesh's edges on the exact spheroid first
                             # (passes of the length spring, flips every 10; 200: the
                             # prolate v = 0.635 at 642 nodes from 12.4° / edge ratio 6.5
                             # to 27.0° / 2.5; vesifem.dynamics.prepare)

    [model]
    operator = "loop"        # "loop", "fem-p1", "fem-p1-lumped", "fem-p2"
    wall = true
    height = 1.1             # initial centroid height h0 / R0 (wall scenes)
    ca = 2.0                 # capillary number = shear rate γ̇

    area_relaxation = 10.0   # total-area drift correction rate (1/simulation time), 0 = off
    area_correction = true   # restore the total area after each step (smallest displacement)
    volume_correction = true # restore the volume after each step (smallest displacement)
    volume_constraint = false  # or: the volume as a constraint of the solve (a pressure)
    regularize = 2.0         # tangential mesh smoothing rate (per reported time unit), 0 = off;
                             # regularize × dt (the fraction moved per step) must be <= 0.5
    length_equalisation = 0.0  # in [0, 1): weight of the spring that pulls edges toward
                             # the mean triangle's side (0 = umbrella alone;
                             # vesifem.dynamics.regularize)
    length_repulsion = 1.0   # in [0, 1]: how far that spring pushes short edges apart
                             # (0 = one-sided: pulls long edges in only; 1 = two-sided down
                             # to half the rest length)
    tangential_motion = 0.0  # in [0, 1]: the fraction of the divergence-free (circulating)
                             # part of the tangential velocity the points do not follow
                             # (0 = Lagrangian; P1 and Loop only; VesicleModel.node_velocity)
    flip_angle = 20.0        # after an accepted step whose smallest triangle angle (degrees)
                             # is below this, flip the non-Delaunay edges (the FE operators;
                             # vesifem.geometry.flips), 0 = off

    [time]
    integrator = "semi-implicit-2" # "euler", "rk2", "trapezoidal", "semi-implicit",
                                   # "semi-implicit-2" (second order)
    dt = 0.05                # time step in reported units (γ̇t for Ca > 0, t for Ca = 0);
                             # with adaptive = true the first step
    end = 12.0               # end time, same units
    adaptive = true          # step size from a local error estimate (step doubling)
    tol = 1e-3               # local error per step (max nodal displacement, R0 units)
    dt_min = 1e-7            # a step below this (reported units) is a fault ("dt-min");
                             # the transient after edge flips needs ∝ Ca h³ (6.5e-6 measured
                             # at Ca = 0.04 on 642 nodes)
    dt_max = 0.5

    [output]
    every = 0.5              # diagnostics row and VTU frame interval (reported units)
    checkpoint_every = 2.0

    [stop]
    energy_rate = 0.0        # stop when |dE/dt| / E falls below this (relaxations), 0 = off
    min_angle = 0.0          # the fault "mesh" when a triangle angle falls below this (deg)
    after_transition = 0.0   # end the run this long (reported units) after β first crossed 0
                             # (threshold sweeps need t_tr, not the tank-treading), 0 = off

    [bem]
    backend = "auto"         # single layer: "auto", "dense", "corrected" or "fmm"
                             # (vesifem.bem.backends; auto: dense up to 3000 nodes, the
                             # corrected point sum up to 20000, fmm beyond)
    correction_ratio = 4.0   # point-sum backends: exact integrals within this many
                             # element diameters of each node
    fmm_eps = 1e-5           # requested precision of the FMM (below 1 % of the point
                             # sum's own error: vesifem.bem.BemOptions)
    single_precision = true  # the dense and corrected backends store their matrices in
                             # float32, apply them in double (half the memory and time per
                             # apply)

Units are those of :mod:`vesifem.conventions` (R0 = 1; η = ``viscosity`` and κ = ``kappa``,
default 1): ``ca`` is the capillary number Ca = ηγ̇R0³/κ, from which the shear rate
γ̇ = Ca κ/η is derived; the reported time is γ̇t for Ca > 0 and tκ/η for Ca = 0. ``end``,
``every`` and ``checkpoint_every`` should be multiples of ``dt`` (they are rounded to whole
steps, with a logged warning where that changes them).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from vesifem import conventions
from vesifem.dynamics.integrators import INTEGRATORS
from vesifem.dynamics.model import GMRES_RTOL
from vesifem.operators import available_operators, operator_traits

logger = logging.getLogger(__name__)


class SceneError(ValueError):
    """An invalid scene (the message names the field)."""


def read_toml(path: Path, what: str, error: type[Exception]) -> dict:
    """A TOML file as a dict; ``error`` with one line if it is missing or not TOML."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise error(f"{what} file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: invalid TOML ({exc})") from None


@dataclass
class ShapeSpec:
    kind: str = "oblate"
    reduced_volume: float = 0.635
    level: int = 3
    file: str = ""
    relax_time: float = 0.0
    relax_dt: float = 0.01
    perturbation: float = 0.0
    smoothing_passes: int = 0


def _converted(default: Any, value: Any) -> Any:
    """A scene value as the type of its field's default; an integer field takes integral
    numbers only (``level = 2.5`` or ``true`` would otherwise be truncated to 2 or 1)."""
    if isinstance(default, bool):
        return bool(value)
    if isinstance(default, int) and (isinstance(value, bool) or (
            isinstance(value, float) and not value.is_integer())):
        raise ValueError("an integer is needed")
    return type(default)(value)


@dataclass
class ModelSpec:
    operator: str = "loop"
    wall: bool = True
    height: float = 1.1
    ca: float = 0.0
    kappa: float = 1.0
    viscosity: float = 1.0
    gmres_rtol: float = GMRES_RTOL
    area_relaxation: float = 0.0
    area_correction: bool = False
    volume_correction: bool = False
    volume_constraint: bool = False
    regularize: float = 0.0
    length_equalisation: float = 0.0
    length_repulsion: float = 1.0
    tangential_motion: float = 0.0
    flip_angle: float = 0.0


@dataclass
class TimeSpec:
    integrator: str = "semi-implicit"
    dt: float = 0.01
    end: float = 1.0
    trap_tol: float = 1e-6
    trap_maxiter: int = 30
    adaptive: bool = False
    tol: float = 1e-3
    dt_min: float = 1e-7
    dt_max: float = 0.5


@dataclass
class OutputSpec:
    every: float = 0.1
    checkpoint_every: float = 1.0
    vtu: bool = True
    plots: bool = True


@dataclass
class StopSpec:
    energy_rate: float = 0.0
    after_transition: float = 0.0
    min_angle: float = 0.0
    area_tol: float = 0.02
    volume_tol: float = 0.02
    min_gap: float = 0.05
    max_velocity: float = 1e4


@dataclass
class BemSpec:
    backend: str = "auto"
    correction_ratio: float = 4.0
    fmm_eps: float = 1e-5
    single_precision: bool = True


@dataclass
class Scene:
    """A simulation set-up (see the module docstring for the fields and their units)."""

    name: str = "scene"
    shape: ShapeSpec = field(default_factory=ShapeSpec)
    model: ModelSpec = field(default_factory=ModelSpec)
    time: TimeSpec = field(default_factory=TimeSpec)
    output: OutputSpec = field(default_factory=OutputSpec)
    stop: StopSpec = field(default_factory=StopSpec)
    bem: BemSpec = field(default_factory=BemSpec)
    base_dir: str = "."

    def __post_init__(self) -> None:
        self.validate()

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict, name: str = "scene", base_dir: str = ".") -> Scene:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise SceneError(f"unknown scene section(s) {sorted(unknown)}")
        kwargs: dict[str, Any] = {"name": d.get("name", name), "base_dir": base_dir}
        typ: Any
        for sec, typ in (("shape", ShapeSpec), ("model", ModelSpec), ("time", TimeSpec),
                         ("output", OutputSpec), ("stop", StopSpec), ("bem", BemSpec)):
            sub = d.get(sec, {})
            fields_ = {f.name: f for f in dataclasses.fields(typ)}
            bad = set(sub) - set(fields_)
            if bad:
                raise SceneError(f"unknown key(s) {sorted(bad)} in [{sec}]")
            conv: dict[str, Any] = {}
            for k, v in sub.items():
                default = getattr(typ(), k)
                try:
                    conv[k] = _converted(default, v)
                except (TypeError, ValueError) as exc:
                    raise SceneError(f"[{sec}] {k} = {v!r}: {exc}") from None
            kwargs[sec] = typ(**conv)
        return cls(**kwargs)

    @classmethod
    def from_toml(cls, path) -> Scene:
        path = Path(path)
        d = read_toml(path, "scene", SceneError)
        return cls.from_dict(d, name=path.stem, base_dir=str(path.parent))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("base_dir")
        return d

    def to_toml(self) -> str:
        lines = [f'name = "{self.name}"', ""]
        for sec, vals in self.to_dict().items():
            if not isinstance(vals, dict):
                continue
            lines.append(f"[{sec}]")
            for k, v in vals.items():
                if isinstance(v, bool):
                    lines.append(f"{k} = {'true' if v else 'false'}")
                elif isinstance(v, str):
                    lines.append(f'{k} = "{v}"')
                else:
                    lines.append(f"{k} = {v!r}")
            lines.append("")
        return "\n".join(lines)

    # -- checks ------------------------------------------------------------------------------
    def _check_finite(self) -> None:
        for sec in ("shape", "model", "time", "output", "stop", "bem"):
            for f in dataclasses.fields(getattr(self, sec)):
                v = getattr(getattr(self, sec), f.name)
                if isinstance(v, float) and not math.isfinite(v):
                    raise SceneError(f"[{sec}] {f.name} must be a finite number, got {v}")

    def validate(self) -> None:
        """Raise :class:`SceneError` naming the first invalid field (cheap: nothing is built)."""
        self._check_finite()
        s, m, t, o, st = self.shape, self.model, self.time, self.output, self.stop
        if s.kind not in ("oblate", "prolate", "file"):
            raise SceneError(f"[shape] kind must be oblate, prolate or file, got {s.kind!r}")
        if s.kind != "file" and not (0.0 < s.reduced_volume <= 1.0):
            raise SceneError(f"[shape] reduced_volume v must lie in (0, 1], got "
                             f"{s.reduced_volume}")
        if s.kind == "file" and not s.file:
            raise SceneError("[shape] kind = 'file' needs file = 'path/to/mesh.vtu'")
        if not 1 <= s.level <= 6:
            raise SceneError(f"[shape] level must be 1..6, got {s.level}")
        if s.relax_time < 0 or s.relax_dt <= 0:
            raise SceneError("[shape] relax_time must be >= 0 and relax_dt > 0")
        if not -0.5 < s.perturbation < 0.5:
            raise SceneError(f"[shape] perturbation must lie in (-0.5, 0.5), got {s.perturbation}")
        if s.smoothing_passes < 0:
            raise SceneError(f"[shape] smoothing_passes must be >= 0, got {s.smoothing_passes}")
        if s.smoothing_passes and s.kind == "file":
            raise SceneError("[shape] smoothing_passes smooths the spheroid meshes on the exact "
                             "spheroid; kind = 'file' has none (smooth the file's mesh instead)")
        if m.operator not in available_operators():
            raise SceneError(f"[model] operator must be one of {available_operators()}, got "
                             f"{m.operator!r}")
        if m.ca < 0:
            raise SceneError(f"[model] ca (capillary number) must be >= 0, got {m.ca}")
        if m.kappa <= 0 or m.viscosity <= 0:
            raise SceneError("[model] kappa and viscosity must be > 0")
        if not 0 < m.gmres_rtol < 1:
            raise SceneError(f"[model] gmres_rtol must lie in (0, 1), got {m.gmres_rtol}")
        if m.area_relaxation < 0 or m.regularize < 0:
            raise SceneError("[model] area_relaxation and regularize must be >= 0")
        if not 0.0 <= m.length_equalisation < 1.0:
            raise SceneError("[model] length_equalisation must lie in [0, 1)")
        if not 0.0 <= m.length_repulsion <= 1.0:
            raise SceneError("[model] length_repulsion must lie in [0, 1]")
        if not 0.0 <= m.tangential_motion <= 1.0:
            raise SceneError("[model] tangential_motion must lie in [0, 1]")
        if m.tangential_motion > 0 and operator_traits(m.operator).mesh_order != 1:
            raise SceneError(f"[model] tangential_motion > 0 is not available for "
                             f"{m.operator}: its potential lives in the tension space, which "
                             "must be the velocity space (fem-p1, fem-p1-lumped, loop)")
        if not 0.0 <= m.flip_angle < 60.0:
            raise SceneError("[model] flip_angle must lie in [0, 60) degrees (0 = off)")
        if m.flip_angle > 0 and not operator_traits(m.operator).edge_flips:
            raise SceneError(f"[model] flip_angle > 0 (edge flips) is not available for "
                             f"{m.operator}: only the finite-element operators (fem-p1, "
                             "fem-p1-lumped, fem-p2) are rebuilt on flipped meshes")
        biggest = max(t.dt, t.dt_max) if t.adaptive else t.dt
        for what, dt in (("[time] dt" + (" / dt_max" if t.adaptive else ""), biggest),
                         ("[shape] relax_dt", self.relax_dt_reported)):
            if m.regularize * dt > 0.5:
                raise SceneError(f"[model] regularize = {m.regularize:g} with {what} = {dt:g} "
                                 f"moves the mesh by a fraction {m.regularize * dt:g} > 0.5 of "
                                 "its umbrella vector per step: lower regularize or the step")
        if m.wall and m.height <= 0:
            raise SceneError(f"[model] height must be > 0 above the wall, got {m.height}")
        if t.integrator not in INTEGRATORS:
            raise SceneError(f"[time] integrator must be one of {INTEGRATORS}, got "
                             f"{t.integrator!r}")
        if not (t.dt > 0 and t.end > 0 and t.dt <= t.end):
            raise SceneError(f"[time] need 0 < dt <= end, got dt = {t.dt}, end = {t.end}")
        if t.trap_tol <= 0 or t.trap_maxiter < 1:
            raise SceneError("[time] trap_tol must be > 0 and trap_maxiter >= 1")
        if t.adaptive and not (t.tol > 0 and 0 < t.dt_min <= t.dt <= t.dt_max):
            raise SceneError(f"[time] adaptive stepping needs tol > 0 and 0 < dt_min <= dt <= "
                             f"dt_max, got tol = {t.tol}, dt_min = {t.dt_min}, dt = {t.dt}, "
                             f"dt_max = {t.dt_max}")
        if o.every <= 0 or o.checkpoint_every <= 0:
            raise SceneError("[output] every and checkpoint_every must be > 0")
        if st.area_tol <= 0 or st.volume_tol <= 0 or st.min_gap < 0:
            raise SceneError("[stop] area_tol, volume_tol must be > 0 and min_gap >= 0")
        if st.energy_rate < 0 or st.max_velocity <= 0:
            raise SceneError("[stop] energy_rate must be >= 0 and max_velocity > 0")
        if not 0.0 <= st.min_angle < 60.0:
            raise SceneError("[stop] min_angle must lie in [0, 60) degrees (0 = off)")
        if not (st.after_transition >= 0 and math.isfinite(st.after_transition)):
            raise SceneError("[stop] after_transition must be a finite time >= 0 (0 = off)")
        self._check_bem()

    def _check_bem(self) -> None:
        from vesifem.bem.backends import BACKENDS, fmm_available

        b = self.bem
        if b.backend not in BACKENDS:
            raise SceneError(f"[bem] backend must be one of {BACKENDS}, got {b.backend!r}")
        if b.backend == "fmm" and not fmm_available():
            raise SceneError("[bem] backend = 'fmm' needs fmm3dpy, which is not installed "
                             "(scripts/setup.sh installs it)")
        if not 2.0 <= b.correction_ratio <= 20.0:
            raise SceneError(f"[bem] correction_ratio must lie in [2, 20] element diameters, "
                             f"got {b.correction_ratio}")
        if not 0.0 < b.fmm_eps <= 1e-3:
            raise SceneError(f"[bem] fmm_eps must lie in (0, 1e-3], got {b.fmm_eps}")

    def bem_options(self):
        """The :class:`vesifem.bem.BemOptions` of this scene."""
        from vesifem.bem import BemOptions

        b = self.bem
        return BemOptions(backend=b.backend, correction_ratio=b.correction_ratio,
                          fmm_eps=b.fmm_eps, single_precision=b.single_precision)

    def with_end(self, end: float) -> Scene:
        """The same scene with another end time (reported units)."""
        return dataclasses.replace(self, time=dataclasses.replace(self.time, end=float(end)))

    def same_except_end(self, other: Scene) -> bool:
        """True if ``other`` differs from this scene at most in [time] end (and its name)."""
        a, b = self.to_dict(), other.to_dict()
        for d in (a, b):
            d["time"].pop("end")
            d.pop("name")
        return a == b

    # -- units and step counts ---------------------------------------------------------------
    @property
    def shear_rate(self) -> float:
        """γ̇ = Ca κ/η (1/simulation time; R0 = 1)."""
        return conventions.shear_rate(self.model.ca, self.model.kappa, self.model.viscosity)

    @property
    def time_scale(self) -> float:
        """Reported time per simulation time: γ̇ for sheared scenes, κ/η for Ca = 0."""
        return conventions.time_scale(self.model.ca, self.model.kappa, self.model.viscosity)

    @property
    def time_label(self) -> str:
        return "γ̇t" if self.model.ca > 0 else "t"

    @property
    def relax_dt_reported(self) -> float:
        """The relaxation step in reported units of a Ca = 0 run (relax_dt × κ/η)."""
        return self.shape.relax_dt * self.model.kappa / self.model.viscosity

    def steps(self, interval: float, what: str) -> int:
        """Whole steps of ``dt`` in ``interval`` (reported units), at least 1; a logged
        warning names ``what`` if it is not a multiple of dt."""
        n = max(1, round(interval / self.time.dt))
        if abs(n * self.time.dt - interval) > 1e-9 * max(interval, self.time.dt):
            logger.warning("%s = %g is not a multiple of dt = %g: using %d steps (%g)", what,
                           interval, self.time.dt, n, n * self.time.dt)
        return n

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() else Path(self.base_dir) / p
