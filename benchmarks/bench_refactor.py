"""Refactorisation policies of the semi-implicit saddle solve (not a test).

The paper's set-up (oblate v = 0.635 at h0 = 1.1, wall shear Ca = 2, fem-p1-lumped,
semi-implicit, fixed dt), ``--steps`` steps per case, each case in its own subprocess on one
thread (as a sweep worker runs), with two policies of
:class:`vesifem.dynamics.semi_implicit.LaggedFactorisation`:

* ``rent-or-buy``: the default, retire a factorisation once its GMRES iterations add up to
  the price of a new one (:func:`~vesifem.dynamics.semi_implicit.factorisation_cost`);
* ``fixed``: the policy before it, retire after 20 uses or after one solve of more than 8
  iterations.

Writes benchmarks/output/bench_refactor.csv: s/step (everything after the operator set-up),
solve and factorisation seconds, GMRES iterations, factorisations.

With ``--prices``: the price of one factorisation in GMRES iterations for each factoriser
(:func:`~vesifem.dynamics.semi_implicit.dense_lu` where the backend stores G and the system
has at most 11000 unknowns, :func:`~vesifem.dynamics.semi_implicit.near_field_lu`, and the
near-field LU with its coarse correction,
:class:`~vesifem.dynamics.semi_implicit.CoarseCorrected`), measured
on the initial system of each level, written to benchmarks/output/bench_refactor_prices.csv
(the data of :func:`~vesifem.dynamics.semi_implicit.near_field_cost`).

Run: ``.venv/bin/python benchmarks/bench_refactor.py [--levels 3 4] [--steps 20]`` and
``... --prices --levels 2 3 4 5 [--prices-out NAME.csv]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "output"
POLICIES = ("rent-or-buy", "fixed")


def case(level: int, steps: int, policy: str, dt: float) -> dict:
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_backends import _shape

    from vesifem.bem import BemOptions
    from vesifem.dynamics import semi_implicit as si
    from vesifem.dynamics.model import VesicleModel
    from vesifem.operators import make_operator

    mesh, P = _shape(level)
    op = make_operator("fem-p1-lumped", mesh)
    model = VesicleModel(op, wall=True, shear_rate=2.0, area_relaxation=10.0,
                         volume_constraint=True, bem_options=BemOptions(backend="auto"))
    pre = model.preconditioner
    if policy == "fixed":
        pre = si.LaggedFactorisation(refactor_every=20, max_iterations=8,
                                     cost=lambda size: float("inf"), factorise=pre.factorise)
        model.preconditioner = pre
    factorise = pre.factorise
    spent = []

    def timed(system):
        t0 = time.perf_counter()
        solve = factorise(system)
        spent.append(time.perf_counter() - t0)
        return solve

    pre.factorise = timed
    X = P.copy()
    its, solve = [], []
    t_start = time.perf_counter()
    for _ in range(steps):
        vf = model.solve_semi_implicit(X, dt)
        X = X + dt * vf.velocity
        its.append(vf.gmres_iterations)
        solve.append(vf.timings["tension"])
    total = time.perf_counter() - t_start
    return dict(nodes=P.shape[0], policy=policy, dt=dt, steps=steps, s_per_step=total / steps,
                solve_s_per_step=float(np.sum(solve)) / steps,
                factorise_s_median=float(np.median(spent)), factorisations=len(spent),
                gmres_median=float(np.median(its)), gmres_max=int(max(its)),
                gmres_total=int(sum(its)))


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def price_case(level: int, dt: float) -> dict:
    """The price of one factorisation in GMRES iterations, for each factoriser, on the
    system of the paper's set-up at its initial geometry: the median seconds of a
    factorisation (3, one where it takes over 5 s) over the median seconds of an iteration
    (one preconditioner solve and one matvec of the system, 10), with the ``auto``
    single-layer backend of that size."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_backends import _shape

    from vesifem.bem import BemOptions
    from vesifem.bem.backends import resolve_backend
    from vesifem.dynamics import semi_implicit as si
    from vesifem.dynamics.model import VesicleModel
    from vesifem.operators import make_operator

    mesh, P = _shape(level)
    op = make_operator("fem-p1-lumped", mesh)
    model = VesicleModel(op, wall=True, shear_rate=2.0, area_relaxation=10.0,
                         volume_constraint=True, bem_options=BemOptions(backend="auto"))
    system = model.saddle_system(P, dt)
    z = np.random.default_rng(0).standard_normal(system.size)
    row = dict(nodes=P.shape[0], size=system.size,
               backend=resolve_backend(P.shape[0], model.bem_options),
               matvec_s=_median_seconds(lambda: system.matvec(z), 10))
    factorisers = {"near_field_lu": si.near_field_lu,
                   "coarse_corrected": si.CoarseCorrected(si.near_field_lu, op.tension_nodes)}
    if system.G.stores_matrix and system.size <= 11000:
        factorisers["dense_lu"] = si.dense_lu
    for name, factorise in factorisers.items():
        t0 = time.perf_counter()
        solve = factorise(system)
        first = time.perf_counter() - t0
        seconds = first if first > 5.0 else \
            float(np.median([first, *(_median_seconds(lambda: factorise(system), 1)
                                      for _ in range(2))]))
        psolve = _median_seconds(lambda: solve(z), 10)
        row[f"{name}_s"] = seconds
        row[f"{name}_solve_s"] = psolve
        row[f"{name}_price"] = seconds / (psolve + row["matvec_s"])
    return row


def _rows(cases: list[list[str]], table: str) -> None:
    """Run each case (its ``sys.argv`` tail) in a subprocess on one thread; write the rows
    to benchmarks/output/``table`` as they come."""
    from vesifem.io.tables import write_csv

    OUT.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    rows = []
    for args in cases:
        r = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True,
                           env=env)
        if r.returncode != 0:
            print(r.stderr[-2000:])
            continue
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
        write_csv(OUT / table, rows)


def prices(levels, dt, table="bench_refactor_prices.csv"):
    _rows([["--price", str(level), str(dt)] for level in levels], table)


def main(levels, steps, dt):
    _rows([["--case", str(level), str(steps), policy, str(dt)]
           for level in levels for policy in POLICIES], "bench_refactor.csv")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--case":
        print(json.dumps(case(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4],
                              float(sys.argv[5]))))
    elif len(sys.argv) > 1 and sys.argv[1] == "--price":
        print(json.dumps(price_case(int(sys.argv[2]), float(sys.argv[3]))))
    else:
        ap = argparse.ArgumentParser(description=__doc__)
        ap.add_argument("--levels", type=int, nargs="+", default=[3, 4])
        ap.add_argument("--steps", type=int, default=20)
        ap.add_argument("--dt", type=float, default=0.025)
        ap.add_argument("--prices", action="store_true",
                        help="the factorisation price table instead of the policy table")
        ap.add_argument("--prices-out", default="bench_refactor_prices.csv",
                        help="file name of the price table in benchmarks/output")
        a = ap.parse_args()
        if a.prices:
            prices(a.levels, a.dt, a.prices_out)
        else:
            main(a.levels, a.steps, a.dt)
