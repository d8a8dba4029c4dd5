"""numba kernels of the Loop elements: plain arrays in, plain arrays out.

Common arguments:
    X: (N, 3) control points.
    patch: (E, nmax) patch point indices (-1 padded); psize: (E,) patch sizes.
    qoff: (E + 1,) quadrature offsets; qw: (Q,) parametric weights.
    basis: (B, 6, nmax) basis tables; brow: (Q,) table row of each quadrature point.

Differential geometry at a quadrature point (a_1 = x_u, a_2 = x_v, J = |a_1 × a_2|,
n = a_1 × a_2 / J, g_ab = a_a·a_b, b_ab = x_,ab·n, H = -½ g^ab b_ab, K = det b / det g). The
energy density is 2κH² per unit area, (κ/2)(2H)². Its exact first variation with respect to the
control points, derived through the fundamental forms (δJ = J a^c·δa_c,
δn = -(n·δa_c) a^c, δg^ab = -g^ac δg_cd g^db):

    δ(H² J) = Σ_c V_c·δa_c + Σ_ab W_ab·δx_,ab,
    V_c = 2HJ [b^cd a_d + ½ (g^ab Γ^c_ab) n] + H² J a^c,   W_ab = -H J g^ab n,

with a^c = g^cd a_d the contravariant base vectors, b^cd = g^ca b_ab g^bd and
Γ^c_ab = x_,ab·a^c. With δx_,α = Σ_a N_a,α δX_a this gives ∂E/∂X_a, checked against central
finite differences in tests/test_loop_operator.py.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@nb.njit(cache=True)
def _local_geometry(X, pe, n, B, d):
    """d (6, 3): x, x_u, x_v, x_uu, x_uv, x_vv at one quadrature point."""
    for t in range(6):
        d[t, 0] = 0.0
        d[t, 1] = 0.0
        d[t, 2] = 0.0
    for a in range(n):
        p = pe[a]
        for t in range(6):
            c = B[t, a]
            d[t, 0] += c * X[p, 0]
            d[t, 1] += c * X[p, 1]
            d[t, 2] += c * X[p, 2]


@nb.njit(cache=True, inline="always")
def _fundamental_forms(X, pe, n, B, d, nrm):
    """Fill d (x and its derivatives) and the unit normal nrm at one quadrature point; return
    J = |x_u × x_v|, the inverse metric (g^11, g^12, g^22) and the second fundamental form
    (b11, b12, b22)."""
    _local_geometry(X, pe, n, B, d)
    _cross(d[1], d[2], nrm)
    J = np.sqrt(nrm[0] ** 2 + nrm[1] ** 2 + nrm[2] ** 2)
    nrm /= J
    g11 = d[1] @ d[1]
    g12 = d[1] @ d[2]
    g22 = d[2] @ d[2]
    det = g11 * g22 - g12 * g12
    return (J, g22 / det, -g12 / det, g11 / det, d[3] @ nrm, d[4] @ nrm, d[5] @ nrm)


@nb.njit(cache=True, parallel=True)
def element_arrays(X, patch, psize, qoff, qw, basis, brow, kappa, want_grad, want_mass,
                   want_div, want_stiff=False):
    """One pass over the quadrature points.

    Returns:
        energy: the bending energy (κ/2)∫(2H)² dS;
        grad: (N, 3) ∂E/∂X (zeros unless ``want_grad``);
        Me: (E, nmax, nmax) element mass matrices ∫N_a N_b dS (if ``want_mass``);
        De: (E, nmax, nmax, 3) element divergence matrices ∫ N_a (∇sN_b)_k dS (if
            ``want_div``; ∇sN_b = a^1 N_b,u + a^2 N_b,v);
        Ke: (E, nmax, nmax) Laplace-Beltrami stiffness ∫ ∇sN_a·∇sN_b dS (if ``want_stiff``).
    """
    E = patch.shape[0]
    nmax = patch.shape[1]
    elem_energy = np.zeros(E)
    gl = np.zeros((E, nmax, 3)) if want_grad else np.zeros((1, nmax, 3))
    Me = np.zeros((E, nmax, nmax)) if want_mass else np.zeros((1, nmax, nmax))
    De = np.zeros((E, nmax, nmax, 3)) if want_div else np.zeros((1, nmax, nmax, 3))
    Ke = np.zeros((E, nmax, nmax)) if want_stiff else np.zeros((1, nmax, nmax))
    for e in nb.prange(E):
        n = psize[e]
        pe = patch[e]
        d = np.empty((6, 3))
        nrm = np.empty(3)
        Vc = np.empty((2, 3))
        acon = np.empty((2, 3))
        lap = np.empty(3)
        en = 0.0
        for q in range(qoff[e], qoff[e + 1]):
            B = basis[brow[q]]
            J, G11, G12, G22, b11, b12, b22 = _fundamental_forms(X, pe, n, B, d, nrm)
            H = -0.5 * (G11 * b11 + 2.0 * G12 * b12 + G22 * b22)
            w = qw[q]
            en += 2.0 * kappa * H * H * J * w
            wJ = w * J
            if want_mass:  # upper triangle; mirrored after the element's points
                for a in range(n):
                    ca = wJ * B[0, a]
                    for b in range(a, n):
                        Me[e, a, b] += ca * B[0, b]
            if want_div:
                for b in range(n):
                    cu = G11 * B[1, b] + G12 * B[2, b]
                    cv = G12 * B[1, b] + G22 * B[2, b]
                    for k in range(3):
                        gk = wJ * (cu * d[1, k] + cv * d[2, k])
                        for a in range(n):
                            De[e, a, b, k] += B[0, a] * gk
            if want_stiff:
                for a in range(n):
                    au, av = B[1, a], B[2, a]
                    for b in range(n):
                        bu, bv = B[1, b], B[2, b]
                        Ke[e, a, b] += wJ * (G11 * au * bu + G12 * (au * bv + av * bu)
                                             + G22 * av * bv)
            if not want_grad:
                continue
            for k in range(3):
                acon[0, k] = G11 * d[1, k] + G12 * d[2, k]
                acon[1, k] = G12 * d[1, k] + G22 * d[2, k]
            # b^cd = g^ca b_ab g^bd
            B11 = G11 * (G11 * b11 + G12 * b12) + G12 * (G11 * b12 + G12 * b22)
            B12 = G11 * (G12 * b11 + G22 * b12) + G12 * (G12 * b12 + G22 * b22)
            B22 = G12 * (G12 * b11 + G22 * b12) + G22 * (G12 * b12 + G22 * b22)
            # g^ab Γ^c_ab = (g^ab x_,ab)·a^c
            for k in range(3):
                lap[k] = G11 * d[3, k] + 2.0 * G12 * d[4, k] + G22 * d[5, k]
            gam1 = lap @ acon[0]
            gam2 = lap @ acon[1]
            c2 = 2.0 * H * J
            HJ2 = H * H * J
            for k in range(3):
                Vc[0, k] = (c2 * (B11 * d[1, k] + B12 * d[2, k] + 0.5 * gam1 * nrm[k])
                            + HJ2 * acon[0, k])
                Vc[1, k] = (c2 * (B12 * d[1, k] + B22 * d[2, k] + 0.5 * gam2 * nrm[k])
                            + HJ2 * acon[1, k])
            s = 2.0 * kappa * w
            wuu = -H * J * G11
            wuv = -2.0 * H * J * G12
            wvv = -H * J * G22
            for a in range(n):
                for k in range(3):
                    gl[e, a, k] += s * (Vc[0, k] * B[1, a] + Vc[1, k] * B[2, a]
                                        + nrm[k] * (wuu * B[3, a] + wuv * B[4, a]
                                                    + wvv * B[5, a]))
        elem_energy[e] = en
        if want_mass:
            for a in range(n):
                for b in range(a + 1, n):
                    Me[e, b, a] = Me[e, a, b]
    grad = np.zeros(X.shape)
    if want_grad:
        for e in range(E):
            for a in range(psize[e]):
                p = patch[e, a]
                for k in range(3):
                    grad[p, k] += gl[e, a, k]
    return elem_energy.sum(), grad, Me, De, Ke


@nb.njit(cache=True, parallel=True)
def surface_quadrature(X, patch, psize, qoff, qw, basis, brow):
    """Positions (Q, 3), area weights w·J (Q,), unit normals (Q, 3) and curvatures H, K (Q,)
    at all quadrature points."""
    E = patch.shape[0]
    Q = qw.shape[0]
    pos = np.empty((Q, 3))
    wj = np.empty(Q)
    nrm_out = np.empty((Q, 3))
    Hq = np.empty(Q)
    Kq = np.empty(Q)
    for e in nb.prange(E):
        n = psize[e]
        pe = patch[e]
        d = np.empty((6, 3))
        nrm = np.empty(3)
        for q in range(qoff[e], qoff[e + 1]):
            B = basis[brow[q]]
            J, G11, G12, G22, b11, b12, b22 = _fundamental_forms(X, pe, n, B, d, nrm)
            Hq[q] = -0.5 * (G11 * b11 + 2.0 * G12 * b12 + G22 * b22)
            Kq[q] = (b11 * b22 - b12 * b12) / (J * J)
            pos[q] = d[0]
            nrm_out[q] = nrm
            wj[q] = qw[q] * J
    return pos, wj, nrm_out, Hq, Kq


@nb.njit(cache=True, parallel=True)
def laplacian_arrays(X, patch, psize, qoff, qw, basis, brow):
    """(E, nmax, nmax) element matrices ∫ Δs N_a Δs N_b dS of the Laplace-Beltrami operator
    of the basis functions (Loop's basis is C1, so the surface Laplacian of a basis function
    is square integrable):

        Δs N = g^ab (N_,ab - Γ^c_ab N_,c),   g^ab Γ^c_ab = (g^ab x_,ab)·a^c.

    Assembled into K₂, E = (κ/2)∫|Δs x|² dS = (κ/2) Σ_k X_kᵀK₂X_k exactly (Δs x = -2H n),
    and κ K₂ ⊗ I3 is the principal part of E's Hessian (what the change of the metric
    adds is of lower order in a mesh-scale perturbation).
    """
    E = patch.shape[0]
    nmax = patch.shape[1]
    Le = np.zeros((E, nmax, nmax))
    for e in nb.prange(E):
        n = psize[e]
        pe = patch[e]
        d = np.empty((6, 3))
        nrm = np.empty(3)
        lap = np.empty(3)
        a1 = np.empty(3)
        a2 = np.empty(3)
        ln = np.empty(nmax)
        for q in range(qoff[e], qoff[e + 1]):
            B = basis[brow[q]]
            J, G11, G12, G22, _, _, _ = _fundamental_forms(X, pe, n, B, d, nrm)
            for k in range(3):
                a1[k] = G11 * d[1, k] + G12 * d[2, k]
                a2[k] = G12 * d[1, k] + G22 * d[2, k]
                lap[k] = G11 * d[3, k] + 2.0 * G12 * d[4, k] + G22 * d[5, k]
            gam1 = lap @ a1
            gam2 = lap @ a2
            for a in range(n):
                ln[a] = (G11 * B[3, a] + 2.0 * G12 * B[4, a] + G22 * B[5, a]
                         - gam1 * B[1, a] - gam2 * B[2, a])
            wJ = qw[q] * J
            for a in range(n):
                ca = wJ * ln[a]
                for b in range(n):
                    Le[e, a, b] += ca * ln[b]
    return Le
