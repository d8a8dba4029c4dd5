"""Cost and accuracy of the single-layer quadrature rules (not a test).

The dense assembly chooses a rule per (target, element) pair by the distance in element
diameters (:mod:`vesifem.bem.quadrature`): adaptive subdivision below ``near_ratio``, the
7-point rule up to ``far_ratio``, the 3-point rule beyond, Duffy with ``n_duffy``² points per
sub-triangle at the target's own elements (on flat triangles ``n_duffy_flat_radial`` radial
points where the wall image is far). This benchmark measures, for a few choices of
those options, the assembly time (median of ``--repeat``, reused buffer, JIT excluded), the
kernel evaluations per rule, and the error of the operator against a refined reference
(near_ratio 3, far_ratio 8, degree-8 near and intermediate rules, degree-5 far rule, 12 × 12
Duffy points): relative L2 and max of S f for a smooth density f (sin x + z, cos y, xz), on the
spheroids of v = 0.635 with their lowest point 0.1 above the wall (structured meshes, the
shipped scenes' family). The quadrature error is to be set against the discretisation error
of the collocated single layer, ≈ 1e-3 on these meshes (the corrected point-sum backend,
accepted for the dynamics, departs from the dense quadrature by 1.9e-3 at 2562 nodes:
``bench_backends_apply.csv``).

``--p2`` measures instead, without timings, what the same choices do to the curved P2
elements: the maximum errors of tests/test_bem.py's exact sphere solutions (a rigid rotation
and a uniform density, P2 levels 1-3 = 162, 642, 2562 nodes) and their fitted orders, where
the P2 discretisation error (1e-5 at 2562 nodes) is as small as the quadrature's.

Run: ``.venv/bin/python benchmarks/bench_quadrature.py [--levels 3,4] [--repeat 5] [--p2]``;
writes ``benchmarks/output/bench_quadrature.csv`` (``bench_quadrature_p2.csv``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vesifem.analysis.bending import ellipsoid_meshes
from vesifem.bem.single_layer import BemOptions, BemSurface
from vesifem.geometry import spheroid_for_reduced_volume
from vesifem.io.tables import median_time, write_csv

OUT = Path(__file__).parent / "output"

#: the option sets compared (name -> BemOptions fields): the rules shipped for curved elements
#: (near 1.5, far 4), for flat P1 triangles (near 1.0, far 4: BemSurface.near_ratio)
#: and cheaper ones; "duffy 8 x 8" is the flat triangles' singular rule before 2026-12-21
#: (since then 3 radial points where the wall image is far, BemOptions.n_duffy_flat_radial)
VARIANTS = {
    "near 1.5, far 4": dict(near_ratio=1.5, far_ratio=4.0),
    "near 1.0, far 4": dict(near_ratio=1.0, far_ratio=4.0),
    "near 1.25, far 3": dict(near_ratio=1.25, far_ratio=3.0),
    "near 1.0, far 3, duffy 8 x 8": dict(near_ratio=1.0, far_ratio=3.0,
                                          n_duffy_flat_radial=None),
    "near 1.0, far 3": dict(near_ratio=1.0, far_ratio=3.0),
    "near 1.0, far 3, duffy 6": dict(near_ratio=1.0, far_ratio=3.0, n_duffy=6),
}
REFERENCE = dict(near_ratio=3.0, far_ratio=8.0, leaf_degree=8, mid_degree=8, far_degree=5,
                 n_duffy=12, n_duffy_flat_radial=None)


def main(levels=(3, 4), repeat=5):
    rows = []
    for kind in ("oblate", "prolate"):
        a, _, c = spheroid_for_reduced_volume(0.635, kind)
        for level in levels:
            m = ellipsoid_meshes(np.array([a, a, c]), level)
            X = np.asarray(m.points)
            X = X + np.array([0.0, 0.1 - X[:, 1].min(), 0.0])
            surf = BemSurface.from_mesh(m)
            f = np.stack([np.sin(X[:, 0]) + X[:, 2], np.cos(X[:, 1]), X[:, 0] * X[:, 2]], 1)
            ref = surf.single_layer(X, True, options=BemOptions(**REFERENCE)).apply(f)
            buf = None
            for name, opts in VARIANTS.items():
                S = surf.single_layer(X, True, options=BemOptions(**opts))
                if buf is None:
                    buf = S.matrix()  # warm-up (JIT) and the reused buffer
                t, A = median_time(lambda S=S, buf=buf: S.matrix(out=buf), repeat)
                evals = S.kernel_evaluations.copy()
                u = (A @ f.ravel()).reshape(-1, 3)
                rows.append(dict(shape=kind, nodes=m.n_points, variant=name,
                                 assembly_s=t, far=int(evals[0]), mid=int(evals[1]),
                                 adaptive=int(evals[2]), singular=int(evals[3]),
                                 error_l2=float(np.linalg.norm(u - ref) / np.linalg.norm(ref)),
                                 error_max=float(np.abs(u - ref).max() / np.abs(ref).max()),
                                 **{k: opts.get(k, getattr(BemOptions(), k)) for k in
                                    ("near_ratio", "far_ratio", "n_duffy",
                                     "n_duffy_flat_radial")}))
                print(rows[-1], flush=True)
    OUT.mkdir(exist_ok=True)
    write_csv(OUT / "bench_quadrature.csv", rows)
    return rows


def p2_sphere():
    """Max errors and orders of the P2 sphere solutions for every variant (no timing)."""
    from vesifem.geometry.shapes import icosphere, to_order2

    om, f = np.array([0.2, 1.0, -0.4]), np.array([0.3, -1.0, 0.5])
    rows = []
    for name, opts in VARIANTS.items():
        h, rot, drag = [], [], []
        for level in (1, 2, 3):
            m = to_order2(icosphere(level), lambda p: p / np.linalg.norm(p, axis=1)[:, None])
            x = np.asarray(m.points)
            S = BemSurface.from_mesh(m).single_layer(x, options=BemOptions(**opts))
            rot.append(np.abs(S.apply(3 * np.cross(om, x)) - np.cross(om, x)).max()
                       / np.linalg.norm(om))
            drag.append(np.abs(S.apply(np.tile(f, (m.n_points, 1))) - 2 * f / 3).max()
                        / np.linalg.norm(2 * f / 3))
            h.append(1 / np.sqrt(m.n_points))
        lh = np.log(h)
        rows.append(dict(variant=name, nodes=m.n_points, rotation_error=rot[-1],
                         rotation_order=float(np.polyfit(lh, np.log(rot), 1)[0]),
                         drag_error=drag[-1],
                         drag_order=float(np.polyfit(lh, np.log(drag), 1)[0]),
                         **{k: opts.get(k, getattr(BemOptions(), k)) for k in
                            ("near_ratio", "far_ratio", "n_duffy")}))
        print(rows[-1], flush=True)
    OUT.mkdir(exist_ok=True)
    write_csv(OUT / "bench_quadrature_p2.csv", rows)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", default="3,4")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--p2", action="store_true", help="the P2 sphere errors (no timing)")
    args = ap.parse_args()
    if args.p2:
        p2_sphere()
    else:
        main(tuple(int(x) for x in args.levels.split(",")), args.repeat)
