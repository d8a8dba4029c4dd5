"""Running a sweep on Dask distributed: shared shapes, cases, bisections, one results table.

``run_sweep(spec, out)`` lays out::

    OUT/sweep.toml          the sweep as given (a re-run must use the same one)
    OUT/shapes/KEY/         one relaxation run per (reduced volume, kind, mesh, operator)
    OUT/cases/CASE/         one ordinary run directory per case
    OUT/results.csv         one row per case (parameters, status, t_tr, final β, θ, D_xy, h,
                            lift velocity, seconds, nodes, integrator, operator, ...)
    OUT/brackets.csv        per grid point of a bisection: its status and bracket

Cases are submitted to a ``distributed.Client``: a ``LocalCluster`` of ``[cluster] workers``
processes × 1 task each, with ``threads_per_worker`` numba/BLAS/OpenMP threads per process (set
in the environment before the workers start), or an existing scheduler (``scheduler=``). A
case waits for its shape (a Dask dependency); a bisection submits its next value when the
previous one has finished. Re-running skips finished cases and resumes interrupted ones
(:mod:`vesifem.sweep.cases`), so the same sweep directory converges to the same table; the
finished cases are read back by the driver itself before anything is submitted, so the table
holds them from the start. The directory keeps its sweep (``sweep.json``): another grid or base
is refused, another ``[cluster]`` (``--workers``) is not.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from vesifem.dynamics.outputs import atomic_write
from vesifem.sweep import cases
from vesifem.sweep.bisect import CRITERIA, Bracket, max_cases, next_values
from vesifem.sweep.spec import SweepError, SweepSpec, case_id

logger = logging.getLogger(__name__)

THREAD_VARIABLES = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                    "MKL_NUM_THREADS")


@dataclass
class Group:
    """One grid point: its single case, or its bisection."""

    point: dict[str, Any]
    results: dict[float, bool | None] = field(default_factory=dict)
    submitted: set = field(default_factory=set)
    chain: set = field(default_factory=set)  # the bisection's own values (ends, midpoints)

    @property
    def name(self) -> str:
        return case_id(self.point)


class SweepRun:
    """The bookkeeping of one sweep: what to submit, what has finished (no Dask in here)."""

    def __init__(self, spec: SweepSpec, out: Path):
        self.spec, self.out = spec, Path(out)
        self.groups = [Group(p) for p in spec.points()]
        self.rows: dict[str, dict] = {}
        self.shape_dirs: dict[str, dict] = {}

    # -- what a case is ---------------------------------------------------------------------
    def case_dir(self, group: Group, value: float | None) -> Path:
        return self.out / "cases" / case_id(self.spec.overrides(group.point, value))

    def shape_for(self, group: Group) -> tuple[str, dict] | None:
        """(directory, relaxation scene) of the group's shared shape, or None."""
        if self.spec.relax is None:
            return None
        rs = cases.relax_scene_dict(self.spec.scene_dict(group.point), asdict(self.spec.relax))
        return str(self.out / "shapes" / cases.shape_key(rs)), rs

    def take_next(self, group: Group) -> list[float | None]:
        """Values of the group to submit now (not submitted before); the bisection's next
        values join its chain. The bracket uses the chain only (ends and midpoints, not the
        ``also`` values), and a round starts only when the previous one has finished, so that
        a restarted sweep, whose finished cases come back in any order, bisects through the
        same values."""
        b = self.spec.bisect
        if b is None:
            vals: list[float | None] = [None]
        elif any(v not in group.results for v in group.chain):
            vals = list(b.also)  # a round is still running: the next waits for all of it
        else:
            pending = self.bracket(group).pending
            group.chain.update(pending)
            vals = [*pending, *b.also]  # the bisection's chain first: it is sequential
        return [v for v in vals if v not in group.submitted]

    def bracket(self, group: Group) -> Bracket:
        b = self.spec.bisect
        assert b is not None
        known = {v: r for v, r in group.results.items() if v in group.chain}
        return next_values(known, b.low, b.high, b.width, b.log, b.parallel)

    def expected_total(self) -> int:
        b = self.spec.bisect
        per = 1 if b is None else max_cases(b.low, b.high, b.width, b.log, b.parallel) + \
            len(b.also)
        return per * len(self.groups)

    def read_back(self, group: Group, value: float | None) -> dict | None:
        """The results row of a case that finished in an earlier run of the sweep (read
        here, without a worker, so that a restarted sweep's table holds every finished case
        from its start), or None: the case is to run or resume, or its shape is not cached."""
        d = self.case_dir(group, value)
        if cases.previous_outcome(d) is None:
            return None
        shape = self.shape_for(group)
        result = None if shape is None else cases.cached_shape(Path(shape[0]))
        if shape is not None and result is None:
            return None
        return cases.run_case(str(d), self.spec.scene_dict(group.point, value), result,
                              self.spec.base_dir)

    def ready(self, group: Group) -> tuple[list[float | None], int]:
        """The group's values to submit now, after recording those finished in an earlier
        run (:meth:`read_back`; a bisection moves on through every round that finished
        before); and how many were read back."""
        to_run: list[float | None] = []
        n_read = 0
        values = self.take_next(group)
        while values:
            for value in values:
                group.submitted.add(value)
                row = self.read_back(group, value)
                if row is None:
                    to_run.append(value)
                else:
                    self.record(group, value, row)
                    n_read += 1
            values = [] if to_run or self.spec.bisect is None else self.take_next(group)
        return to_run, n_read

    # -- results ----------------------------------------------------------------------------
    def record(self, group: Group, value: float | None, row: dict) -> None:
        o = self.spec.overrides(group.point, value)
        full = {k.split(".")[-1]: v for k, v in o.items()}
        full.update(row, group=group.name)
        self.rows[str(row["case"])] = full
        if self.spec.bisect is not None and value is not None:
            group.results[value] = CRITERIA[self.spec.bisect.criterion](row)
        self.write_tables()

    def write_tables(self) -> None:
        params = list(dict.fromkeys(k.split(".")[-1] for k in self.spec.axis_keys()))
        if self.spec.bisect is not None:
            params.append(self.spec.bisect.key.split(".")[-1])
        cols = params + [c for c in cases.ROW_COLUMNS if c not in params]
        rows = [self.rows[k] for k in sorted(self.rows)]
        atomic_write(self.out / "results.csv", _csv(cols, rows))
        if self.spec.bisect is not None:
            brows = []
            for g in self.groups:
                br = self.bracket(g)
                brows.append({**{k.split(".")[-1]: v for k, v in g.point.items()},
                              "group": g.name, "status": br.status,
                              "low": math.nan if br.low is None else br.low,
                              "high": math.nan if br.high is None else br.high,
                              "cases": len(g.results)})
            if brows:
                atomic_write(self.out / "brackets.csv", _csv(list(brows[0]), brows))


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v).replace(",", ";").replace("\n", " ")


def _csv(cols: list[str], rows: list[dict]) -> str:
    lines = [",".join(cols)]
    lines += [",".join(_fmt(r.get(c, "")) for c in cols) for r in rows]
    return "\n".join(lines) + "\n"


# -- Dask --------------------------------------------------------------------------------------

@contextmanager
def client_for(spec: SweepSpec, scheduler: str | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: to ``scheduler`` if given, else to a new LocalCluster of
    ``spec.cluster.workers`` processes × 1 task, each with ``threads_per_worker`` numba/BLAS
    threads (environment set before the worker processes start)."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        with Client(scheduler) as client:
            yield client
        return
    threads = str(spec.cluster.threads_per_worker)
    env = {v: threads for v in THREAD_VARIABLES}
    # distributed's nanny writes its pre-spawn environment into this process's os.environ
    # at every worker spawn (measured: NUMBA_NUM_THREADS stayed "1" after the cluster
    # closed), and numba rereads it at each later compilation, which then fails ("Cannot
    # set NUMBA_NUM_THREADS to a different value once the threads have been launched"): put
    # the caller's values back
    saved = {v: os.environ.get(v) for v in THREAD_VARIABLES}
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ": env,
                              "distributed.scheduler.allowed-failures": 1}):
            with LocalCluster(n_workers=spec.cluster.workers, threads_per_worker=1,
                              processes=True, dashboard_address=":0", env=env,
                              silence_logs=logging.ERROR) as cluster, \
                    Client(cluster) as client:
                yield client
    finally:
        for v, value in saved.items():
            if value is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = value


def run_sweep(spec: SweepSpec, out, scheduler: str | None = None,
              progress: bool = True) -> list[dict]:
    """Run (or continue) the sweep ``spec`` in directory ``out``; the results rows.

    Raises:
        SweepError: ``out`` holds another sweep.
    """
    from distributed import as_completed

    out = Path(out)
    _check_directory(spec, out)
    sr = SweepRun(spec, out)
    bar = _progress(sr.expected_total(), progress, spec.name)
    with client_for(spec, scheduler) as client:
        shapes: dict[str, Any] = {}
        futures: dict[Any, tuple[Group, float | None]] = {}
        pending = as_completed()

        def submit(group: Group) -> None:
            to_run, n_read = sr.ready(group)
            bar.update(n_read)
            for value in to_run:
                submit_case(group, value)

        def submit_case(group: Group, value: float | None) -> None:
            shape = sr.shape_for(group)
            dep = None
            if shape is not None:
                if shape[0] not in shapes:
                    shapes[shape[0]] = client.submit(cases.relax_shape, shape[0], shape[1],
                                                     spec.base_dir, key=f"shape-{shape[0]}",
                                                     pure=False)
                dep = shapes[shape[0]]
            d = sr.case_dir(group, value)
            fut = client.submit(cases.run_case, str(d), spec.scene_dict(group.point, value),
                                dep, spec.base_dir, key=f"case-{d}", pure=False)
            futures[fut] = (group, value)
            pending.add(fut)

        for g in sr.groups:
            submit(g)
        for fut in pending:
            group, value = futures.pop(fut)
            d = sr.case_dir(group, value)
            try:
                row = fut.result()
            except Exception as exc:  # a worker died (memory, signal) or an unexpected error
                msg = f"{type(exc).__name__}: {exc}".strip()
                logger.error("case %s failed outside its run: %s", d.name, msg)
                row = cases.failure_row(d, spec.scene_dict(group.point, value), "worker", msg)
            sr.record(group, value, row)
            bar.update(1)
            bar.set_postfix_str(f"{d.name}: {row['status']}")
            submit(group)
    bar.close()
    return [sr.rows[k] for k in sorted(sr.rows)]


def _check_directory(spec: SweepSpec, out: Path) -> None:
    """Store the sweep in ``out`` or check that it is the one stored there (a sweep stored
    before a scene key was added to vesifem is the same sweep if that key has its default;
    the [cluster] section says how the cases run, not which, and may change)."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    stored = out / "sweep.json"
    mine = spec.to_dict()
    if stored.exists():
        old = _with_scene_defaults(json.loads(stored.read_text()))
        if _identity(old) != _identity(mine):
            raise SweepError(f"{out} holds another sweep (sweep.json differs); use a new "
                             "--out directory")
    atomic_write(stored, json.dumps(mine, sort_keys=True, default=list))


def _identity(sweep: dict) -> str:
    """What makes two stored sweeps the same: everything but [cluster]."""
    import json

    return json.dumps({k: v for k, v in sweep.items() if k != "cluster"}, sort_keys=True,
                      default=list)


def _with_scene_defaults(sweep: dict) -> dict:
    """A stored sweep's dict with the scene keys its base lacks set to their defaults."""
    import json

    from vesifem.dynamics.scene import Scene

    defaults = json.loads(json.dumps(Scene().to_dict(), default=list))
    base = sweep.get("base", {})
    for sec, values in defaults.items():
        if isinstance(values, dict) and isinstance(base.get(sec), dict):
            for key, value in values.items():
                base[sec].setdefault(key, value)
    return sweep


def _progress(total: int, enabled: bool, name: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="case", disable=not enabled,
                file=sys.stderr)
