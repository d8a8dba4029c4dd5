"""Loop elements: patches, the quartic box-spline basis and exact evaluation near extraordinary
vertices by recursive subdivision (Cirak, Ortiz & Schröder 2000; Cirak & Ortiz 2001).

Element parametrisation. Every triangle (p0, p1, p2) of the control mesh is an element with
parameters (u, v) in the reference triangle: the corner p0 is at (0, 0), p1 at (1, 0), p2 at
(0, 1). Its limit surface depends on the *patch*: the triangle's vertices and their neighbours,
listed in a canonical order (:func:`canonical_patch`): p0, p1, p2, then the rings of p0 (from
p1), p1 (from p2) and p2 (from p0), each new vertex once. A regular element (three valence-6
corners) has 12 patch points; an element with one extraordinary corner of valence N (always put
first, as p0) has N + 6. Elements touching two extraordinary vertices are refused: subdivide the
control mesh once (:func:`vesifem.loop.subdivide`), after which no triangle touches two.

Regular elements. The limit surface is the quartic three-direction box spline,
x(u, v) = Σ_a b_a(u, v) X_a. The 12 polynomials b_a are *derived here* rather than typed in: they
are the unique quartic functions (up to partition of unity) that reproduce themselves under one
Loop subdivision step on each of the four child triangles, C T_j = A_jᵀ C with A_j the
subdivision matrix from the element's patch to child j's patch and T_j the change of monomial
basis of child j's affine map. The tests check the result against the known limit masks and
against subdivision.

Irregular elements. One subdivision step maps the N + 6 patch points to the child patches: the
corner child (again irregular, same structure) by Ā ((N+6) x (N+6)) and the three others
(regular) by A_1, A_2, A_3 (12 x (N+6)). A point with u + v < 2^-k lies in the corner child of
level k; evaluation applies Ā k times and then the box spline of the regular child it lies in,
which is exact (not an approximation) for every point except the extraordinary vertex itself.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba as nb
import numpy as np

from vesifem.geometry.mesh import MeshError, SurfaceMesh
from vesifem.loop.subdivision import subdivision_matrix

# --------------------------------------------------------------------------------------------
# topology helpers (work on open local meshes too)


class _Fans:
    """Counter-clockwise vertex fans of an oriented (possibly open) triangulation."""

    def __init__(self, corners: np.ndarray):
        self.next: dict[tuple[int, int], int] = {}
        for a, b, c in np.asarray(corners, dtype=np.int64).tolist():
            self.next[(a, b)] = c
            self.next[(b, c)] = a
            self.next[(c, a)] = b

    def ring(self, v: int, start: int) -> list[int]:
        out = [start]
        w = self.next.get((v, start))
        while w != start:
            if w is None:
                raise MeshError(f"vertex {v}: open fan in a local patch")
            out.append(w)
            w = self.next.get((v, w))
            if len(out) > 64:
                raise MeshError(f"vertex {v}: fan does not close")
        return out


def tangent_aspect(control_points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """How near to singular the limit surface is at each control vertex.

    Loop's limit tangents at a vertex of valence n with the counter-clockwise ring
    X_0 … X_{n-1} are t1 = Σ_k cos(2πk/n) X_k and t2 = Σ_k sin(2πk/n) X_k (the tangent masks;
    Hoppe et al., SIGGRAPH 1994), the first angular harmonic of the ring. The aspect is the
    ratio of the two singular values of [t1; t2]: 1 for a regular ring (a regular polygon),
    c for an affine image of one under a map of condition number c within the tangent plane,
    ∞ where the tangents are parallel and the limit surface has no tangent plane. It does not
    depend on where the ring starts.

    Measured (README, "`loop` in long shear runs"; benchmarks/bench_loop_long_run.py): in
    the long Loop shear run the control ring's aspect follows its limit vertices' ring within
    2.3 % at 11 of the 12 valence-5 vertices (up to 5.97); at the one on the prolate's tip it
    parts from it before the blow-up (21.5 against 4.87 at γ̇t 8.65, from 2.91 against 2.91
    at 7.5) while the force there grows from 150 to 86767.

    Args:
        control_points: (N, 3) control points (any closed triangulation's vertices).
        corners: (T, 3) counter-clockwise triangles of a closed mesh.

    Returns:
        (N,) the aspect of every vertex (NaN for a vertex in no triangle).

    Raises:
        MeshError: a vertex's fan is open (a boundary) or does not close.
    """
    X = np.asarray(control_points, dtype=np.float64)
    tri = np.asarray(corners, dtype=np.int64)
    fans = _Fans(tri)
    first = np.full(X.shape[0], -1, dtype=np.int64)
    first[tri[:, 0]] = tri[:, 1]
    first[tri[:, 1]] = tri[:, 2]
    first[tri[:, 2]] = tri[:, 0]
    out = np.full(X.shape[0], np.nan)
    for v in np.flatnonzero(first >= 0):
        ring = X[fans.ring(int(v), int(first[v]))]
        th = 2.0 * np.pi * np.arange(ring.shape[0]) / ring.shape[0]
        s = np.linalg.svd(np.stack([np.cos(th) @ ring, np.sin(th) @ ring]), compute_uv=False)
        out[v] = s[0] / s[1] if s[1] > 0 else np.inf
    return out


def canonical_patch(fans: _Fans, p0: int, p1: int, p2: int) -> list[int]:
    """Patch slots of triangle (p0, p1, p2) in canonical order; p1 and p2 must be regular.

    With ring(v, w) the counter-clockwise neighbours of v starting at w, the slots are
    p0, p1, p2, ring(p0, p1)[2:], ring(p1, p2)[3:6], ring(p2, p0)[3:5]: N + 6 slots for a
    valence-N vertex p0 (12 when regular). On a coarse mesh two slots can hold the same vertex
    (rings that overlap); the basis functions of both slots then act on that vertex.
    """
    r0 = fans.ring(p0, p1)
    r1 = fans.ring(p1, p2)
    r2 = fans.ring(p2, p0)
    if len(r1) != 6 or len(r2) != 6:
        raise MeshError(f"element ({p0}, {p1}, {p2}): corners 1 and 2 must have valence 6")
    return [p0, p1, p2, *r0[2:], *r1[3:6], *r2[3:5]]


# child triangles of (p0, p1, p2) in split_triangles order, as corners in element coordinates
CHILD_CORNERS = np.array(
    [[[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]],
     [[0.5, 0.0], [1.0, 0.0], [0.5, 0.5]],
     [[0.0, 0.5], [0.5, 0.5], [0.0, 1.0]],
     [[0.5, 0.0], [0.5, 0.5], [0.0, 0.5]]]
)


def child_affine(j: int) -> tuple[np.ndarray, np.ndarray]:
    """ξ = c0 + J ξ' for child j: returns (c0 (2,), J (2, 2))."""
    c = CHILD_CORNERS[j]
    return c[0].copy(), np.stack([c[1] - c[0], c[2] - c[0]], axis=1)


def local_children(corners: np.ndarray, tri: tuple[int, int, int]):
    """Subdivide the local mesh ``corners`` once and return, for element ``tri`` = (p0, p1, p2):
    the coarse patch (canonical order), the four child patches and the matrices A_j mapping the
    coarse patch points to each child's patch points.

    Raises:
        MeshError: if a child point's subdivision stencil leaves the patch (cannot happen for a
            valid element) or a fan of the local mesh is incomplete.
    """
    c = np.asarray(corners, dtype=np.int64)
    n = int(c.max()) + 1
    fans = _Fans(c)
    p0, p1, p2 = tri
    patch = canonical_patch(fans, p0, p1, p2)
    # the element's own row, rotated so that it reads (p0, p1, p2)
    rows = [i for i, t in enumerate(c.tolist()) if sorted(t) == sorted(tri)]
    if len(rows) != 1:
        raise MeshError("element not found in its local mesh")
    c = c.copy()
    c[rows[0]] = [p0, p1, p2]
    S, children = subdivision_matrix(c, n)
    ch = children[4 * rows[0]: 4 * rows[0] + 4]
    ffans = _Fans(children)
    S = S.tocsr()
    pos: dict[int, int] = {}
    for i, v in enumerate(patch):
        pos.setdefault(v, i)  # a vertex in two slots: its weight goes to the first
    mats, child_patches = [], []
    for j in range(4):
        fp = canonical_patch(ffans, *[int(x) for x in ch[j]])
        A = np.zeros((len(fp), len(patch)))
        for r, fv in enumerate(fp):
            row = S.getrow(fv)
            for col, val in zip(row.indices, row.data):
                if not np.isfinite(val) or col not in pos:
                    raise MeshError("subdivision stencil leaves the element patch")
                A[r, pos[col]] = val
        mats.append(A)
        child_patches.append(fp)
    return patch, child_patches, mats


# --------------------------------------------------------------------------------------------
# the quartic box spline, derived from the subdivision rules

MONOMIALS = [(p, d - p) for d in range(5) for p in range(d, -1, -1)]  # u^p v^q, p + q <= 4


def monomials(u, v) -> np.ndarray:
    u, v = np.asarray(u, float), np.asarray(v, float)
    return np.stack([u**p * v**q for p, q in MONOMIALS], axis=-1)


def _monomial_derivative(du: int, dv: int) -> np.ndarray:
    """D (15, 15) with d^{du+dv}/du^du dv^dv of Σ c_m m = Σ (D c)_m m."""
    D = np.zeros((15, 15))
    idx = {pq: i for i, pq in enumerate(MONOMIALS)}
    for i, (p, q) in enumerate(MONOMIALS):
        if p >= du and q >= dv:
            coef = 1.0
            for k in range(du):
                coef *= p - k
            for k in range(dv):
                coef *= q - k
            D[idx[(p - du, q - dv)], i] = coef
    return D


def _regular_lattice(radius: int = 4):
    """A hexagonal piece of the regular triangular lattice and its centre triangle."""
    pts: dict[tuple[int, int], int] = {}
    for i in range(-radius, radius + 1):
        for j in range(-radius, radius + 1):
            if abs(i + j) <= radius:
                pts[(i, j)] = len(pts)
    tris = []
    for (i, j), a in pts.items():
        b, c, d = pts.get((i + 1, j)), pts.get((i, j + 1)), pts.get((i + 1, j - 1))
        if b is not None and c is not None:
            tris.append((a, b, c))
        if d is not None and b is not None:
            tris.append((a, d, b))
    return np.array(tris), (pts[(0, 0)], pts[(1, 0)], pts[(0, 1)])


@functools.lru_cache(maxsize=1)
def box_spline_coefficients() -> np.ndarray:
    """C (12, 15): b_a(u, v) = Σ_m C[a, m] u^p v^q (monomial order ``MONOMIALS``)."""
    corners, tri = _regular_lattice()
    _, _, mats = local_children(corners, tri)
    rng = np.random.default_rng(0)
    xi = rng.random((40, 2)) * 0.5
    M0 = monomials(xi[:, 0], xi[:, 1])  # (s, 15)
    blocks = []
    for j in range(4):
        c0, J = child_affine(j)
        phi = c0 + xi @ J.T
        Mphi = monomials(phi[:, 0], phi[:, 1])
        T = np.linalg.lstsq(M0, Mphi, rcond=None)[0].T  # m(φ(ξ)) = T m(ξ)
        A = mats[j]
        # C T - Aᵀ C = 0, vec(C) column-major: (Tᵀ ⊗ I - I ⊗ Aᵀ) vec(C) = 0
        blocks.append(np.kron(T.T, np.eye(12)) - np.kron(np.eye(15), A.T))
    # partition of unity: Σ_a C[a, m] = δ_{m, const}
    pu = np.kron(np.eye(15), np.ones((1, 12)))
    rhs = np.zeros(15 * 12 * 4 + 15)
    rhs[-15] = 1.0
    sys_ = np.vstack(blocks + [pu])
    vecC, *_ = np.linalg.lstsq(sys_, rhs, rcond=None)
    C = vecC.reshape(15, 12).T
    res = np.linalg.norm(sys_ @ vecC - rhs)
    if res > 1e-10:
        raise RuntimeError(f"box-spline derivation failed (residual {res:.3e})")
    C[np.abs(C) < 1e-13] = 0.0
    C.setflags(write=False)
    return C


@functools.lru_cache(maxsize=1)
def box_spline_tables() -> np.ndarray:
    """(6, 12, 15) coefficient tables of b, b_u, b_v, b_uu, b_uv, b_vv."""
    C = box_spline_coefficients()
    tabs = [C]
    for du, dv in ((1, 0), (0, 1), (2, 0), (1, 1), (0, 2)):
        tabs.append(C @ _monomial_derivative(du, dv).T)
    out = np.ascontiguousarray(np.stack(tabs))
    out.setflags(write=False)
    return out


# --------------------------------------------------------------------------------------------
# element tables of a control mesh


@dataclass(frozen=True)
class LoopElements:
    """Element tables of a closed control mesh (plain arrays for the numba kernels).

    Attributes:
        corners: (E, 3) element corners (p0, p1, p2); the extraordinary vertex, if any, is p0.
        patch: (E, nmax) canonical patch point indices, padded with -1.
        patch_size: (E,) number of patch points (12 regular, N + 6 irregular).
        irregular: (E,) index into ``abar``/``achild`` or -1 for regular elements.
        abar: (K, nmax, nmax) corner-child subdivision matrices Ā (zero padded).
        limit_row: (K, nmax) left eigenvector of Ā for the eigenvalue 1 (the limit mask of
            p0, summing to 1); used to keep derivative rows exactly orthogonal to constants.
        achild: (K, 3, 12, nmax) matrices A_1..A_3 to the three regular children.
        tables: (6, 12, 15) box-spline coefficient tables.
        triangle_of_element: (E,) row of the element in the mesh's triangle array.
    """

    corners: np.ndarray
    patch: np.ndarray
    patch_size: np.ndarray
    irregular: np.ndarray
    abar: np.ndarray
    limit_row: np.ndarray
    achild: np.ndarray
    tables: np.ndarray
    triangle_of_element: np.ndarray

    def __post_init__(self):
        # read-only, as the single layer's element data (vesifem.bem.elements.kernel_input):
        # a numba kernel called with both writable and read-only tables compiles twice
        for a in (self.corners, self.patch, self.patch_size, self.irregular, self.abar,
                  self.limit_row, self.achild, self.tables, self.triangle_of_element):
            a.setflags(write=False)

    @property
    def n_elements(self) -> int:
        return int(self.corners.shape[0])

    @property
    def nmax(self) -> int:
        return int(self.patch.shape[1])


def build_elements(mesh: SurfaceMesh) -> LoopElements:
    """Patches and subdivision matrices of every element of a closed control mesh.

    Raises:
        MeshError: for order-2 meshes, or if a triangle touches two extraordinary vertices
            (subdivide the control mesh once first: :func:`vesifem.loop.subdivide`).
    """
    if mesh.order != 1:
        raise MeshError("Loop elements need a flat (order-1) control mesh")
    tri = np.asarray(mesh.triangles)
    val = mesh.topology.valence
    ev = val != 6
    nev = ev[tri].sum(axis=1)
    if np.any(nev > 1):
        t = int(np.flatnonzero(nev > 1)[0])
        raise MeshError(
            f"{int((nev > 1).sum())} triangle(s) touch two or more extraordinary vertices "
            f"(valence != 6), first: triangle {t} with valences {val[tri[t]].tolist()}; "
            "subdivide the control mesh once (vesifem.loop.subdivide) and use that"
        )
    fans = _Fans(tri)
    E = tri.shape[0]
    corners = np.empty((E, 3), dtype=np.int64)
    patches: list[list[int]] = []
    irr_local: list[tuple[int, int]] = []
    for e, (a, b, c) in enumerate(tri.tolist()):
        if ev[b]:
            a, b, c = b, c, a
        elif ev[c]:
            a, b, c = c, a, b
        corners[e] = (a, b, c)
        patches.append(canonical_patch(fans, a, b, c))
        if ev[a]:
            irr_local.append((e, int(val[a])))
    nmax = max(len(p) for p in patches)
    patch = -np.ones((E, nmax), dtype=np.int64)
    psize = np.empty(E, dtype=np.int64)
    for e, p in enumerate(patches):
        patch[e, : len(p)] = p
        psize[e] = len(p)
    irregular = -np.ones(E, dtype=np.int64)
    K = len(irr_local)
    abar = np.zeros((max(K, 1), nmax, nmax))
    limit_row = np.zeros((max(K, 1), nmax))
    achild = np.zeros((max(K, 1), 3, 12, nmax))
    topo = mesh.topology
    for k, (e, _) in enumerate(irr_local):
        p0, p1, p2 = corners[e].tolist()
        local_tris = np.unique(np.concatenate([topo.vertex_triangles(v) for v in (p0, p1, p2)]))
        lc = tri[local_tris]
        pch, _, mats = local_children(lc, (p0, p1, p2))
        if pch != patches[e]:
            raise MeshError("inconsistent patch ordering")  # pragma: no cover
        n = len(pch)
        abar[k, :n, :n] = mats[0]
        w, vl = np.linalg.eig(mats[0].T)
        i1 = int(np.argmin(np.abs(w - 1.0)))
        ell = np.real(vl[:, i1])
        limit_row[k, :n] = ell / ell.sum()
        for j in range(3):
            achild[k, j, :, :n] = mats[j + 1]
        irregular[e] = k
    return LoopElements(corners, patch, psize, irregular, abar, limit_row, achild,
                        box_spline_tables(), np.arange(E))


# --------------------------------------------------------------------------------------------
# numba evaluation


@nb.njit(cache=True)
def _box_eval(tables, u, v, out):
    """Box-spline values and derivatives at (u, v): out (6, 12) = b, b_u, b_v, b_uu, b_uv, b_vv."""
    m = np.empty(15)
    i = 0
    for d in range(5):
        for p in range(d, -1, -1):
            m[i] = u**p * v ** (d - p)
            i += 1
    for t in range(6):
        for a in range(12):
            s = 0.0
            for j in range(15):
                s += tables[t, a, j] * m[j]
            out[t, a] = s


@nb.njit(cache=True)
def eval_element(e, u, v, patch_size, irregular, abar, limit_row, achild, tables, out):
    """Exact limit-surface basis of element ``e`` at (u, v).

    Fills ``out`` (6, nmax) with values and the derivatives d/du, d/dv, d²/du², d²/dudv, d²/dv²
    (element coordinates) of the patch basis functions; entries beyond the patch size are 0.
    Returns False at the extraordinary vertex itself (u = v = 0), where derivatives are not
    defined by this recursion.
    """
    n = patch_size[e]
    out[:, :] = 0.0
    box = np.empty((6, 12))
    k = irregular[e]
    if k < 0:
        _box_eval(tables, u, v, box)
        for t in range(6):
            for a in range(12):
                out[t, a] = box[t, a]
        return True
    level = 0
    uu, vv = u, v
    while uu + vv < 0.5:
        if uu + vv <= 0.0 or level > 60:
            return False
        uu *= 2.0
        vv *= 2.0
        level += 1
    # which regular child, local coordinates and the inverse Jacobian of ξ = c0 + J ξ'
    if uu >= 0.5:
        j = 0
        lu, lv = 2.0 * uu - 1.0, 2.0 * vv
        i00, i01, i10, i11 = 2.0, 0.0, 0.0, 2.0  # J⁻¹
    elif vv >= 0.5:
        j = 1
        lu, lv = 2.0 * uu, 2.0 * vv - 1.0
        i00, i01, i10, i11 = 2.0, 0.0, 0.0, 2.0
    else:
        j = 2
        # middle child: ξ = (0.5 - 0.5 v', 0.5 u' + 0.5 v')
        lv = 1.0 - 2.0 * uu
        lu = 2.0 * vv - lv
        i00, i01, i10, i11 = 2.0, 2.0, -2.0, 0.0
    _box_eval(tables, lu, lv, box)
    # derivatives w.r.t. element coords: g = s J⁻ᵀ g', H = s² J⁻ᵀ H' J⁻¹ with s = 2^level
    s = 2.0**level
    loc = np.empty((6, 12))
    for a in range(12):
        gu, gv = box[1, a], box[2, a]
        huu, huv, hvv = box[3, a], box[4, a], box[5, a]
        loc[0, a] = box[0, a]
        # J⁻ᵀ = [[i00, i10], [i01, i11]]
        loc[1, a] = s * (i00 * gu + i10 * gv)
        loc[2, a] = s * (i01 * gu + i11 * gv)
        # (J⁻ᵀ H J⁻¹)_{pq} = Σ_rs Jinv[r,p] H[r,s] Jinv[s,q]
        loc[3, a] = s * s * (i00 * i00 * huu + 2 * i00 * i10 * huv + i10 * i10 * hvv)
        loc[4, a] = s * s * (i00 * i01 * huu + (i00 * i11 + i10 * i01) * huv + i10 * i11 * hvv)
        loc[5, a] = s * s * (i01 * i01 * huu + 2 * i01 * i11 * huv + i11 * i11 * hvv)
    # row vectors through A_j then Ā^level
    row = np.zeros((6, n))
    for t in range(6):
        for c in range(n):
            acc = 0.0
            for a in range(12):
                acc += loc[t, a] * achild[k, j, a, c]
            row[t, c] = acc
    tmp = np.empty((6, n))
    for _ in range(level):
        for t in range(6):
            for c in range(n):
                acc = 0.0
                for r in range(n):
                    acc += row[t, r] * abar[k, r, c]
                tmp[t, c] = acc
        row[:, :] = tmp
        # derivative rows have no component along the limit mask (they sum to 0); remove
        # the round-off one, which Ā (eigenvalue 1) would keep while the true components decay
        for t in range(1, 6):
            c1 = 0.0
            for c in range(n):
                c1 += row[t, c]
            for c in range(n):
                row[t, c] -= c1 * limit_row[k, c]
    for t in range(6):
        for c in range(n):
            out[t, c] = row[t, c]
    return True


def evaluate_basis(el: LoopElements, e: int, uv: np.ndarray) -> np.ndarray:
    """(q, 6, nmax) basis values/derivatives of element ``e`` at points ``uv`` (q, 2)."""
    uv = np.atleast_2d(np.asarray(uv, dtype=np.float64))
    out = np.zeros((uv.shape[0], 6, el.nmax))
    buf = np.zeros((6, el.nmax))
    for i, (u, v) in enumerate(uv):
        ok = eval_element(e, float(u), float(v), el.patch_size, el.irregular, el.abar,
                          el.limit_row, el.achild, el.tables, buf)
        if not ok:
            raise ValueError("cannot evaluate derivatives at the extraordinary vertex itself")
        out[i] = buf
    return out
