"""Candidate ways to a more accurate DOLFINx bending force (issue: a DOLFINx operator as
accurate as Loop), measured through the velocity error that the dynamics sees.

Each candidate post-processes what the existing operators expose (mass, stiffness, energy
gradient, nodes); none is an operator of the package. On both spheroids of v = 0.635 and the
structured and gmsh families (:mod:`vesifem.analysis.bending`), relative L2 errors of:

* ``curvature``: the mean curvature H = -½ κ⃗·n of the mixed curvature vector κ⃗ = -M⁻¹K X at
  the nodes (n exact, to isolate κ⃗), for fem-p2 and fem-p1-lumped: how accurate the geometry's
  own second derivatives are, the input of every strong-form or recovery scheme;
* ``velocity`` of
  - ``strong-p1``: f = κ(2ΔsH + 4H(H² - K))n with H from the lumped curvature vector, K from
    the angle deficit, ΔsH = -M_L⁻¹K H and area-weighted vertex normals;
  - ``p2-smoothed``: fem-p2's weak force with a Helmholtz filter, f = -(M + α h² K)⁻¹ ∂E/∂X
    (α = 0.1; it trades mesh-scale noise for an O(h²) smoothing bias);
  - ``p2-vertex-projected``: fem-p2's weak force L2-projected onto the P1 functions on the
    vertices of the curved mesh and interpolated back.

Run: ``python benchmarks/bench_force_candidates.py [--levels 2,3,4]``; writes
``benchmarks/output/force_candidates.csv``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from vesifem.analysis.bending import MESH_FAMILIES, P2_LEVEL_SHIFT
from vesifem.geometry import spheroid_for_reduced_volume
from vesifem.geometry.mesh import edge_node_parents
from vesifem.geometry.spheroid import (
    spheroid_angles,
    spheroid_bending_force,
    spheroid_curvatures,
    spheroid_normal,
)
from vesifem.io.tables import write_csv
from vesifem.operators import make_operator

OUT = Path(__file__).parent / "output"


def rel(err, ref) -> float:
    return float(np.sqrt((np.asarray(err) ** 2).sum() / (np.asarray(ref) ** 2).sum()))


def velocity_error(op, X, f, fex) -> float:
    S = op.bem_surface().single_layer(X)
    return rel(S.apply(f - fex), S.apply(fex))


def angle_deficit(P, T) -> np.ndarray:
    tot = np.zeros(P.shape[0])
    for i in range(3):
        a, b, c = T[:, i], T[:, (i + 1) % 3], T[:, (i + 2) % 3]
        u, w = P[b] - P[a], P[c] - P[a]
        np.add.at(tot, a, np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), (u * w).sum(1)))
    return 2 * np.pi - tot


def vertex_normals(P, T) -> np.ndarray:
    n = np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]])
    out = np.zeros_like(P)
    for i in range(3):
        np.add.at(out, T[:, i], n)
    return out / np.linalg.norm(out, axis=1)[:, None]


def strong_p1(op, X, T) -> np.ndarray:
    M = op.mass(X).diagonal()
    K = op.stiffness(X)
    nrm = vertex_normals(X, T)
    H = 0.5 * ((K @ X) / M[:, None] * nrm).sum(1)
    G = angle_deficit(X, T) / M
    return (2 * (-(K @ H) / M) + 4 * H * (H * H - G))[:, None] * nrm


def p2_smoothed(op, X, alpha=0.1) -> np.ndarray:
    st = op.evaluate(X, divergence=False)
    h2 = 4 * np.pi / X.shape[0]
    return -sla.splu(sp.csc_matrix(st.mass + alpha * h2 * op.stiffness(X))).solve(st.gradient)


def p2_vertex_projected(op, X, mesh) -> np.ndarray:
    st = op.evaluate(X, divergence=False)
    vi = mesh.vertex_indices()
    node, i, j = edge_node_parents(mesh.triangles)
    col = {int(v): k for k, v in enumerate(vi)}
    rows = np.concatenate([vi, node, node])
    cols = np.concatenate([np.arange(vi.size), [col[int(a)] for a in i], [col[int(b)] for b in j]])
    vals = np.concatenate([np.ones(vi.size), np.full(2 * node.size, 0.5)])
    interp = sp.csr_matrix((vals, (rows, cols)), shape=(mesh.n_points, vi.size))
    M1 = sp.csc_matrix(interp.T @ st.mass @ interp)
    return interp @ -sla.splu(M1).solve(interp.T @ st.gradient)


def main(levels=(2, 3, 4)):
    rows = []
    for kind in ("oblate", "prolate"):
        a, _, c = spheroid_for_reduced_volume(0.635, kind)
        axes = np.array([a, a, c])
        for family, make in MESH_FAMILIES.items():
            for level in levels:
                for name in ("fem-p1-lumped", "fem-p2"):
                    order = 2 if name == "fem-p2" else 1
                    m = make(axes, level - (P2_LEVEL_SHIFT if order == 2 else 0), order)
                    op = make_operator(name, m)
                    X = np.asarray(m.points)
                    th, ph = spheroid_angles(X, a, c)
                    He, _, _ = spheroid_curvatures(a, c, th)
                    kv = -sla.splu(sp.csc_matrix(op.mass(X))).solve(op.stiffness(X) @ X)
                    H = -0.5 * (kv * spheroid_normal(a, c, th, ph)).sum(1)
                    row = dict(shape=kind, mesh=family, level=level, nodes=m.n_points,
                               operator=name, curvature=rel(H - He, He))
                    fex = spheroid_bending_force(X, a, c)
                    row["velocity_operator"] = velocity_error(op, X, op.force(X), fex)
                    if order == 1:
                        cands = {"strong-p1": strong_p1(op, X, np.asarray(m.triangles))}
                    else:
                        cands = {"p2-smoothed": p2_smoothed(op, X),
                                 "p2-vertex-projected": p2_vertex_projected(op, X, m)}
                    for cname, f in cands.items():
                        rows.append(dict(row, candidate=cname,
                                         velocity=velocity_error(op, X, f, fex)))
                    print(rows[-1], flush=True)
    OUT.mkdir(exist_ok=True)
    write_csv(OUT / "force_candidates.csv", rows)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", default="2,3,4")
    main(tuple(int(x) for x in ap.parse_args().levels.split(",")))
