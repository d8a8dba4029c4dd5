"""The flat triangles' singular rule, old (8 × 8 Duffy points) against new
(``BemOptions.n_duffy_flat_radial``), alternated in one process (not a test).

The dense matrix of the step benchmark's wall-scene mesh (``bench_backends._shape``) at 642
and 2562 nodes, wall and free space, each variant built ``repeats`` times in alternation into
a reused float32 buffer; medians, minima and the kernel evaluations per rule.

Run: ``OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_singular_rule.py``;
writes ``benchmarks/output/bench_singular_rule_1221.csv``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_backends as bb

from vesifem.bem import BemSurface
from vesifem.bem.single_layer import BemOptions
from vesifem.io.tables import write_csv

OUT = Path(__file__).parent / "output" / "bench_singular_rule_1221.csv"


def main() -> list[dict]:
    rows = []
    for level, reps in ((3, 15), (4, 7)):
        mesh, P = bb._shape(level)
        surf = BemSurface.from_mesh(mesh)
        for wall in (True, False):
            opts = {"8x8": BemOptions(n_duffy_flat_radial=None), "flat radial": BemOptions()}
            buf = np.empty(surf.single_layer(P, wall, 1.0, opts["8x8"]).shape, dtype=np.float32)
            t: dict[str, list[float]] = {k: [] for k in opts}
            ev = {}
            for _ in range(reps):
                for k, o in opts.items():
                    S = surf.single_layer(P, wall, 1.0, o)
                    t0 = time.perf_counter()
                    S.matrix(buf)
                    t[k].append(time.perf_counter() - t0)
                    ev[k] = S.kernel_evaluations.tolist()
            for k in opts:
                rows.append(dict(nodes=P.shape[0], wall=wall, rule=k,
                                 matrix_s_median=float(np.median(t[k])),
                                 matrix_s_min=float(np.min(t[k])), repeats=reps, far=ev[k][0],
                                 mid=ev[k][1], adaptive=ev[k][2], singular=ev[k][3]))
                print(rows[-1], flush=True)
    write_csv(OUT, rows)
    return rows


if __name__ == "__main__":
    main()
