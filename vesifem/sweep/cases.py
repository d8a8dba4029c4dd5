"""One case of a sweep, and the shared relaxed shapes: worker functions on plain data.

Every case is an ordinary run directory (:func:`vesifem.dynamics.run.run`), so it is
checkpointed and resumable by itself. :func:`run_case` decides from what the directory holds:

* ``summary.json`` says "completed" or "failed": nothing is run, its row is read back (a failed
  case is not retried: its reason stays in the table);
* a ``checkpoint.npz`` from an interrupted (or killed) process: the run is resumed;
* otherwise the run starts from the beginning.

A failure the run cannot record itself (a worker killed for memory, an error outside the step
loop) is written by the sweep as ``sweep_failure.json`` in the case directory, which counts as
"failed" on the next start too.

:func:`relax_shape` makes one relaxed initial shape: the Ca = 0 free-space run of the case's
shape until the relative energy rate |dE/dt|/E falls below ``[relax] energy_rate`` (not a
fixed time), written as ``relaxed.vtu`` (readable as ``[shape] kind = "file"``) and shared by
every case of that (reduced volume, kind, mesh, operator).
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
from pathlib import Path
from typing import Any

from vesifem.dynamics.outputs import atomic_write, read_diagnostics
from vesifem.dynamics.prepare import RELAX_AREA_RELAXATION, RELAX_METHOD

logger = logging.getLogger(__name__)

#: columns of a sweep's results.csv after the parameters
ROW_COLUMNS = ["case", "group", "reduced_volume", "kind", "wall", "h0", "ca",
               "perturbation", "level", "status", "reason", "t_tr", "beta", "theta", "taylor_dxy",
               "height", "lift_velocity", "reduced_volume_final", "t_final", "horizon",
               "seconds", "nodes", "integrator", "operator", "dt", "tol", "energy_8pi",
               "relax_converged"]


# -- relaxed shapes --------------------------------------------------------------------------

def relax_scene_dict(scene: dict, relax: dict) -> dict:
    """The relaxation run of a case's scene (a dict of sections): Ca = 0, free space, the
    relaxation integrator, area and volume restored after every step, no perturbation, no edge
    flips, stop on the energy rate."""
    d = copy.deepcopy(scene)
    d["name"] = "relax"
    d["shape"].update(relax_time=0.0, perturbation=0.0)
    d["model"].update(ca=0.0, wall=False, area_correction=True, volume_correction=True,
                      area_relaxation=max(float(d["model"]["area_relaxation"]),
                                          RELAX_AREA_RELAXATION))
    d["time"].update(integrator=RELAX_METHOD, dt=relax["dt"], end=relax["max_time"],
                     adaptive=False)
    # the relaxed mesh keeps its structured connectivity: flips would make every case start
    # on an irregular mesh (measured: t_tr -2 % at v = 0.63, Ca = 2, where 162 -> 642
    # structured nodes move the demo's t_tr by 0.5 %); cases flip when their dynamics needs it
    d["model"]["flip_angle"] = 0.0
    d["stop"].update(energy_rate=relax["energy_rate"], after_transition=0.0)
    d["output"].update(every=relax["every"], checkpoint_every=relax["every"], vtu=False,
                       plots=False)
    return d


def shape_key(relax_scene: dict) -> str:
    """Directory name of a relaxed shape: readable parameters and a hash of its scene."""
    sh, m = relax_scene["shape"], relax_scene["model"]
    digest = hashlib.sha1(json.dumps(relax_scene, sort_keys=True).encode()).hexdigest()[:8]
    what = sh["file"].rsplit("/", 1)[-1] if sh["kind"] == "file" else \
        f"{sh['kind']}-v{sh['reduced_volume']:.6g}-level{sh['level']}"
    return f"{what}-{m['operator']}-{digest}"


def relax_shape(shape_dir: str, relax_scene: dict, base_dir: str = ".") -> dict:
    """Run (or resume, or read back) one shared relaxation.

    Returns:
        {"status": "completed" | "failed", "file": path of relaxed.vtu, "energy_8pi": E/8π of
        the relaxed shape, "rate": the last measured |dE/dt|/E, "converged": rate below the
        tolerance, "reason": why it failed ("" otherwise)}.
    """
    out = Path(shape_dir)
    info = out / "shape.json"
    cached = cached_shape(out)
    if cached is not None:
        return cached
    res = _run_dir(out, relax_scene, base_dir)
    if res["status"] != "completed":
        return {"status": "failed", "file": "", "energy_8pi": math.nan, "rate": math.nan,
                "converged": False, "reason": f"relaxation {res['status']}: {res['reason']}"}
    diag = read_diagnostics(out / "diagnostics.csv")
    t, e = diag["t"], diag["energy"]
    rate = float(abs(e[-1] - e[-2]) / (t[-1] - t[-2]) / e[-1]) if t.size > 1 else math.inf
    tol = float(relax_scene["stop"]["energy_rate"])
    result = {"status": "completed", "file": str((out / "final.vtu").resolve()),
              "energy_8pi": float(e[-1] / (8 * math.pi)), "rate": rate,
              "converged": bool(rate < tol), "reason": ""}
    if not result["converged"]:
        logger.warning("relaxed shape %s: energy rate %.2e still above %.2e at t = %g",
                       out.name, rate, tol, t[-1])
    atomic_write(info, json.dumps(result, indent=1))
    return result


def cached_shape(shape_dir: Path) -> dict | None:
    """The result of :func:`relax_shape` for a relaxation that has finished, else None."""
    info = Path(shape_dir) / "shape.json"
    return json.loads(info.read_text()) if info.exists() else None


def with_shape(scene: dict, shape: dict) -> dict:
    """A case's scene started from a relaxed shape file (its perturbation is applied to it)."""
    d = copy.deepcopy(scene)
    d["shape"].update(kind="file", file=shape["file"], relax_time=0.0)
    return d


# -- cases -----------------------------------------------------------------------------------

def run_case(case_dir: str, scene: dict, shape: dict | None = None,
             base_dir: str = ".") -> dict:
    """Run, resume or read back one case; its results row (without the parameters).

    Args:
        case_dir: the case's run directory.
        scene: the case's scene (a dict of sections).
        shape: the result of :func:`relax_shape` to start from, or None (the scene's own
            initial shape and relaxation).
        base_dir: directory that relative paths in the scene refer to.
    """
    out = Path(case_dir)
    if shape is not None and shape["status"] != "completed":
        if previous_outcome(out) is None:
            record_failure(out, "shape", shape["reason"])
        res = previous_outcome(out) or {}
    else:
        res = _run_dir(out, scene if shape is None else with_shape(scene, shape), base_dir)
    row = case_row(out, scene)
    row["status"], row["reason"] = res["status"], res["reason"]
    if shape is not None:
        row["energy_8pi"] = shape["energy_8pi"]
        row["relax_converged"] = shape["converged"]
    return row


def _run_dir(out: Path, scene_dict: dict, base_dir: str) -> dict:
    """Run, resume or read back the run directory ``out``: {"status", "reason"}."""
    from vesifem.dynamics.monitor import SimulationError
    from vesifem.dynamics.run import run
    from vesifem.dynamics.scene import Scene, SceneError

    done = previous_outcome(out)
    if done is not None:
        return done
    resume = (out / "checkpoint.npz").exists() and (out / "scene.toml").exists()
    try:
        scene = Scene.from_dict(scene_dict, name=scene_dict.get("name", out.name),
                                base_dir=base_dir)
        run(scene, out=out, resume=resume, progress=False)
    except SimulationError as exc:  # recorded in summary.json by the run itself
        return {"status": "interrupted" if exc.reason == "interrupted" else "failed",
                "reason": f"{exc.reason}: {exc.message}"}
    except SceneError as exc:  # the mesh or memory refused before stepping
        record_failure(out, "refused", str(exc))
        return {"status": "failed", "reason": f"refused: {exc}"}
    return {"status": "completed", "reason": ""}


def previous_outcome(out: Path) -> dict | None:
    """{"status", "reason"} of a case that is finished for good (completed or failed), None
    if it is to be run or resumed."""
    fail = out / "sweep_failure.json"
    if fail.exists():
        f = json.loads(fail.read_text())
        return {"status": "failed", "reason": f"{f['reason']}: {f['message']}"}
    summ = out / "summary.json"
    if not summ.exists():
        return None
    s = json.loads(summ.read_text())
    if s.get("status") == "completed":
        return {"status": "completed", "reason": ""}
    if s.get("status") == "failed":
        e = s.get("error", {})
        return {"status": "failed", "reason": f"{e.get('reason', '?')}: {e.get('message', '')}"}
    return None


def record_failure(out: Path, reason: str, message: str) -> None:
    """Mark a case failed for good (a fault the run itself could not record)."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "sweep_failure.json", json.dumps({"reason": reason,
                                                         "message": message}))


def failure_row(out: Path, scene: dict, reason: str, message: str) -> dict:
    record_failure(out, reason, message)
    row = case_row(out, scene)
    row.update(status="failed", reason=f"{reason}: {message}")
    return row


def case_row(out: Path, scene: dict) -> dict[str, Any]:
    """A results row from a run directory and the case's scene (as given: before a shared
    shape replaces its initial shape; NaN where absent)."""
    nan = math.nan
    t, sh, m = scene["time"], scene["shape"], scene["model"]
    row: dict[str, Any] = {c: nan for c in ROW_COLUMNS}
    row.update(reduced_volume=sh["reduced_volume"], kind=sh["kind"], wall=m["wall"],
               h0=m["height"] if m["wall"] else nan, ca=m["ca"],
               perturbation=sh["perturbation"], level=sh["level"])
    row.update(case=out.name, status="", reason="", integrator=t["integrator"],
               operator=scene["model"]["operator"], dt=t["dt"],
               tol=t["tol"] if t["adaptive"] else nan, horizon=t["end"],
               relax_converged="")
    summ = out / "summary.json"
    if summ.exists():
        s = json.loads(summ.read_text())
        tt = s.get("transition_time")
        row.update(t_tr=nan if tt is None else float(tt), t_final=s.get("t_final", nan),
                   seconds=s.get("wall_seconds_total", s.get("wall_seconds", nan)),
                   nodes=s.get("nodes", nan))
    if (out / "diagnostics.csv").exists():
        d = read_diagnostics(out / "diagnostics.csv")
        if d["t"].size:
            row.update({k: float(d[k][-1]) for k in ("beta", "theta", "taylor_dxy", "height",
                                                     "lift_velocity")})
            row["reduced_volume_final"] = float(d["reduced_volume"][-1])
    return row
