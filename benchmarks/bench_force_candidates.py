"""Candidate ways to a more accurate DOLFINx bending force (issue: a DOLFINx operator as
accurate as Loop), measured through the velocity error that the dynamics sees.

Each candidate post-processes what the existing operators expose (mass, stiffness, energy
gradient, nodes); none is an operator of the package. On both spheroids of v = 0.635 and the
mesh families of :data:`vesifem.analysis.bending.MESH_FAMILIES` (structured, gmsh, gmsh-graded),
relative L2 errors of:

* ``curvature``: the mean curvature H = -½ κ⃗·n of the mixed curvature vector κ⃗ = -M⁻¹K X at
  the nodes (n exact, to isolate κ⃗), for fem-p2 and fem-p1-lumped: how accurate the geometry's
  own second derivatives are, the input of every strong-form or recovery scheme;
* ``velocity`` of
  - ``strong-p1``: f = κ(2ΔsH + 4H(H² - K))n with H from the lumped curvature vector, K from
    the angle deficit, ΔsH = -M_L⁻¹K H and area-weighted vertex normals;
  - ``p2-smoothed``: fem-p2's weak force with a Helmholtz filter, f = -(M + α h² K)⁻¹ ∂E/∂X
    (α = 0.1; it trades mesh-scale noise for an O(h²) smoothing bias);
  - ``p2-vertex-projected``: fem-p2's weak force L2-projected onto the P1 functions on the
    vertices of the curved mesh and interpolated back;
  - ``exact-hn``: the best case of a scheme that carries the mean curvature and the normal as
    unknowns (Kovács, Li & Lubich, Numer. Math. 2021, who evolve them with their own
    equations instead of differentiating the geometry): H, K and n interpolated from the exact
    spheroid, f = κ(2 L_h H + 4H(H² - K)) n with L_h = -M⁻¹K the discrete surface's weak
    Laplace-Beltrami operator (the operator's own mass, lumped for fem-p1-lumped). Its error
    is what such a scheme cannot beat on that mesh: the weak Laplacian's and the
    interpolation's, none from the geometry's second derivatives;
  - ``jet-4`` (P1 meshes): H, K and n recovered without the exact surface by a degree-4
    polynomial height function fitted by least squares to each vertex's 2-ring in its tangent
    frame (osculating jets, Cazals & Pouget, CAGD 22, 2005: curvatures to O(h^(d-1)) for
    degree d), then the same strong form with L_h;
  - ``jet-4-lap``: as ``jet-4``, with ΔsH = H_uu + H_vv of a degree-4 fit of the recovered H
    over the same 2-ring (exact at the vertex, where the fitted tangent plane makes the
    metric's first derivatives vanish) instead of L_h.

Run: ``python benchmarks/bench_force_candidates.py [--levels 2,3,4]``; writes
``benchmarks/output/force_candidates.csv``. ``--fine`` instead runs level 5 (≈ 10240 nodes,
where the demo stops computing velocities) for Loop and the P1 candidates on the structured
and graded families (≈ 12 min): ``benchmarks/output/force_candidates_fine.csv``.
``--bands`` splits the exact-curvature bound's velocity error at level 4 by band of the
surface (toward the prolate's tips, the oblate's rim): ``benchmarks/output/force_error_bands.csv``.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from vesifem.analysis.bending import MESH_FAMILIES, P2_LEVEL_SHIFT, velocity_error
from vesifem.analysis.bending import strong_form_force as strong_force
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


def exact_hn(op, X, a, c) -> np.ndarray:
    th, ph = spheroid_angles(X, a, c)
    H, K, _ = spheroid_curvatures(a, c, th)
    return strong_force(op, X, H, K, spheroid_normal(a, c, th, ph))


def two_rings(T, n) -> list[np.ndarray]:
    """The vertices within two edges of each vertex (itself included)."""
    i = np.concatenate([T[:, 0], T[:, 1], T[:, 2]])
    j = np.concatenate([T[:, 1], T[:, 2], T[:, 0]])
    A = sp.csr_matrix((np.ones(2 * i.size), (np.r_[i, j], np.r_[j, i])), shape=(n, n))
    R = sp.identity(n, format="csr") + A
    R = (R @ R).tocsr()
    return [R.indices[R.indptr[k]:R.indptr[k + 1]] for k in range(n)]


def _frame(nrm):
    t1 = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(nrm, t1)


def _fit(u, v, w, deg):
    """Least-squares coefficients of w ≈ Σ c u^a v^(j-a), j = 0..deg (u, v scaled to ~1)."""
    A = np.stack([u**a * v ** (j - a) for j in range(deg + 1) for a in range(j, -1, -1)], 1)
    return np.linalg.lstsq(A, w, rcond=None)[0]


def jet_curvatures(X, T, deg=4, passes=2):
    """H, K (paper signs: H > 0 on a sphere) and the unit normal at every vertex from the
    degree-``deg`` height function over its 2-ring; the second pass fits in the frame of the
    first pass's normal."""
    nb = two_rings(T, X.shape[0])
    N = vertex_normals(X, T)
    H, K = np.zeros(X.shape[0]), np.zeros(X.shape[0])
    for _ in range(passes):
        Nn = N.copy()
        for i in range(X.shape[0]):
            t1, t2 = _frame(N[i])
            d = X[nb[i]] - X[i]
            u, v, w = d @ t1, d @ t2, d @ N[i]
            s = np.sqrt((u * u + v * v).max())
            c = _fit(u / s, v / s, w, deg)  # 1 | u v | u² uv v² | ...
            wu, wv = c[1] / s, c[2] / s
            wuu, wuv, wvv = 2 * c[3] / s**2, c[4] / s**2, 2 * c[5] / s**2
            g = np.sqrt(1 + wu * wu + wv * wv)
            E, F, G = 1 + wu * wu, wu * wv, 1 + wv * wv
            L, M, Q = wuu / g, wuv / g, wvv / g
            H[i] = -(E * Q - 2 * F * M + G * L) / (2 * (E * G - F * F))
            K[i] = (L * Q - M * M) / (E * G - F * F)
            Nn[i] = (N[i] - wu * t1 - wv * t2) / g
        N = Nn
    return H, K, N


def jet_laplacian(X, T, N, F, deg=4) -> np.ndarray:
    """ΔsF at every vertex: F_uu + F_vv of a degree-``deg`` fit of F over the 2-ring in the
    tangent frame of N."""
    nb = two_rings(T, X.shape[0])
    out = np.zeros(X.shape[0])
    for i in range(X.shape[0]):
        t1, t2 = _frame(N[i])
        d = X[nb[i]] - X[i]
        u, v = d @ t1, d @ t2
        s = np.sqrt((u * u + v * v).max())
        c = _fit(u / s, v / s, F[nb[i]], deg)
        out[i] = 2 * (c[3] + c[5]) / s**2
    return out


def jet_forces(op, X, T):
    """The two jet candidates on a P1 mesh, and the jets' nodal H."""
    H, K, N = jet_curvatures(X, T)
    return {"jet-4": strong_force(op, X, H, K, N),
            "jet-4-lap": strong_force(op, X, H, K, N, jet_laplacian(X, T, N, H))}, H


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
                        T = np.asarray(m.triangles)
                        jets, Hj = jet_forces(op, X, T)
                        cands = {"strong-p1": strong_p1(op, X, T), **jets}
                    else:
                        cands = {"p2-smoothed": p2_smoothed(op, X),
                                 "p2-vertex-projected": p2_vertex_projected(op, X, m)}
                    cands["exact-hn"] = exact_hn(op, X, a, c)
                    for cname, f in cands.items():
                        rows.append(dict(row, candidate=cname,
                                         candidate_curvature=(rel(Hj - He, He)
                                                              if cname.startswith("jet")
                                                              else np.nan),
                                         velocity=velocity_error(op, X, f, fex)))
                    print(rows[-1], flush=True)
    OUT.mkdir(exist_ok=True)
    write_csv(OUT / "force_candidates.csv", rows)
    return rows


def fine(level=5):
    """Loop and the P1 candidates at one fine level (structured and graded families)."""
    from vesifem.analysis.bending import operator_errors

    rows = []
    for kind in ("oblate", "prolate"):
        a, _, c = spheroid_for_reduced_volume(0.635, kind)
        axes = np.array([a, a, c])
        exact = lambda P, a=a, c=c: spheroid_bending_force(P, a, c)  # noqa: E731
        r = operator_errors("loop", axes, (level,), exact, None, repeat=1)[0]
        rows.append(dict(shape=kind, mesh="structured", level=level, nodes=r.n_nodes,
                         candidate="loop", velocity=r.velocity_l2))
        print(rows[-1], flush=True)
        for family in ("structured", "gmsh-graded"):
            m = MESH_FAMILIES[family](axes, level, 1)
            X, T = np.asarray(m.points), np.asarray(m.triangles)
            op = make_operator("fem-p1-lumped", m)
            fex = spheroid_bending_force(X, a, c)
            cands = {"fem-p1-lumped": op.force(X), "exact-hn": exact_hn(op, X, a, c),
                     **jet_forces(op, X, T)[0]}
            for cname, f in cands.items():
                rows.append(dict(shape=kind, mesh=family, level=level, nodes=m.n_points,
                                 candidate=cname, velocity=velocity_error(op, X, f, fex)))
                print(rows[-1], flush=True)
    OUT.mkdir(exist_ok=True)
    write_csv(OUT / "force_candidates_fine.csv", rows)
    return rows


def bands(level=4):
    """Where the exact-curvature bound's velocity error comes from: the exact force with the
    strong form's (exact H, K, n; ΔsH = L_h H) nodal values substituted in one band of the
    surface at a time, bands by |z|/c (prolate: toward the tips) or ρ/a (oblate: toward the
    rim), and the nodal relative error of L_h H there."""
    edges = (0.0, 0.5, 0.8, 0.95, 1.01)
    rows = []
    for kind in ("oblate", "prolate"):
        a, _, c = spheroid_for_reduced_volume(0.635, kind)
        axes = np.array([a, a, c])
        for family in ("structured", "gmsh-graded"):
            m = MESH_FAMILIES[family](axes, level, 1)
            X = np.asarray(m.points)
            op = make_operator("fem-p1-lumped", m)
            th, ph = spheroid_angles(X, a, c)
            H, K, _ = spheroid_curvatures(a, c, th)
            n = spheroid_normal(a, c, th, ph)
            fex = spheroid_bending_force(X, a, c)
            f = strong_force(op, X, H, K, n)
            lap = ((fex * n).sum(1) - 4 * H * (H * H - K)) / 2  # the exact ΔsH
            err = ((f - fex) * n).sum(1) / 2  # L_h H - ΔsH
            r = (np.abs(X[:, 2]) / c if kind == "prolate"
                 else np.hypot(X[:, 0], X[:, 1]) / a)
            total = velocity_error(op, X, f, fex)
            for lo, hi in itertools.pairwise(edges):
                s = (r >= lo) & (r < hi)
                g = fex.copy()
                g[s] = f[s]
                rows.append(dict(shape=kind, mesh=family, nodes=m.n_points, band_low=lo,
                                 band_high=min(hi, 1.0), band_nodes=int(s.sum()),
                                 laplacian_error=rel(err[s], lap[s]),
                                 velocity=velocity_error(op, X, g, fex),
                                 velocity_all=total))
                print(rows[-1], flush=True)
    OUT.mkdir(exist_ok=True)
    write_csv(OUT / "force_error_bands.csv", rows)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", default="2,3,4")
    ap.add_argument("--fine", action="store_true", help="level 5 only (see the docstring)")
    ap.add_argument("--bands", action="store_true",
                    help="the exact-curvature bound's error by band of the surface (level 4)")
    args = ap.parse_args()
    if args.bands:
        bands()
    elif args.fine:
        fine()
    else:
        main(tuple(int(x) for x in args.levels.split(",")))
