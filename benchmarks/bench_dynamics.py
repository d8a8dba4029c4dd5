"""Wall time per time step of each integrator (not a test), wall on, at 642 and 2562 nodes,
and how it splits between bending, single-layer assembly, tension solve and I/O.

Each configuration runs ``--steps`` steps of the paper's set-up (relaxed oblate v = 0.635 at
h0 = 1.1, Ca = 2) through ``vesifem.run`` with an output row and VTU frame every step; the
median over the steps after the first (the first carries JIT/cache loads and, for the
semi-implicit scheme, the dense factorisation of its preconditioner, reported separately) is
printed. Writes benchmarks/output/bench_dynamics.csv.

Run: ``.venv/bin/python benchmarks/bench_dynamics.py [--levels 3 4] [--steps 5]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from vesifem.dynamics.integrators import INTEGRATORS
from vesifem.dynamics.run import SimulationError, read_diagnostics, run
from vesifem.dynamics.scene import Scene
from vesifem.io.tables import write_csv

# simulation-time steps below each scheme's stability limit at 642 nodes (demo_stability);
# the trapezoidal fixed-point iteration needs a step well inside the explicit limit to contract.
# The explicit limits scale like h³, so they shrink 8x per finer level (EXPLICIT_SCALING).
EXPLICIT_SCALING = 8.0
DT = {"euler": 1e-4, "rk2": 1e-4, "trapezoidal": 3e-5, "semi-implicit": 0.025}


def main(levels=(3, 4), steps=5, operators=("fem-p1-lumped", "loop"),
         out=Path("benchmarks/output")):
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    print(f"{'operator':>14s} {'nodes':>6s} {'integrator':>14s} {'step s':>8s} {'first s':>8s} "
          f"{'bending':>8s} {'bem':>8s} {'tension':>8s} {'io':>8s}")
    for op in operators:
        for level in levels:
            for integ in INTEGRATORS:
                dt = DT[integ] * 2.0  # reported units at Ca = 2
                if integ != "semi-implicit":
                    dt /= EXPLICIT_SCALING ** (level - 3)
                s = Scene.from_dict({
                    "shape": {"kind": "oblate", "reduced_volume": 0.635, "level": level},
                    "model": {"operator": op, "wall": True, "height": 1.1, "ca": 2.0},
                    "time": {"integrator": integ, "dt": dt, "end": dt * (steps + 1)},
                    "output": {"every": dt, "checkpoint_every": 100 * dt, "plots": False}},
                    name="bench")
                with tempfile.TemporaryDirectory() as tmp:
                    try:
                        run(s, out=tmp, progress=False)
                    except SimulationError as exc:
                        print(f"{op:>14s} {10 * 4**level + 2:6d} {integ:>14s} failed: {exc}")
                        continue
                    d = read_diagnostics(Path(tmp) / "diagnostics.csv")
                med = {k: float(np.median(d[k][1:])) for k in
                       ("step_seconds", "bending_s", "bem_s", "tension_s", "io_s")}
                r = dict(operator=op, nodes=10 * 4**level + 2, integrator=integ,
                         step_s=med["step_seconds"], first_step_s=float(d["step_seconds"][0]),
                         bending_s=med["bending_s"], bem_s=med["bem_s"],
                         tension_s=med["tension_s"], io_s=med["io_s"])
                rows.append(r)
                print(f"{op:>14s} {r['nodes']:6d} {integ:>14s} {r['step_s']:8.2f} "
                      f"{r['first_step_s']:8.2f} {r['bending_s']:8.3f} {r['bem_s']:8.3f} "
                      f"{r['tension_s']:8.3f} {r['io_s']:8.3f}")
    write_csv(out / "bench_dynamics.csv", rows)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 4])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--operators", nargs="+", default=["fem-p1-lumped", "loop"])
    a = ap.parse_args()
    main(tuple(a.levels), a.steps, tuple(a.operators))
