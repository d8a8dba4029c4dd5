"""What a run writes: diagnostics rows, VTU frames, checkpoints, the summary, progress.

* ``diagnostics.csv`` - one row per output step (appended and fsynced row by row);
* ``frames/frame_NNNNNNN.vtu`` + ``vesicle.vtu.series`` - the shape at an output step with the
  fields *of that shape* (tension, forces, velocity);
* ``checkpoint.npz`` - the state and the run's history at a checkpoint step, replaced
  atomically;
* ``summary.json`` - scene, status, fault, transition time, timings, provenance.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vesifem.dynamics.scene import Scene
from vesifem.dynamics.state import VesicleState
from vesifem.geometry.mesh import SurfaceMesh
from vesifem.io.tables import read_csv

logger = logging.getLogger(__name__)

COLUMNS = ["t", "step", "area", "volume", "reduced_volume", "energy", "L1", "L2", "L3", "beta",
           "theta", "taylor_dxy", "height", "lift_velocity", "area_drift", "volume_drift",
           "min_angle_deg", "edge_ratio", "gmres_iterations", "solver_residual", "step_seconds",
           "bending_s", "bem_s", "tension_s", "io_s", "dt", "rejected", "error_estimate"]

#: Columns of steps.csv: every attempted step (reported units) and its outcome.
STEP_COLUMNS = ["t", "dt", "error_estimate", "outcome", "beta"]


def atomic_write(path: Path, data: bytes | str) -> None:
    """Write to a temporary name, fsync, rename: a reader never sees a partial file."""
    tmp = path.with_name(f".{path.name}.tmp")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


def read_diagnostics(path) -> dict:
    """diagnostics.csv as a dict of float arrays (columns missing from older runs: NaN)."""
    rows = read_csv(path)
    return {c: np.array([float(r[c]) if r.get(c) not in (None, "", "None") else np.nan
                         for r in rows]) for c in COLUMNS}


def transition_time(t: np.ndarray, beta: np.ndarray) -> float | None:
    """First time β crosses 0 from below (linear interpolation), or None."""
    t, beta = np.asarray(t, float), np.asarray(beta, float)
    idx = np.flatnonzero((beta[:-1] < 0) & (beta[1:] >= 0))
    if idx.size == 0:
        return None
    i = idx[0]
    return float(t[i] - beta[i] * (t[i + 1] - t[i]) / (beta[i + 1] - beta[i]))


# -- checkpoints -------------------------------------------------------------------------------


@dataclass(frozen=True)
class History:
    """What the run carries besides the state: references and the last output row's values
    (simulation quantities in reported units)."""

    area0: float
    volume0: float
    h_prev: float
    t_prev: float
    e_prev: float
    reference_area: float
    dt_next: float = float("nan")
    rejected: float = 0.0
    wall_seconds: float = 0.0  # of the run, all its processes, when the checkpoint was written
    frozen_since: float = float("nan")  # when the frozen edges' first flips were made (reported)
    flipped_at: float = float("nan")  # when the last edge flips were made (reported)


def save_checkpoint(path: Path, state: VesicleState, history: History,
                    triangles: np.ndarray | None = None,
                    preconditioner: dict[str, np.ndarray] | None = None,
                    frozen_edges: np.ndarray | None = None) -> None:
    """Write the state and history; ``triangles``: the mesh's connectivity where edge flips
    changed it (None: the run's initial mesh); ``preconditioner``: the lagged factorisations'
    snapshot (:meth:`~vesifem.dynamics.semi_implicit.LaggedFactorisation.snapshot`), if any;
    ``frozen_edges``: (K, 2) the edges that recent edge flips made, which the next ones
    leave (:func:`vesifem.geometry.flips.delaunay_flips`)."""
    buf = io.BytesIO()
    n = state.points.shape
    extra = {} if triangles is None else {"triangles": np.asarray(triangles, dtype=np.int64)}
    if frozen_edges is not None and len(frozen_edges):
        extra["frozen_edges"] = np.asarray(frozen_edges, dtype=np.int64).reshape(-1, 2)
    extra.update(preconditioner or {})
    np.savez(buf, points=state.points, tension=state.tension, t=state.t, step=state.step,
             past_t=np.array([t for t, _ in state.past], dtype=np.float64),
             past_points=np.array([p for _, p in state.past]).reshape(-1, *n),
             **_solutions_arrays(state), **asdict(history), **extra)
    atomic_write(path, buf.getvalue())


def _solutions_arrays(state: VesicleState) -> dict[str, np.ndarray]:
    """The state's saddle solutions (the warm start, :attr:`VesicleState.solutions`) as
    checkpoint arrays: a resumed run starts its next solve from the same iterate, so that it
    repeats the uninterrupted run bitwise."""
    if not state.solutions:
        return {}
    return {"solutions_t": np.array([t for t, _ in state.solutions], dtype=np.float64),
            "solutions_z": np.array([z for _, z in state.solutions])}


def load_triangles(path: Path) -> np.ndarray | None:
    """The connectivity a checkpoint was written with, if edge flips had changed it."""
    with np.load(path, allow_pickle=False) as ck:
        return np.array(ck["triangles"]) if "triangles" in ck.files else None


def load_frozen_edges(path: Path) -> np.ndarray:
    """(K, 2) the edges that a checkpoint's recent edge flips made (none: (0, 2))."""
    with np.load(path, allow_pickle=False) as ck:
        if "frozen_edges" not in ck.files:
            return np.zeros((0, 2), dtype=np.int64)
        return np.array(ck["frozen_edges"], dtype=np.int64)


def load_preconditioner(path: Path) -> dict[str, np.ndarray] | None:
    """The lagged factorisations' snapshot a checkpoint was written with, if any."""
    with np.load(path, allow_pickle=False) as ck:
        if "precond_meta" not in ck.files:
            return None
        return {k: np.array(ck[k]) for k in ("precond_meta", "precond_points")}


def load_checkpoint(path: Path) -> tuple[VesicleState, History]:
    with np.load(path, allow_pickle=False) as ck:
        past = tuple(zip(ck["past_t"], ck["past_points"])) if "past_t" in ck.files else ()
        solutions = tuple(zip(ck["solutions_t"], ck["solutions_z"])) \
            if "solutions_t" in ck.files else ()
        state = VesicleState(ck["points"], ck["tension"], float(ck["t"]), int(ck["step"]),
                             past, solutions)
        history = History(**{k: float(ck[k]) for k in History.__dataclass_fields__
                             if k in ck.files})
    return state, history


# -- rows and frames ---------------------------------------------------------------------------


class Writer:
    """Diagnostics rows, attempted steps and VTU frames of one run directory.

    On resume from a checkpoint at (step, t), the rows and frames written after it (and an
    off-grid final row of an earlier, shorter run) are dropped, and so are the attempts from
    t on: the resumed run writes them again, as an uninterrupted run would.

    Args:
        out: the run directory.
        scene: the scene (written as scene.toml).
        mesh: the surface mesh topology (frames).
        on_grid: (step, reported t) -> whether a row is a regular output.
        resume: (step, reported t) of the checkpoint of a resumed run, None for a fresh one.
    """

    def __init__(self, out: Path, scene: Scene, mesh: SurfaceMesh, on_grid,
                 resume: tuple[int, float] | None):
        self.out = out
        self.mesh = mesh
        (out / "frames").mkdir(parents=True, exist_ok=True)
        self.csv_path = out / "diagnostics.csv"
        self.steps_path = out / "steps.csv"
        self.series_path = out / "vesicle.vtu.series"
        self.frames: list[dict] = []
        keep: list[dict] = []
        attempts: list[dict] = []
        if resume is not None:
            step0, t0 = resume

            def kept(step: int, t: float) -> bool:
                return step <= step0 and (step == 0 or on_grid(step, t))

            keep = [r for r in read_csv(self.csv_path)
                    if kept(int(float(r["step"])), float(r["t"]))]
            if self.steps_path.exists():
                attempts = [a for a in read_csv(self.steps_path)
                            if a["outcome"] == "initial"
                            or float(a["t"]) < t0 - 1e-12 * max(1.0, abs(t0))]
            if self.series_path.exists():
                s = json.loads(self.series_path.read_text())
                self.frames = [fr for fr in s.get("files", []) if kept(fr["step"], fr["time"])]
        for path, cols, rows in ((self.csv_path, COLUMNS, keep),
                                 (self.steps_path, STEP_COLUMNS, attempts)):
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)
        atomic_write(out / "scene.toml", scene.to_toml())

    def attempts(self, attempts, time_scale: float, beta: float) -> None:
        """Append attempted steps (:class:`vesifem.dynamics.stepper.Attempt`); ``beta``: the
        shape parameter after the accepted one (the last)."""
        with open(self.steps_path, "a", newline="") as f:
            w = csv.writer(f)
            for a in attempts:
                w.writerow([a.t * time_scale, a.dt * time_scale, a.error, a.outcome,
                            beta if a.outcome in ("accepted", "initial") else ""])

    def row(self, row: dict) -> None:
        with open(self.csv_path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=COLUMNS).writerow(row)
            f.flush()
            os.fsync(f.fileno())

    def frame(self, step: int, t: float, P: np.ndarray, data: dict) -> None:
        from vesifem.io import write_mesh

        name = f"frames/frame_{step:07d}.vtu"
        write_mesh(self.out / name, self.mesh.with_points(P), data)
        self.frames = sorted([fr for fr in self.frames if fr["step"] != step]
                             + [{"name": name, "time": t, "step": step}],
                             key=lambda fr: fr["step"])
        series = {"file-series-version": "1.0", "files": self.frames}
        atomic_write(self.series_path, json.dumps(series, indent=1))


# -- provenance --------------------------------------------------------------------------------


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


def git_commit() -> str | None:
    """The commit of the vesifem source tree (with '+dirty' for local changes), or None."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def thread_counts() -> dict:
    """numba's thread count, the BLAS pools (threadpoolctl, where installed) and the
    environment variables that set them."""
    import numba

    out: dict = {"numba": numba.get_num_threads(), "cpu_count": os.cpu_count()}
    try:
        from threadpoolctl import threadpool_info

        out["blas"] = [{k: p.get(k) for k in ("internal_api", "num_threads", "version")}
                       for p in threadpool_info()]
    except ImportError:  # pragma: no cover
        pass
    out["environment"] = {k: os.environ[k] for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                     "NUMBA_NUM_THREADS", "MKL_NUM_THREADS")
                          if k in os.environ}
    return out


#: the commit of the source tree when this module was imported: the code a long-lived process
#: (a Dask worker of a sweep) actually runs, even after later commits to the checkout
IMPORTED_COMMIT = git_commit()


def provenance(bem_options) -> dict:
    """What made a run: the commit of the code that ran (``git_commit``, taken at import;
    ``source_changed_since_import`` when the checkout has moved on since), the command, thread
    counts and the single-layer options."""
    out: dict[str, Any] = {"git_commit": IMPORTED_COMMIT,
                           "command": [sys.executable, *sys.argv],
                           "threads": thread_counts(), "bem_options": asdict(bem_options)}
    now = git_commit()
    if now != IMPORTED_COMMIT:
        out["source_changed_since_import"] = True
    return out


# -- progress ----------------------------------------------------------------------------------


class Progress:
    """A tqdm bar on a terminal; elsewhere (a log file, CI) one plain line per tenth of the
    run on stderr.

    Args:
        total: steps of the run.
        initial: steps already done (resume).
        desc: the scene's name.
        enabled: False prints nothing.
        stream: where to write (stderr).
    """

    def __init__(self, total: int, initial: int, desc: str, enabled: bool = True,
                 stream=None):
        self.stream = stream or sys.stderr
        self.total, self.done, self.initial, self.desc = total, initial, initial, desc
        self.enabled = enabled
        self.bar = None
        self.postfix: dict = {}
        self.t0 = time.perf_counter()
        self.next_line = initial + max(1, total // 10)
        if enabled and self.stream.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True,
                            desc=desc, file=self.stream)

    def update(self, to: int | None = None, **postfix) -> None:
        """Advance to ``to`` units (default: one more)."""
        new = self.done + 1 if to is None else int(to)
        delta, self.done = new - self.done, new
        self.postfix.update(postfix)
        if self.bar is not None:
            if delta:
                self.bar.update(delta)
            if postfix:
                self.bar.set_postfix(**postfix)
        elif self.enabled and (self.done >= self.next_line or self.done == self.total):
            rate = (time.perf_counter() - self.t0) / max(1, self.done - self.initial)
            extra = " ".join(f"{k}={v}" for k, v in self.postfix.items())
            print(f"{self.desc}: step {self.done}/{self.total} {extra} ({rate:.2f} s/step "
                  "in this process)", file=self.stream, flush=True)
            self.next_line = self.done + max(1, self.total // 10)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
