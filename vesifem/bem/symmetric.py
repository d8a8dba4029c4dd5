"""The point sum's kernel matrix stored once for each symmetric pair (its upper block rows).

The point-sum kernel of :mod:`vesifem.bem.point_sum`, without the weights,

    S[3i + a, 3j + b] = scale G_ab(x_i, x_j)   (j ≠ i; S's (i, i) blocks are zero),

over density points that are also the targets (the corrected backend's), is symmetric:
G_ab(x, y) = G_ba(y, x) for the Oseen tensor and, by reciprocity, for Blake's (tested in
tests/test_bem.py). So only the blocks j ≥ i are evaluated and stored, in *slabs* of
``slab_nodes`` nodes: slab I holds the rows of nodes n0 <= i < n1 and the columns of nodes
j >= n0 as one C-contiguous (3(n1 - n0), 3(N - n0)) array (its diagonal block, j < n1,
whole), all slabs in one flat buffer. Half the memory of the (3N)² matrix and half its kernel
evaluations; the product reads each stored entry once and uses it twice (its row's dot
product and, off the diagonal block, its column's update), so that it reads half the bytes of
a full matrix-vector product. The operator is exactly the stored entries: the lower
triangle is the transpose of the upper one (the diagonal blocks as stored).

Kernels take plain arrays; :class:`SlabSymmetric` holds the buffer and its layout.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from vesifem.bem.green import green_block
from vesifem.geometry.arrays import kernel_input

#: nodes per slab: 384 rows (a multiple of the product's four-row blocks); the diagonal
#: blocks cost 3 × 64 extra entries per row, 0.6 % at 10242 nodes
SLAB_NODES = 128


def slab_layout(n_nodes: int, slab_nodes: int = SLAB_NODES) -> np.ndarray:
    """(n_slabs + 1,) the offsets of the slabs in the flat buffer (the last: its length)."""
    n0 = np.arange(0, n_nodes, slab_nodes, dtype=np.int64)
    rows = 3 * (np.minimum(n0 + slab_nodes, n_nodes) - n0)
    return np.concatenate([[0], np.cumsum(rows * 3 * (n_nodes - n0))]).astype(np.int64)


def symmetric_entries(n_nodes: int, slab_nodes: int = SLAB_NODES) -> int:
    """Stored entries of the kernel matrix of n_nodes points: ≈ (3N)²/2 + (3N)(3 slab)/2."""
    return int(slab_layout(n_nodes, slab_nodes)[-1])


@nb.njit(cache=True)
def _unit_sources(points):
    """(4, N) rows x, y, z and the weight 1 (the layout of ``green_block``)."""
    N = points.shape[0]
    P = np.empty((4, N))
    for j in range(N):
        for m in range(3):
            P[m, j] = points[j, m]
        P[3, j] = 1.0
    return P


@nb.njit(cache=True, parallel=True)
def fill_slabs(green, points, scale, slab_nodes, offsets, buf):
    """Fill the slabs ``buf`` (flat, float32 or float64) with scale G(x_i, x_j), j >= the
    slab's first node (zero blocks at j == i).

    Args:
        green: kernel id (:mod:`vesifem.bem.green`).
        points: (N, 3) the density points x_i (targets and sources).
        scale: 1/(8πη).
        slab_nodes: nodes per slab.
        offsets: (n_slabs + 1,) :func:`slab_layout`.
        buf: (offsets[-1],) overwritten.
    """
    N = points.shape[0]
    P = _unit_sources(points)
    for k in nb.prange(N):
        # the first and the last rows alternate, so that each thread's contiguous share of
        # the iterations has half long and half short rows
        i = k // 2 if k % 2 == 0 else N - 1 - k // 2
        n0 = (i // slab_nodes) * slab_nodes
        width = N - n0
        g = np.empty((9, width))
        green_block(green, points[i], P, n0, i, g, 0)
        green_block(green, points[i], P, i + 1, N, g, i + 1 - n0)
        for c in range(9):
            g[c, i - n0] = 0.0
        L = 3 * width
        base = offsets[i // slab_nodes] + 3 * (i - n0) * L
        for a in range(3):
            row = buf[base + a * L: base + (a + 1) * L]
            for j in range(width):
                row[3 * j] = scale * g[3 * a, j]
                row[3 * j + 1] = scale * g[3 * a + 1, j]
                row[3 * j + 2] = scale * g[3 * a + 2, j]


@nb.njit(cache=True, fastmath=True, boundscheck=False)
def _dot_axpy4(a0, a1, a2, a3, x, y, x0, x1, x2, x3):
    """Σ_c a_k[c] x[c] for four rows k and y[c] += Σ_k a_k[c] x_k, in double precision (its
    own function, so that LLVM vectorises the loop: four rows share each load of x and y)."""
    s0 = s1 = s2 = s3 = 0.0
    for c in range(x.size):
        xc = x[c]
        v0 = np.float64(a0[c])
        v1 = np.float64(a1[c])
        v2 = np.float64(a2[c])
        v3 = np.float64(a3[c])
        s0 += v0 * xc
        s1 += v1 * xc
        s2 += v2 * xc
        s3 += v3 * xc
        y[c] += v0 * x0 + v1 * x1 + v2 * x2 + v3 * x3
    return s0, s1, s2, s3


@nb.njit(cache=True, fastmath=True, boundscheck=False)
def _dot_axpy(a, x, y, xr):
    """Σ_c a[c] x[c] and y[c] += a[c] x_r, in double precision."""
    s = 0.0
    for c in range(x.size):
        v = np.float64(a[c])
        s += v * x[c]
        y[c] += v * xr
    return s


@nb.njit(cache=True, boundscheck=False)
def _slab_product(buf, base, r0, rows, n, x, y):
    """y += slab (rows, n - r0) at ``base`` times x, and its off-diagonal part transposed."""
    L = n - r0
    q = 0
    while q < rows:
        r = r0 + q
        o = base + q * L
        if q + 4 <= rows:
            a0 = buf[o: o + L]
            a1 = buf[o + L: o + 2 * L]
            a2 = buf[o + 2 * L: o + 3 * L]
            a3 = buf[o + 3 * L: o + 4 * L]
            d0 = d1 = d2 = d3 = 0.0
            for c in range(rows):  # the diagonal block: its rows only
                xc = x[r0 + c]
                d0 += a0[c] * xc
                d1 += a1[c] * xc
                d2 += a2[c] * xc
                d3 += a3[c] * xc
            s0, s1, s2, s3 = _dot_axpy4(a0[rows:], a1[rows:], a2[rows:], a3[rows:],
                                        x[r0 + rows:], y[r0 + rows:], x[r], x[r + 1],
                                        x[r + 2], x[r + 3])
            y[r] += s0 + d0
            y[r + 1] += s1 + d1
            y[r + 2] += s2 + d2
            y[r + 3] += s3 + d3
            q += 4
        else:
            a = buf[o: o + L]
            d = 0.0
            for c in range(rows):
                d += a[c] * x[r0 + c]
            y[r] += d + _dot_axpy(a[rows:], x[r0 + rows:], y[r0 + rows:], x[r])
            q += 1


@nb.njit(cache=True, parallel=True)
def slab_matvec(buf, offsets, slab_nodes, x, partial, out):
    """``out`` (3N,) = S x for the stored slabs, double-precision products and sums of the
    stored entries (a linear map for a Krylov method, as :func:`mixed_matvec`).

    Args:
        buf, offsets, slab_nodes: the slabs (:func:`fill_slabs`).
        x: (3N,) float64.
        partial: (T, 3N) float64 work array, one row per thread (the transposed parts of a
            thread's slabs land anywhere below them).
        out: (3N,) overwritten.
    """
    n = x.size
    n_slabs = offsets.size - 1
    T = partial.shape[0]
    for t in nb.prange(T):
        y = partial[t]
        y[:] = 0.0
        for s in range(t, n_slabs, T):  # slabs dealt out in turn: balanced triangle
            r0 = 3 * s * slab_nodes
            rows = min(3 * slab_nodes, n - r0)
            _slab_product(buf, offsets[s], r0, rows, n, x, y)
    for i in range(n):
        v = 0.0
        for t in range(T):
            v += partial[t, i]
        out[i] = v


class SlabSymmetric:
    """A symmetric (3N, 3N) kernel matrix stored by its upper slabs (module docstring).

    Args:
        green: kernel id.
        points: (N, 3) the density points.
        scale: 1/(8πη).
        dtype: stored precision (np.float32: applied in double precision).
        buffer: optional flat array of that dtype and length to fill (reused across steps).
        slab_nodes: nodes per slab.
    """

    def __init__(self, green: int, points: np.ndarray, scale: float, dtype: type,
                 buffer: np.ndarray | None = None, slab_nodes: int = SLAB_NODES):
        self.n = 3 * points.shape[0]
        self.slab_nodes = int(slab_nodes)
        self.offsets = kernel_input(slab_layout(points.shape[0], self.slab_nodes), np.int64)
        size = int(self.offsets[-1])
        if buffer is None or buffer.ndim != 1 or buffer.size != size or buffer.dtype != dtype:
            buffer = np.empty(size, dtype=dtype)
        fill_slabs(green, kernel_input(points, np.float64), float(scale), self.slab_nodes,
                   self.offsets, buffer)
        self.buffer = buffer

    @property
    def nbytes(self) -> int:
        return int(self.buffer.nbytes)

    def slabs(self):
        """(first row, slab (rows, 3N - first row)) for each slab: views of the buffer."""
        for s in range(self.offsets.size - 1):
            r0 = 3 * s * self.slab_nodes
            rows = min(3 * self.slab_nodes, self.n - r0)
            yield r0, self.buffer[self.offsets[s]:self.offsets[s + 1]].reshape(rows,
                                                                                self.n - r0)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """S x (3N,) for x (3N,), in double precision."""
        out = np.empty(self.n)
        partial = np.empty((nb.get_num_threads(), self.n))
        slab_matvec(self.buffer, self.offsets, self.slab_nodes, kernel_input(x), partial, out)
        return out

    def matmat(self, W: np.ndarray) -> np.ndarray:
        """S W (3N, k) by BLAS products per slab, in the stored precision."""
        W = np.asarray(W, dtype=self.buffer.dtype)
        out = np.zeros(W.shape, dtype=self.buffer.dtype)
        for r0, A in self.slabs():
            rows = A.shape[0]
            out[r0:r0 + rows] += A @ W[r0:]
            out[r0 + rows:] += A[:, rows:].T @ W[r0:r0 + rows]
        return out

    def toarray(self) -> np.ndarray:
        """The whole (3N, 3N) matrix in the stored precision (tests, small systems)."""
        full = np.empty((self.n, self.n), dtype=self.buffer.dtype)
        for r0, A in self.slabs():
            rows = A.shape[0]
            full[r0:r0 + rows, r0:] = A
            full[r0 + rows:, r0:r0 + rows] = A[:, rows:].T
        return full
