"""Where a long Loop shear run breaks: the control ring's tangent plane (not a test).

The demo scene (v = 0.635, Ca = 2, wall at h0 = 1.1, 642 control points) with
``operator = "loop"``, fixed γ̇Δt = 0.05, ``regularize = 2`` and
``tangential_motion = --tangential-motion`` (1 by default: the circulation removed, so that
the extraordinary vertices stay where they are), a frame at every step. The run is an
ordinary run directory under ``--runs`` (resumed if interrupted; a finished or failed one is
read back). From each frame (limit vertices and their bending force) it tabulates, with the
control points refitted (:meth:`LoopOperator.control_net`):

* the largest force and the vertex and valence it sits at;
* the tangent aspect (:func:`vesifem.loop.tangent_aspect`: the condition of Loop's limit
  tangents at a vertex, from its control ring; ∞ = no tangent plane) of the control ring and
  of the limit vertices' ring at the valence-5 vertex where the control ring departs most
  from the limit ring (the largest ratio of the two), that vertex's force, the largest ratio
  over the other valence-5 vertices, and the largest control aspect over the valence-5 and
  the valence-6 vertices;
* the smallest angle of the control net and of the limit vertices.

Writes benchmarks/output/loop_long_run.csv (or ``--out``).

Run: ``.venv/bin/python benchmarks/bench_loop_long_run.py [--runs runs/loop-long]
[--end 9.5] [--tangential-motion 1] [--out loop_long_run.csv]`` (about 10 min on 2 cores).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "output"
DEMO = Path(__file__).parents[1] / "demos" / "scenes" / "demo.toml"


def scene_dict(end: float, tangential_motion: float) -> dict:
    """The demo scene on Loop's elements at a fixed step, a frame at every step."""
    from vesifem.dynamics.scene import Scene

    d = Scene.from_toml(DEMO).to_dict()
    d["model"].update(operator="loop", tangential_motion=tangential_motion)
    d["time"].update(adaptive=False, dt=0.05, end=end)
    d["output"].update(every=0.05, checkpoint_every=0.5, plots=False, vtu=True)
    return d


def run_case(out: Path, end: float, tangential_motion: float) -> str:
    """Run or resume the case unless it ended; its status."""
    from vesifem.dynamics.monitor import SimulationError
    from vesifem.dynamics.run import run
    from vesifem.dynamics.scene import Scene

    summary = out / "summary.json"
    status = json.loads(summary.read_text()).get("status") if summary.exists() else None
    if status in ("completed", "failed"):
        return status
    scene = Scene.from_dict(scene_dict(end, tangential_motion), name=out.name)
    try:
        run(scene, out=out, resume=(out / "checkpoint.npz").exists(), progress=False)
    except SimulationError as exc:
        print(f"{out.name}: {exc}", flush=True)
    return json.loads(summary.read_text())["status"]


def frame_rows(out: Path) -> list[dict]:
    """One row per frame of the run directory ``out``."""
    import vesifem
    from vesifem.dynamics.monitor import mesh_quality
    from vesifem.io.meshio_io import read_mesh
    from vesifem.loop import tangent_aspect

    files = json.loads((out / "vesicle.vtu.series").read_text())["files"]
    mesh, _ = read_mesh(out / files[0]["name"])
    T = np.asarray(mesh.triangles)
    op = vesifem.make_operator("loop", mesh)
    valence = np.asarray(mesh.topology.valence)
    five, six = np.flatnonzero(valence == 5), np.flatnonzero(valence == 6)
    rows = []
    for f in files:
        m, data = read_mesh(out / f["name"])
        P = np.asarray(m.points)
        X = op.control_net(P)
        force = np.linalg.norm(data["bending_force"], axis=1)
        control, limit = tangent_aspect(X, T), tangent_aspect(P, T)
        ratio = control[five] / limit[five]
        worst = int(np.argmax(ratio))
        v = int(five[worst])
        k = int(np.argmax(force))
        rows.append(dict(t=float(f["time"]), force_max=float(force[k]), force_node=k,
                         force_valence=int(valence[k]), v5_node=v,
                         v5_control_aspect=float(control[v]),
                         v5_limit_aspect=float(limit[v]), v5_force=float(force[v]),
                         v5_others_ratio_max=float(np.delete(ratio, worst).max()),
                         v5_control_aspect_max=float(control[five].max()),
                         v6_control_aspect_max=float(control[six].max()),
                         control_min_angle_deg=mesh_quality(X, T)[0],
                         limit_min_angle_deg=mesh_quality(P, T)[0]))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, default=Path("runs/loop-long"))
    ap.add_argument("--end", type=float, default=9.5)
    ap.add_argument("--tangential-motion", type=float, default=1.0)
    ap.add_argument("--out", default="loop_long_run.csv")
    a = ap.parse_args()
    out = a.runs / f"loop-lambda{a.tangential_motion:g}"
    status = run_case(out, a.end, a.tangential_motion)
    rows = frame_rows(out)
    OUT.mkdir(exist_ok=True)
    with open(OUT / a.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    last = rows[-1]
    print(f"{status} at t = {last['t']:.3f}; " + ", ".join(
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in last.items()))


if __name__ == "__main__":
    main()
