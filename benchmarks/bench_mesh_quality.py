"""Mesh quality over long tank-treading runs, per smoothing spring (not a test).

The long tank-treading set-up of ``tests/test_validation_slow.py`` (prolate v = 0.635,
642 nodes, fem-p1-lumped, edge flips below 20°, adaptive SBDF2 with tol 1e-3, γ̇t = 40)
at Ca = 0.7, 2 and 10, near the wall (h0 = 1.1) and in free space, for each smoothing
(ε = ``length_equalisation``, ρ = ``length_repulsion``, the rate ``regularize``;
:mod:`vesifem.dynamics.regularize`). Each case is an ordinary run directory under
``--runs`` (resumed if interrupted, read back if finished), so the table can be rebuilt
without rerunning.

Writes benchmarks/output/mesh_quality.csv: per case the smallest angle and the largest
edge ratio over the rows (every 0.5 γ̇t), the median ratio, the fraction of rows with a
ratio above 5 (the issue's target), the area and reduced-volume drift, the last β and θ,
the edge flips, the GMRES iterations per output row (median, largest), the seconds of the
single-layer assembly and of the saddle solve (``timings_seconds``: bem, tension) and the
run's seconds; and the smallest angle and edge ratio of the initial mesh, before the
relaxation (the diagnostics start at the first output row), with ``[shape]
smoothing_passes`` (``--smoothing-passes``; the case names get ``-sm<passes>``).

Run: ``.venv/bin/python benchmarks/bench_mesh_quality.py [--runs runs/mesh-quality]
[--springs 0.7:1:3 0.7:1:2] [--ca 0.7 2 10] [--walls wall free] [--end 40]
[--operators fem-p1-lumped fem-p1] [--smoothing-passes 200] [--out mesh_quality.csv]
[--finished-only]``
(the table holds the cases of that call; a last call with every case reads the finished ones
back).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "output"


def scene_dict(ca: float, wall: bool, eps: float, rho: float, end: float,
               regularize: float = 2.0, operator: str = "fem-p1-lumped",
               smoothing: int = 0) -> dict:
    """The slow test's tank-treading scene with the spring (ε, ρ) and the smoothing rate
    ``regularize`` (``dt_max`` 0.25, lowered to the smoothing's limit 0.5/regularize), on the
    bending ``operator`` (the slow test's is fem-p1-lumped), the initial mesh smoothed by
    ``smoothing`` passes (``[shape] smoothing_passes``)."""
    return {"shape": {"kind": "prolate", "reduced_volume": 0.635, "level": 3,
                      "relax_time": 0.2, "relax_dt": 0.02, "smoothing_passes": smoothing},
            "model": {"operator": operator, "wall": wall, "height": 1.1, "ca": ca,
                      "area_relaxation": 10.0, "volume_correction": True,
                      "area_correction": True, "volume_constraint": True,
                      "regularize": regularize,
                      "flip_angle": 20.0, "length_equalisation": eps,
                      "length_repulsion": rho},
            "time": {"integrator": "semi-implicit-2", "adaptive": True, "tol": 1e-3,
                     "dt": 0.05, "dt_max": min(0.25, 0.5 / regularize), "end": end},
            "output": {"every": 0.5, "checkpoint_every": 2.0, "plots": False, "vtu": False}}


def case_name(ca: float, wall: bool, eps: float, rho: float, regularize: float,
              operator: str, smoothing: int = 0) -> str:
    return (f"{operator}-ca{ca:g}-{'wall' if wall else 'free'}-eps{eps:g}-rho{rho:g}"
            f"-reg{regularize:g}" + (f"-sm{smoothing}" if smoothing else ""))


def run_case(runs: Path, ca: float, wall: bool, eps: float, rho: float, end: float,
             regularize: float, operator: str = "fem-p1-lumped",
             run_missing: bool = True, smoothing: int = 0) -> dict | None:
    """Run, resume or read back one case; its row of the table (None: not finished and
    ``run_missing`` is False)."""
    from vesifem.dynamics.monitor import SimulationError, mesh_quality
    from vesifem.dynamics.outputs import read_diagnostics
    from vesifem.dynamics.prepare import initial_mesh
    from vesifem.dynamics.run import run
    from vesifem.dynamics.scene import Scene

    out = runs / case_name(ca, wall, eps, rho, regularize, operator, smoothing)
    summary = out / "summary.json"
    done = summary.exists() and json.loads(summary.read_text()).get("status") == "completed"
    if not done and not run_missing:
        print(f"not finished, left out: {out}", flush=True)
        return None
    if not done:
        scene = Scene.from_dict(scene_dict(ca, wall, eps, rho, end, regularize, operator,
                                           smoothing), name=out.name)
        try:
            run(scene, out=out, resume=(out / "checkpoint.npz").exists(), progress=False)
        except SimulationError as exc:  # a row with status "failed" (the reason in the log)
            print(f"{out.name}: {exc}", flush=True)
    mesh0 = initial_mesh(Scene.from_dict(scene_dict(ca, wall, eps, rho, end, regularize,
                                                    operator, smoothing)))
    angle0, ratio0 = mesh_quality(np.asarray(mesh0.points), np.asarray(mesh0.corners))
    s = json.loads(summary.read_text())
    d = read_diagnostics(out / "diagnostics.csv")
    if d["t"].size == 0:
        return dict(operator=operator, ca=ca, wall=wall, smoothing_passes=smoothing,
                    status=s["status"], t_final=0.0)
    ratio = d["edge_ratio"]
    return dict(operator=operator, ca=ca, wall=wall, length_equalisation=eps, length_repulsion=rho,
                regularize=regularize, smoothing_passes=smoothing,
                initial_min_angle_deg=angle0, initial_edge_ratio=ratio0,
                status=s["status"], t_final=float(d["t"][-1]),
                min_angle_deg=float(d["min_angle_deg"].min()),
                max_edge_ratio=float(ratio.max()), median_edge_ratio=float(np.median(ratio)),
                rows_above_5=float((ratio > 5).mean()),
                area_drift=float(np.abs(d["area_drift"]).max()),
                reduced_volume_drift=float(np.abs(d["reduced_volume"]
                                                  - d["reduced_volume"][0]).max()),
                beta=float(d["beta"][-1]), theta=float(d["theta"][-1]),
                edge_flips=s.get("edge_flips"),
                gmres_median=float(np.median(d["gmres_iterations"])),
                gmres_max=int(d["gmres_iterations"].max()),
                bem_seconds=s.get("timings_seconds", {}).get("bem"),
                tension_seconds=s.get("timings_seconds", {}).get("tension"),
                seconds=s.get("wall_seconds_total", s.get("wall_seconds")))


def main(runs: Path, springs: list[str], cas: list[float], end: float,
         walls: list[bool], operators: list[str] = ("fem-p1-lumped",),
         run_missing: bool = True, smoothing: int = 0,
         table: str = "mesh_quality.csv") -> None:
    rows = []
    for operator in operators:
        for spec in springs:
            eps, rho, regularize = (float(x) for x in spec.split(":"))
            for ca in cas:
                for wall in walls:
                    row = run_case(runs, ca, wall, eps, rho, end, regularize, operator,
                                   run_missing, smoothing)
                    if row is None:
                        continue
                    print(", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                    for k, v in row.items()), flush=True)
                    rows.append(row)
    OUT.mkdir(exist_ok=True)
    with open(OUT / table, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, default=Path("runs/mesh-quality"))
    ap.add_argument("--springs", nargs="+", default=["0.7:1:3"],
                    help="ε:ρ:rate triples (length_equalisation:length_repulsion:regularize)")
    ap.add_argument("--ca", nargs="+", type=float, default=[0.7, 2.0, 10.0])
    ap.add_argument("--end", type=float, default=40.0)
    ap.add_argument("--walls", nargs="+", choices=["wall", "free"], default=["wall", "free"])
    ap.add_argument("--operators", nargs="+", default=["fem-p1-lumped"],
                    help="bending operators (those that take edge flips and smoothing)")
    ap.add_argument("--finished-only", action="store_true",
                    help="tabulate the finished cases, run nothing")
    ap.add_argument("--smoothing-passes", type=int, default=0,
                    help="[shape] smoothing_passes of the initial mesh (0: as the slow test)")
    ap.add_argument("--out", default="mesh_quality.csv", help="table name in benchmarks/output")
    a = ap.parse_args()
    main(a.runs, a.springs, a.ca, a.end, [w == "wall" for w in a.walls], a.operators,
         not a.finished_only, a.smoothing_passes, a.out)
