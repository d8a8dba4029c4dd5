"""Single-layer backends: work-precision and seconds per semi-implicit step (not a test).

Two tables, each configuration in its own subprocess so that its peak RSS is its own:

* ``apply``: for each backend and mesh (642 ... 40962 nodes), the set-up seconds (assembly,
  near-field quadrature and correction), the seconds per apply (median of 3), the velocity
  error max|u - u_dense| / max|u_dense| against the dense full quadrature (applied
  matrix-free where its matrix would not fit; not at 40962 nodes, where that reference alone
  takes hours) and the peak RSS;
* ``steps``: the paper's set-up (oblate v = 0.635 at h0 = 1.1, wall shear Ca = 2,
  fem-p1-lumped, semi-implicit dt = 0.025, one thread as a sweep worker, or ``--threads``)
  for ``--steps`` steps with ``backend = "auto"``, all set-up (operator, first JIT-cache loads
  excluded by a warm-up process) amortised: s/step, GMRES iterations per step,
  factorisations, peak RSS. With ``--warm-up-steps K`` each case's process first runs K
  steps of the same case (``warm_up_s``: numba's cached kernels loaded from disk, DOLFINx's
  forms, BLAS and numba threads started), so that s/step is a sweep worker's second and
  later run; without, its first.

Also the kernel throughput on one thread (Blake evaluations/s of the scalar function, of the
vectorised block kernel, of the point-sum kernel matrix and of the whole dense quadrature at
2562 nodes) against a numpy matmul's Gflop/s measured in the same process.

Writes benchmarks/output/bench_backends_apply.csv, bench_backends_steps.csv and
bench_backends_throughput.csv.

Run: ``.venv/bin/python benchmarks/bench_backends.py [--levels 3 4 5 6] [--steps 20]
[--step-levels 3 4 5] [--compare-levels 3 4] [--tables apply steps throughput]
[--near-ratios element 1.5] [--steps-out NAME.csv] [--coarse-modes 0 36]
[--warm-up-steps 2]``
(``--compare-levels``: step cases also run with each preconditioner forced, the dense LU
and the sparse near-field LU, to place ``DENSE_LU_MAX``; ``--near-ratios``: each step case
with each adaptive-quadrature radius, ``element`` being the element's default;
``--coarse-modes``: the near-field LU's cases with each number of coarse modes of
:class:`vesifem.dynamics.semi_implicit.CoarseCorrected`, 0 for the near-field LU alone).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "output"


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _shape(level: int):
    from vesifem.dynamics.prepare import spheroid_mesh

    mesh = spheroid_mesh(0.635, "oblate", level, 1)
    P = np.asarray(mesh.points).copy()
    P[:, 1] += 1.1 - P[:, 1].mean()
    return mesh, P


def apply_case(level: int, backend: str) -> dict:
    from dataclasses import replace

    from vesifem.bem import BemOptions, BemSurface
    from vesifem.bem.backends import kernel_fits, make_single_layer

    mesh, P = _shape(level)
    n = P.shape[0]
    f = np.sin(2 * P[:, [1, 2, 0]]) + 0.3
    opts = BemOptions(backend=backend)
    surf = BemSurface.from_mesh(mesh)
    t0 = time.perf_counter()
    S = make_single_layer(surf, P, True, 1.0, opts)
    setup = time.perf_counter() - t0
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        u = S.apply(f)
        times.append(time.perf_counter() - t0)
    row = dict(backend=backend, nodes=n, setup_s=setup, apply_s=float(np.median(times)),
               memory_gb=S.memory_bytes / 2**30, error=float("nan"),
               setup_parts=" ".join(f"{k}={v:.3f}" for k, v in S.timings.items()))
    if backend == "dense":
        row["error"] = 0.0
    elif n <= 10242:
        ref_opts = replace(opts, backend="dense")
        if kernel_fits(n, ref_opts):
            uref = make_single_layer(surf, P, True, 1.0, ref_opts).apply(f)
        else:  # the full quadrature, matrix-free
            uref = surf.single_layer(P, True, 1.0, ref_opts).apply(f)
        row["error"] = float(np.abs(u - uref).max() / np.abs(uref).max())
    row["peak_rss_gb"] = _peak_rss_gb()
    return row


def step_case(level: int, steps: int, preconditioner: str = "auto",
              near_ratio: str = "element", coarse_modes: int | None = None,
              warm_up_steps: int = 0) -> dict:
    warm_up_s = 0.0
    if warm_up_steps > 0:
        t0 = time.perf_counter()
        step_case(level, warm_up_steps, preconditioner, near_ratio, coarse_modes)
        warm_up_s = time.perf_counter() - t0
    from vesifem.bem import BemOptions
    from vesifem.dynamics.model import DENSE_LU_MAX, VesicleModel
    from vesifem.dynamics.semi_implicit import COARSE_VELOCITY_MODES

    if coarse_modes is None:
        coarse_modes = COARSE_VELOCITY_MODES
    from vesifem.operators import make_operator

    t_start = time.perf_counter()
    mesh, P = _shape(level)
    op = make_operator("fem-p1-lumped", mesh)
    model = VesicleModel(op, wall=True, shear_rate=2.0, area_relaxation=10.0,
                         volume_constraint=True,
                         bem_options=BemOptions(backend="auto", near_ratio=_ratio(near_ratio)),
                         dense_lu_max={"auto": DENSE_LU_MAX, "near": 0,
                                       "dense": 10**9}[preconditioner],
                         coarse_modes=coarse_modes)
    X = P.copy()
    its, bem, tension = [], [], []
    dt = 0.025
    for _ in range(steps):
        vf = model.solve_semi_implicit(X, dt)
        X = X + dt * vf.velocity
        its.append(vf.gmres_iterations)
        bem.append(vf.timings["bem"])
        tension.append(vf.timings["tension"])
    total = time.perf_counter() - t_start
    from vesifem.bem.backends import resolve_backend

    dense_lu = P.shape[0] <= model.dense_lu_max  # (where the backend stores G)
    import numba

    return dict(nodes=P.shape[0], threads=numba.get_num_threads(),
                backend=resolve_backend(P.shape[0], model.bem_options),
                preconditioner="dense LU" if dense_lu else "near-field LU",
                coarse_modes=0 if dense_lu else coarse_modes,
                near_ratio=near_ratio, steps=steps,
                s_per_step=total / steps, bem_s=float(np.median(bem)),
                solve_s=float(np.median(tension)), gmres_median=float(np.median(its)),
                gmres_max=int(max(its)), factorisations=model.preconditioner.factorisations,
                peak_rss_gb=_peak_rss_gb(), warm_up_steps=warm_up_steps, warm_up_s=warm_up_s)


def throughput() -> dict:
    """One thread (run in a subprocess with the BLAS and numba pools at 1): Blake evaluations/s
    of the scalar function (the near-field rules' kernel), of the vectorised block kernel (the
    far-field rule's), of the point-sum kernel matrix (the block kernel plus its stores) and
    of the whole dense quadrature at 2562 nodes; and a numpy matmul's Gflop/s."""
    import numba

    from vesifem.bem import BemOptions, BemSurface
    from vesifem.bem.green import BLAKE, blake, green_block
    from vesifem.bem.point_sum import kernel_matrix

    numba.set_num_threads(1)
    rng = np.random.default_rng(0)
    n = 2562
    y = rng.normal(size=(n, 3))
    y[:, 1] = np.abs(y[:, 1]) + 0.5
    out = np.empty((3 * n, 3 * n))

    def median_time(fn, repeats=3):
        fn()  # warm-up: JIT cache load, page faults
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
        return float(np.median(t))

    @numba.njit
    def scalar_loop(y, m):  # the scalar function, as the near-field rules call it
        G = np.empty((3, 3))
        s = 0.0
        for i in range(m):
            x = y[i % y.shape[0]] + 0.25
            for j in range(y.shape[0]):
                blake(x, y[j], G)
                s += G[0, 0]
        return s

    scalar = n * n / median_time(lambda: scalar_loop(y, n))
    matrix = n * n / median_time(
        lambda: kernel_matrix(BLAKE, y, y, np.ones(n), True, 1.0, out))

    @numba.njit
    def blocks(y, m):  # as the quadrature loop calls it: chunks of 384 sources, numba arrays
        n = y.shape[0]
        P = np.ones((4, n))
        P[:3] = y.T
        g = np.empty((9, 384))
        for i in range(m):
            x = y[i % n] + 0.25
            for k0 in range(0, n, 384):
                green_block(BLAKE, x, P, k0, min(n, k0 + 384), g, 0)

    block = 2 * n * n / median_time(lambda: blocks(y, 2 * n))
    mesh, X = _shape(4)
    layer = BemSurface.from_mesh(mesh).single_layer(X, True, 1.0, BemOptions())
    G = np.zeros(layer.shape)
    assembly = median_time(lambda: layer.matrix(out=G))
    evals = int(layer.kernel_evaluations.sum())
    a = rng.normal(size=(2000, 2000))
    mm = 2 * 2000**3 / median_time(lambda: a @ a) / 1e9
    # Blake: 2 Stokeslets, the image doublet and the 9 stores, counted as 110 flops
    return dict(threads=1, scalar_kernel_evals_per_s=scalar, block_kernel_evals_per_s=block,
                point_sum_matrix_evals_per_s=matrix,
                block_kernel_gflops=110 * block / 1e9, dense_assembly_2562_s=assembly,
                dense_assembly_evals=evals, dense_assembly_evals_per_s=evals / assembly,
                matmul_gflops=mm)


def _sub(args: list[str], threads: int | None = None) -> dict | None:
    env = dict(os.environ)
    if threads is not None:
        n = str(threads)
        env.update(OMP_NUM_THREADS=n, OPENBLAS_NUM_THREADS=n, NUMBA_NUM_THREADS=n)
    r = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True,
                       env=env)
    if r.returncode != 0:
        print(r.stderr[-2000:])
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


def _ratio(near_ratio: str) -> float | None:
    """``--near-ratios`` value -> BemOptions.near_ratio ("element": the element's own)."""
    return None if near_ratio == "element" else float(near_ratio)


def main(levels, steps, step_levels, tables, compare_levels, near_ratios=("element",),
         steps_out="bench_backends_steps.csv", threads=1, coarse_modes=(None,),
         warm_up_steps=0):
    from vesifem.bem.backends import fmm_available
    from vesifem.io.tables import write_csv

    OUT.mkdir(parents=True, exist_ok=True)
    apply_rows = []
    for level in levels if "apply" in tables else []:
        n = 10 * 4**level + 2
        backends = ["dense", "corrected"] if n <= 10242 else ["corrected"]
        if fmm_available():
            backends.append("fmm")
        if n > 10242:
            backends = ["fmm"] if fmm_available() else []
        for b in backends:
            row = _sub(["--apply", str(level), b])
            if row:
                apply_rows.append(row)
                print(json.dumps(row))
                write_csv(OUT / "bench_backends_apply.csv", apply_rows)
    step_rows = []
    runs = [(lv, "auto") for lv in step_levels] + \
        [(lv, pre) for lv in compare_levels for pre in ("dense", "near")]
    for level, pre in runs if "steps" in tables else []:
        for ratio in near_ratios:
            for modes in coarse_modes if pre != "dense" else (None,):
                row = _sub(["--step", str(level), str(steps), pre, ratio,
                            "default" if modes is None else str(modes),
                            str(warm_up_steps)], threads=threads)
                if row:
                    step_rows.append(row)
                    print(json.dumps(row))
                    write_csv(OUT / steps_out, step_rows)
    if "throughput" not in tables:
        return
    tp = _sub(["--throughput"], threads=1)
    print(json.dumps(tp))
    write_csv(OUT / "bench_backends_throughput.csv", [tp])


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--apply":
        print(json.dumps(apply_case(int(sys.argv[2]), sys.argv[3])))
    elif len(sys.argv) > 1 and sys.argv[1] == "--throughput":
        print(json.dumps(throughput()))
    elif len(sys.argv) > 1 and sys.argv[1] == "--step":
        print(json.dumps(step_case(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4],
                                   sys.argv[5],
                                   None if sys.argv[6] == "default" else int(sys.argv[6]),
                                   int(sys.argv[7]))))
    else:
        ap = argparse.ArgumentParser(description=__doc__)
        ap.add_argument("--levels", type=int, nargs="+", default=[3, 4, 5, 6])
        ap.add_argument("--step-levels", type=int, nargs="+", default=[3, 4, 5])
        ap.add_argument("--steps", type=int, default=20)
        ap.add_argument("--compare-levels", type=int, nargs="*", default=[3, 4],
                        help="step levels also run with each preconditioner forced (the "
                        "dense LU, the near-field LU)")
        ap.add_argument("--tables", nargs="+", default=["apply", "steps", "throughput"],
                        choices=["apply", "steps", "throughput"])
        ap.add_argument("--near-ratios", nargs="+", default=["element"],
                        help="step cases run with each adaptive-quadrature radius "
                        "(BemOptions.near_ratio; 'element': the element's own default)")
        ap.add_argument("--steps-out", default="bench_backends_steps.csv",
                        help="file name of the steps table in benchmarks/output")
        ap.add_argument("--threads", type=int, default=1,
                        help="threads of the step cases (numba, BLAS; 1: as a sweep worker)")
        ap.add_argument("--coarse-modes", type=int, nargs="+", default=None,
                        help="step cases with the near-field LU run with each number of "
                        "coarse modes (0: the near-field LU alone; default: the model's)")
        ap.add_argument("--warm-up-steps", type=int, default=0,
                        help="steps of the same case run first in each case's process "
                        "(0: the timed run is the process's first)")
        a = ap.parse_args()
        main(a.levels, a.steps, a.step_levels, a.tables, a.compare_levels,
             a.near_ratios, a.steps_out, a.threads,
             tuple(a.coarse_modes) if a.coarse_modes else (None,), a.warm_up_steps)
