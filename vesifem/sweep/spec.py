"""Sweep files: a base scene, axes over scene keys, an optional bisection.

Example (demos/sweeps/quick.toml)::

    name = "quick"

    [base]                      # a scene: the sections of a scene TOML
    scene = "../scenes/wall_shear.toml"   # optional: start from this scene file
    [base.shape]
    level = 2
    [base.time]
    end = 4.0                   # the horizon of every case (reported units)

    [grid]                      # axes: "section.key" = [values]; cases = their product
    "shape.reduced_volume" = [0.63, 0.70]
    "model.wall" = [true, false]

    [bisect]                    # optional: per grid point, bracket the threshold of `key`
    key = "model.ca"
    low = 0.2                   # expected not to transition
    high = 2.0                  # expected to transition
    width = 0.05                # stop when the bracket is this narrow
    also = [1.0, 1.5]           # extra values run at every grid point (for the t_tr fits)
    log = false                 # true: geometric midpoints, width relative (high/low - 1)
    parallel = 1                # values per round (idle workers: a (parallel+1)-section)

    [relax]                     # shared relaxed initial shapes (omit: each case relaxes
    energy_rate = 1e-3          # itself as its scene says); |dE/dt|/E below this stops
    max_time = 20.0             # the Ca = 0 free-space relaxation, or this time (κ/η units)
    dt = 0.02
    every = 0.25                # energy rate measured between rows this far apart

    [cluster]
    workers = 2                 # LocalCluster worker processes
    threads_per_worker = 1      # numba/BLAS/OpenMP threads in each worker

Everything is checked when the file is read: every case's scene is built and validated, so a
wrong key or value is refused with one line before any run starts.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vesifem.dynamics.scene import Scene, SceneError, read_toml


class SweepError(SceneError):
    """An invalid sweep file (the message names the field)."""


@dataclass(frozen=True)
class BisectSpec:
    """Bracketing of a threshold of one float scene key (see :mod:`vesifem.sweep.bisect`)."""

    key: str
    low: float
    high: float
    width: float
    also: tuple[float, ...] = ()
    criterion: str = "transition"
    log: bool = False
    parallel: int = 1


@dataclass(frozen=True)
class RelaxSpec:
    """The shared Ca = 0 relaxation of each initial shape."""

    energy_rate: float = 1e-3
    max_time: float = 20.0
    dt: float = 0.02
    every: float = 0.25


@dataclass(frozen=True)
class ClusterSpec:
    workers: int = 2
    threads_per_worker: int = 1


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep.

    Attributes:
        name: the sweep's name.
        base: the base scene as a dict of sections (``Scene.to_dict`` layout).
        grid: the axes, ((``"section.key"``, (values...)), ...), in file order.
        bisect: the bisection, or None (every grid point is one case).
        relax: the shared relaxation, or None.
        cluster: the LocalCluster's size.
        base_dir: directory that relative paths of the base scene refer to.
    """

    name: str
    base: dict
    grid: tuple[tuple[str, tuple], ...]
    bisect: BisectSpec | None
    relax: RelaxSpec | None
    cluster: ClusterSpec
    base_dir: str = "."
    explicit: tuple | None = None

    # -- reading --------------------------------------------------------------------------
    @classmethod
    def from_toml(cls, path, base_overrides: dict[str, Any] | None = None) -> SweepSpec:
        """Read a sweep file; ``base_overrides`` ({"section.key": value}, the command line's
        ``--set``) change its base scene, or, for a key that is a [grid] axis, replace that
        axis's values, or, for a key of the explicit ``[[grid.points]]``, keep the points with
        those values, or set a key of its [bisect], [relax] or [cluster]."""
        path = Path(path)
        d = read_toml(path, "sweep", SweepError)
        for key, value in (base_overrides or {}).items():
            sec, dot, field = key.partition(".")
            if not dot:
                raise SweepError(f"--set {key}: expected section.key=value")
            grid = d.get("grid", {})
            points = grid.get("points") if isinstance(grid, dict) else None
            if sec in ("bisect", "relax", "cluster"):
                if not isinstance(d.get(sec), dict):
                    raise SweepError(f"--set {key}: the sweep has no [{sec}] section")
                d[sec][field] = value
            elif isinstance(points, list) and any(key in _flatten_point(p) for p in points
                                                  if isinstance(p, dict)):
                grid["points"] = _select_points(points, key, value)
            elif key in grid or field in grid.get(sec, {}):  # an axis: these values only
                values = value if isinstance(value, list) else [value]
                if key in grid:
                    grid[key] = values
                else:
                    grid[sec][field] = values
            else:
                d.setdefault("base", {}).setdefault(sec, {})[field] = value
        return cls.from_dict(d, name=path.stem, base_dir=str(path.parent.resolve()))

    @classmethod
    def from_dict(cls, d: dict, name: str = "sweep", base_dir: str = ".") -> SweepSpec:
        unknown = set(d) - {"name", "base", "grid", "bisect", "relax", "cluster"}
        if unknown:
            raise SweepError(f"unknown sweep section(s) {sorted(unknown)}")
        base = _base_scene(dict(d.get("base", {})), base_dir)
        g = dict(d.get("grid", {}))
        explicit = g.pop("points", None)
        grid = tuple((k, tuple(v)) for k, v in _flatten(g).items())
        for k, values in grid:
            if not values:
                raise SweepError(f"[grid] {k} has no values")
        if explicit is not None:
            if not (isinstance(explicit, list) and explicit
                    and all(isinstance(p, dict) for p in explicit)):
                raise SweepError("[[grid.points]] must be a list of tables of scene keys")
            explicit = tuple(tuple((k, (v,)) for k, v in _flatten_point(p).items())
                             for p in explicit)
        spec = cls(name=str(d.get("name", name)), base=base, grid=grid, explicit=explicit,
                   bisect=_section(BisectSpec, d.get("bisect"), "bisect"),
                   relax=_section(RelaxSpec, d.get("relax"), "relax"),
                   cluster=_section(ClusterSpec, d.get("cluster", {}), "cluster")
                   or ClusterSpec(), base_dir=base_dir)
        spec.validate()
        return spec

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"name": self.name, "base": self.base,
                             "grid": {k: list(v) for k, v in self.grid}}
        if self.explicit is not None:
            d["grid"]["points"] = [{k: v[0] for k, v in p} for p in self.explicit]
        for key in ("bisect", "relax", "cluster"):
            sec = getattr(self, key)
            if sec is not None:
                d[key] = dataclasses.asdict(sec)
        return d

    # -- checks ---------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`SweepError` naming the first problem; builds every case's scene."""
        keys = self.axis_keys()
        both = {k for p in (self.explicit or ()) for k, _ in p} & {k for k, _ in self.grid}
        if both:
            raise SweepError(f"[grid] sets {sorted(both)} both in points and as an axis")
        c = self.cluster
        if c.workers < 1 or c.threads_per_worker < 1:
            raise SweepError("[cluster] workers and threads_per_worker must be >= 1")
        r = self.relax
        if r is not None and not (r.energy_rate > 0 and r.max_time > 0 and 0 < r.dt
                                  <= r.every <= r.max_time):
            raise SweepError("[relax] needs energy_rate > 0 and 0 < dt <= every <= max_time")
        b = self.bisect
        if b is not None:
            from vesifem.sweep.bisect import CRITERIA

            if b.key in keys:
                raise SweepError(f"[bisect] key {b.key} is also a [grid] axis")
            if b.criterion not in CRITERIA:
                raise SweepError(f"[bisect] criterion must be one of {sorted(CRITERIA)}, got "
                                 f"{b.criterion!r}")
            if not (math.isfinite(b.low) and math.isfinite(b.high) and b.low < b.high):
                raise SweepError(f"[bisect] need low < high, got {b.low}, {b.high}")
            if b.parallel < 1:
                raise SweepError(f"[bisect] parallel must be >= 1, got {b.parallel}")
            if b.log and not b.low > 0:
                raise SweepError(f"[bisect] log = true needs low > 0, got {b.low}")
            span = b.high / b.low - 1 if b.log else b.high - b.low
            if not 0 < b.width < span:
                raise SweepError(f"[bisect] width must lie in (0, {span:g}) "
                                 f"({'high/low - 1' if b.log else 'high - low'}), got "
                                 f"{b.width}")
            if not isinstance(_get(self.base, b.key), float):
                raise SweepError(f"[bisect] key {b.key} is not a number-valued scene key")
        for point in self.points():
            for value in self.probe_values():
                self.scene(point, value)

    def probe_values(self) -> tuple:
        """Values of the bisected key that every grid point may run (endpoints, extras)."""
        b = self.bisect
        return (None,) if b is None else (b.low, b.high, *b.also)

    # -- cases ----------------------------------------------------------------------------
    def axis_keys(self) -> list[str]:
        """The scene keys the grid sets (explicit points' keys first)."""
        keys = [k for p in (self.explicit or ()) for k, _ in p]
        return list(dict.fromkeys(keys + [k for k, _ in self.grid]))

    def points(self) -> list[dict[str, Any]]:
        """The grid points, each {"section.key": value}: every explicit point
        (``[[grid.points]]``) times the product of the axes, in file order."""
        keys = [k for k, _ in self.grid]
        explicit = [dict((k, v[0]) for k, v in p) for p in self.explicit] \
            if self.explicit else [{}]
        return [{**e, **dict(zip(keys, vals, strict=True))} for e in explicit
                for vals in itertools.product(*(v for _, v in self.grid))]

    def overrides(self, point: dict[str, Any], value: float | None) -> dict[str, Any]:
        """The scene keys one case sets: the grid point and the bisected key's value."""
        o = dict(point)
        if value is not None and self.bisect is not None:
            o[self.bisect.key] = float(value)
        return o

    def scene_dict(self, point: dict[str, Any], value: float | None = None) -> dict:
        d = copy.deepcopy(self.base)
        for k, v in self.overrides(point, value).items():
            _set(d, k, v)
        return d

    def scene(self, point: dict[str, Any], value: float | None = None) -> Scene:
        """The validated scene of one case (SweepError naming the case otherwise)."""
        o = self.overrides(point, value)
        try:
            return Scene.from_dict(self.scene_dict(point, value), name=case_id(o),
                                   base_dir=self.base_dir)
        except SceneError as exc:
            raise SweepError(f"case {case_id(o)}: {exc}") from None


def case_id(overrides: dict[str, Any]) -> str:
    """A readable, file-name-safe name of a case from its overrides, e.g.
    ``reduced_volume=0.635_wall=true_ca=0.52``."""
    parts = []
    for k, v in overrides.items():
        field = k.split(".")[-1]
        if isinstance(v, bool):
            s = "true" if v else "false"
        elif isinstance(v, float):
            s = f"{v:.6g}"
        else:
            s = str(v)
        parts.append(f"{field}={s}")
    return "_".join(parts) or "base"


# -- helpers ---------------------------------------------------------------------------------

def _base_scene(base: dict, base_dir: str) -> dict:
    """The base scene as a full, validated dict (its file, if named, then the overrides)."""
    file = base.pop("scene", None)
    d: dict = Scene().to_dict()
    if file is not None:
        path = Path(file) if Path(file).is_absolute() else Path(base_dir) / file
        d = Scene.from_toml(path).to_dict()
    for sec, vals in base.items():
        if not isinstance(vals, dict):
            raise SweepError(f"[base] {sec} must be a scene section (a table)")
        for k, v in vals.items():
            _set(d, f"{sec}.{k}", v, check=False)
    try:
        return Scene.from_dict(d, base_dir=base_dir).to_dict()
    except SceneError as exc:
        raise SweepError(f"[base] {exc}") from None


def _flatten(grid: dict, prefix: str = "") -> dict[str, list]:
    out: dict[str, list] = {}
    for k, v in grid.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        elif isinstance(v, list):
            out[key] = v
        else:
            raise SweepError(f"[grid] {key} must be a list of values")
    return out


def _select_points(points: list, key: str, value) -> list:
    """The explicit grid points whose ``key`` is one of ``value`` (a value or a list)."""
    values = value if isinstance(value, list) else [value]
    kept = [p for p in points if isinstance(p, dict) and _flatten_point(p).get(key) in values]
    if not kept:
        raise SweepError(f"--set {key}: no [[grid.points]] has {key} in {values}")
    return kept


def _flatten_point(point: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in point.items():
        if isinstance(v, dict):
            out.update(_flatten_point(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _get(d: dict, key: str):
    sec, _, field = key.partition(".")
    if sec not in d or not isinstance(d[sec], dict) or field not in d[sec]:
        raise SweepError(f"{key!r} is not a scene key (section.key, e.g. model.ca)")
    return d[sec][field]


def _set(d: dict, key: str, value, check: bool = True) -> None:
    sec, _, field = key.partition(".")
    if sec not in d or not isinstance(d[sec], dict):
        raise SweepError(f"{key!r} is not a scene key (section.key, e.g. model.ca)")
    if check:
        _get(d, key)
    d[sec][field] = value


def _section(typ, values, name: str):
    if values is None:
        return None
    if not isinstance(values, dict):
        raise SweepError(f"[{name}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(typ)}
    bad = set(values) - set(fields)
    if bad:
        raise SweepError(f"unknown key(s) {sorted(bad)} in [{name}]")
    missing = [f.name for f in fields.values()
               if f.default is dataclasses.MISSING and f.name not in values]
    if missing:
        raise SweepError(f"[{name}] needs {missing}")
    conv: dict[str, Any] = {}
    for k, v in values.items():
        try:
            if k == "also":
                conv[k] = tuple(float(x) for x in v)
            elif fields[k].type in ("float", float):
                conv[k] = float(v)
            elif fields[k].type in ("bool", bool):
                conv[k] = bool(v)
            elif fields[k].type in ("int", int):
                conv[k] = int(v)
            else:
                conv[k] = str(v)
        except (TypeError, ValueError) as exc:
            raise SweepError(f"[{name}] {k} = {v!r}: {exc}") from None
    return typ(**conv)
