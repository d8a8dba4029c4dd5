"""Point sums of the Green's function over the surface's density points (numba kernels).

The far field of the single layer is approximated by a sum of point forces: source j sits at
y_j (the node, or the limit point of a Loop control vertex) and carries the weight
w_j = ∫_S N_j dS of its density basis function, so that

    u(x_i) ≈ scale Σ_{j ≠ self(i)} G(x_i, y_j) w_j f_j.

The self term (source at the target) is left out: the near-field correction of
:mod:`vesifem.bem.backends` replaces it, with the rest of the near field, by the exact element
integrals. Kernels take plain arrays; ``green`` is a kernel id of :mod:`vesifem.bem.green`.
Also the product of a stored single-precision matrix with a double-precision vector
(:func:`mixed_matvec`), which the dense backend applies.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from vesifem.bem.green import blake_image, green_block, green_eval


@nb.njit(cache=True)
def _sources_soa(sources, weights):
    """(4, N) rows x, y, z, w of the point sources (the layout of ``green_block``)."""
    N = sources.shape[0]
    P = np.empty((4, N))
    for j in range(N):
        for m in range(3):
            P[m, j] = sources[j, m]
        P[3, j] = weights[j]
    return P


@nb.njit(cache=True)
def _row_kernels(green, x, P, i, skip_self, g):
    """g[:, j] = w_j G(x, y_j) for all sources j; zero at j = i where ``skip_self`` (the self
    source is not evaluated: its kernel is singular)."""
    N = P.shape[1]
    if skip_self and i < N:
        green_block(green, x, P, 0, i, g, 0)
        green_block(green, x, P, i + 1, N, g, i + 1)
        for c in range(9):
            g[c, i] = 0.0
    else:
        green_block(green, x, P, 0, N, g, 0)


@nb.njit(cache=True, parallel=True)
def kernel_matrix(green, targets, sources, weights, skip_self, scale, out):
    """Fill ``out`` (3M, 3N) with scale G(x_i, y_j) w_j, node-major (zero blocks where
    ``skip_self`` and j == i).

    Args:
        green: kernel id.
        targets: (M, 3) x_i.
        sources: (N, 3) y_j.
        weights: (N,) w_j.
        skip_self: leave out j == i (targets are the sources' own points).
        scale: 1/(8πη).
        out: (3M, 3N) float64, overwritten.
    """
    M = targets.shape[0]
    N = sources.shape[0]
    P = _sources_soa(sources, weights)
    for i in nb.prange(M):
        g = np.empty((9, N))
        _row_kernels(green, targets[i], P, i, skip_self, g)
        for k in range(3):
            row = out[3 * i + k]
            for j in range(N):
                row[3 * j] = scale * g[3 * k, j]
                row[3 * j + 1] = scale * g[3 * k + 1, j]
                row[3 * j + 2] = scale * g[3 * k + 2, j]


@nb.njit(cache=True, fastmath=True, boundscheck=False, error_model="numpy")
def _contract(g0, g1, g2, f0, f1, f2):
    """Σ_j (g0 f0 + g1 f1 + g2 f2)_j (vectorised)."""
    s = 0.0
    for j in range(g0.size):
        s += g0[j] * f0[j] + g1[j] * f1[j] + g2[j] * f2[j]
    return s


@nb.njit(cache=True, parallel=True)
def kernel_apply(green, targets, sources, weights, density, skip_self, scale, out):
    """``out`` (M, 3) = scale Σ_j G(x_i, y_j) w_j f_j (matrix-free; arguments as in
    :func:`kernel_matrix`, ``density`` (N, 3) the f_j)."""
    M = targets.shape[0]
    N = sources.shape[0]
    P = _sources_soa(sources, weights)
    F = np.ascontiguousarray(density.T)
    for i in nb.prange(M):
        g = np.empty((9, N))
        _row_kernels(green, targets[i], P, i, skip_self, g)
        for k in range(3):
            out[i, k] = scale * _contract(g[3 * k], g[3 * k + 1], g[3 * k + 2], F[0], F[1],
                                          F[2])


@nb.njit(cache=True, parallel=True)
def pair_point_subtract(green, targets, sources, pair_ptr, pair_elem, dofs, ndofs, elem_weights,
                        skip_self, scale, blocks):
    """Subtract the point-sum share of listed (target, element) pairs from their blocks:
    block a of pair p = (i, e) loses scale G(x_i, y_d) W_ea, d = dofs[e, a],
    W_ea = ∫_e N_a dS (nothing where ``skip_self`` and d == i). In place: the exact element
    integrals become the near-field correction without a second (P, nmax, 3, 3) array
    (0.48 GB at 10242 nodes).

    Args:
        pair_ptr, pair_elem: CSR list of the elements paired with each target.
        dofs, ndofs: (E, nmax) dofs of each element and (E,) their number.
        elem_weights: (E, nmax) W.
        blocks: (P, nmax, 3, 3), updated.
    """
    M = targets.shape[0]
    for i in nb.prange(M):
        G = np.empty((3, 3))
        x = targets[i]
        for p in range(pair_ptr[i], pair_ptr[i + 1]):
            e = pair_elem[p]
            for a in range(ndofs[e]):
                d = dofs[e, a]
                if skip_self and d == i:
                    continue
                green_eval(green, x, sources[d], G)
                c = scale * elem_weights[e, a]
                for k in range(3):
                    for m in range(3):
                        blocks[p, a, k, m] -= c * G[k, m]


@nb.njit(cache=True)
def pair_block_slots(pair_ptr, pair_elem, dofs, ndofs, n_dofs, slots):
    """The block-sparse pattern of per-pair element blocks: target i's row holds one 3 × 3
    block per distinct dof of its pairs' elements (in the order first met).

    Args:
        pair_ptr, pair_elem: the pairs, sorted by target (CSR).
        dofs, ndofs: (E, nmax), (E,) the element dofs.
        n_dofs: N, the columns' dofs.
        slots: (P, nmax) int64, overwritten: the block of (pair p, element dof a).

    Returns:
        indptr (M + 1,), indices (B,): the block rows and block columns (BSR).
    """
    M = pair_ptr.size - 1
    where = np.full(n_dofs, -1, dtype=np.int64)
    indices = np.empty(slots.size, dtype=np.int64)
    indptr = np.zeros(M + 1, dtype=np.int64)
    nb_ = 0
    for i in range(M):
        for p in range(pair_ptr[i], pair_ptr[i + 1]):
            e = pair_elem[p]
            for a in range(ndofs[e]):
                d = dofs[e, a]
                if where[d] < indptr[i]:  # not yet in row i
                    where[d] = nb_
                    indices[nb_] = d
                    nb_ += 1
                slots[p, a] = where[d]
        indptr[i + 1] = nb_
    return indptr, indices[:nb_].copy()


@nb.njit(cache=True, parallel=True)
def pair_block_sum(pair_ptr, pair_elem, ndofs, slots, blocks, data):
    """``data`` (B, 3, 3) += the per-pair element blocks (P, nmax, 3, 3) at their slots
    (:func:`pair_block_slots`; a target's slots are its own, so its rows run in parallel)."""
    M = pair_ptr.size - 1
    for i in nb.prange(M):
        for p in range(pair_ptr[i], pair_ptr[i + 1]):
            e = pair_elem[p]
            for a in range(ndofs[e]):
                b = slots[p, a]
                for k in range(3):
                    for m in range(3):
                        data[b, k, m] += blocks[p, a, k, m]


@nb.njit(cache=True, parallel=True)
def bsr_apply(indptr, indices, data, density, out):
    """``out`` (M, 3) += B f for a block-sparse B (3 × 3 blocks: row pointers (M + 1,),
    block columns (B,), blocks (B, 3, 3); :func:`pair_block_slots`) and f (N, 3), the block
    rows in parallel."""
    for i in nb.prange(out.shape[0]):
        u0 = u1 = u2 = 0.0
        for b in range(indptr[i], indptr[i + 1]):
            d = indices[b]
            f0, f1, f2 = density[d, 0], density[d, 1], density[d, 2]
            u0 += data[b, 0, 0] * f0 + data[b, 0, 1] * f1 + data[b, 0, 2] * f2
            u1 += data[b, 1, 0] * f0 + data[b, 1, 1] * f1 + data[b, 1, 2] * f2
            u2 += data[b, 2, 0] * f0 + data[b, 2, 1] * f1 + data[b, 2, 2] * f2
        out[i, 0] += u0
        out[i, 1] += u1
        out[i, 2] += u2


@nb.njit(cache=True, parallel=True)
def self_image_apply(targets, weights, density, scale, out):
    """``out`` (M, 3) -= scale G_image(x_i, x_i) w_i f_i: removes the self term's wall image
    from a point sum that included it (the FMM's), so that it equals :func:`kernel_apply`
    with ``skip_self``."""
    for i in nb.prange(targets.shape[0]):
        G = np.empty((3, 3))
        blake_image(targets[i], targets[i], G)
        c = scale * weights[i]
        for k in range(3):
            out[i, k] -= c * (G[k, 0] * density[i, 0] + G[k, 1] * density[i, 1]
                              + G[k, 2] * density[i, 2])


@nb.njit(cache=True, fastmath=True, boundscheck=False)
def _mixed_dot4(r0, r1, r2, r3, x):
    """Σ_j r_j x_j for four single-precision rows at once, in double precision (its own
    function: LLVM vectorises the loop here, not when it is inlined into the row loop; four
    rows share each load of x)."""
    s0 = s1 = s2 = s3 = 0.0
    for j in range(x.size):
        xj = x[j]
        s0 += r0[j] * xj
        s1 += r1[j] * xj
        s2 += r2[j] * xj
        s3 += r3[j] * xj
    return s0, s1, s2, s3


@nb.njit(cache=True, parallel=True)
def mixed_matvec(A, x, out):
    """``out`` (m,) = A x for a single-precision A (m, n) and a double-precision x (n,), each
    product and the sums in double precision: the operator is A's entries exactly, so a
    Krylov method sees a linear map (a float32 product would round at every apply). Reads A
    once, half the bytes of a float64 matrix: on one core 2.2x faster than numpy's float64
    product at 2562 nodes (7686², 8.7 against 18.8 ms) and 4x at 642 (0.26 against 1.04 ms,
    in cache)."""
    m = A.shape[0]
    for b in nb.prange(m // 4):
        i = 4 * b
        out[i], out[i + 1], out[i + 2], out[i + 3] = _mixed_dot4(A[i], A[i + 1], A[i + 2],
                                                                 A[i + 3], x)
    for i in range(m - m % 4, m):
        s = 0.0
        for j in range(x.size):
            s += A[i, j] * x[j]
        out[i] = s
