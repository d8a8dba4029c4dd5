"""The near-field preconditioner's sparse system in three equivalent forms (not a test).

For a lumped (diagonal) mass matrix the extended system of
:func:`vesifem.dynamics.semi_implicit.near_field_lu` can drop its auxiliary unknowns exactly:

* ``9N``: (v, s, w, γ), w = M⁻¹K v and s = M⁻¹(dt κ K w + Dᵀγ) as unknowns (the form of
  consistent mass matrices);
* ``6N``: (v, s, γ), w eliminated (H = K M⁻¹K in the s rows: ``near_field()``, a lumped
  M's form below :data:`~vesifem.dynamics.semi_implicit.NEAR_FIELD_ELIMINATE_S_MIN` nodes);
* ``3N``: (v, γ), s eliminated too: (L + dt κ G_n M⁻¹H) v + G_n M⁻¹Dᵀγ = r_1, D v = r_2,
  with the wider sparsity of G_n K M⁻¹K (``near_field(eliminate_s=True)``, from there on).

On the paper's initial system (oblate v = 0.635 at h0 = 1.1, wall shear Ca = 2,
fem-p1-lumped, dt = 0.025) each form is factorised by :func:`vesifem.linalg.sparse_lu`
(MUMPS) in one process, one after the other: unknowns, non-zeros, factorisation seconds,
the median of 7 solves, and the (v, γ) part's largest difference from the 9N form's
(relative).

Writes benchmarks/output/bench_near_field.csv.

Run: ``.venv/bin/python benchmarks/bench_near_field.py [--levels 3 4]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

OUT = Path(__file__).parent / "output"


def forms(system) -> dict[str, sp.csr_matrix]:
    """The three forms (module docstring) of a lumped system's near-field matrix: the 9N
    one built here (the package builds it for consistent mass matrices only), the others
    as :meth:`~vesifem.dynamics.semi_implicit.SaddleSystem.near_field` does."""
    S = system
    n3, nc = 3 * S.n, S.D.shape[0]
    I3 = sp.eye(3, format="csr")
    M3 = sp.kron(S.mass.M, I3, format="csr")
    K3 = sp.kron(S.K, I3, format="csr")
    return {
        "9N": sp.bmat([[S.L3, S.G.near_matrix(), None, sp.csr_matrix((n3, nc))],
                       [None, M3, -S.dt_kappa * K3, -S.DT], [-K3, None, M3, None],
                       [S.D, None, None, sp.csr_matrix((nc, nc))]], format="csr"),
        "6N": sp.csr_matrix(S.near_field()),
        "3N": sp.csr_matrix(S.near_field(eliminate_s=True)),
    }


def level_rows(level: int) -> list[dict]:
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_backends import _shape

    from vesifem.bem import BemOptions
    from vesifem.dynamics.model import VesicleModel
    from vesifem.linalg import sparse_lu
    from vesifem.operators import make_operator

    mesh, P = _shape(level)
    op = make_operator("fem-p1-lumped", mesh)
    model = VesicleModel(op, wall=True, shear_rate=2.0, area_relaxation=10.0,
                         volume_constraint=True, bem_options=BemOptions(backend="auto"))
    S = model.saddle_system(P, 0.025)
    n3, nc = 3 * S.n, S.D.shape[0]
    r = np.random.default_rng(0).normal(size=n3 + nc)
    rows, ref = [], None
    for name, A in forms(S).items():
        rhs = np.zeros(A.shape[0])
        rhs[:n3], rhs[A.shape[0] - nc:] = r[:n3], r[n3:]
        t0 = time.perf_counter()
        lu = sparse_lu(A)
        factorise = time.perf_counter() - t0
        times = []
        for _ in range(7):
            t0 = time.perf_counter()
            z = lu(rhs)
            times.append(time.perf_counter() - t0)
        vg = np.concatenate([z[:n3], z[A.shape[0] - nc:]])
        ref = vg if ref is None else ref
        rows.append(dict(nodes=S.n, form=name, unknowns=A.shape[0], nonzeros=A.nnz,
                         factorise_s=factorise, solve_ms=1e3 * float(np.median(times)),
                         difference=float(np.abs(vg - ref).max() / np.abs(ref).max())))
        print(rows[-1], flush=True)
    return rows


def main(levels: list[int]) -> None:
    import numba

    from vesifem.io.tables import write_csv

    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    for level in levels:
        rows += [dict(r, threads=numba.get_num_threads()) for r in level_rows(level)]
        write_csv(OUT / "bench_near_field.csv", rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 4])
    main(ap.parse_args().levels)
