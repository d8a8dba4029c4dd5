"""The single layer as an operator with interchangeable backends.

Every backend represents the same discrete operator, the collocated single layer
u(x_i) = (1/8πη) ∫_S G(x_i, y) f(y) dS(y) of :mod:`vesifem.bem.single_layer`, and offers

* ``apply(f)`` (N, 3) -> (M, 3) and ``matvec`` on flat node-major vectors;
* ``near_matrix()``: the sparse local part (the exact integrals over the elements within
  ``BemOptions.preconditioner_ratio`` element diameters of each target), from which the
  solvers build their preconditioners;
* ``stores_matrix``, ``matmat`` and ``dense()``: whether the backend holds its matrix (then
  a product with many columns is one pass over it, in the stored precision), and that
  (3M, 3N) matrix (None where it holds none).

Backends:

* :class:`DenseBackend` - today's full quadrature, every (target, element) pair by the rules of
  :mod:`vesifem.bem.quadrature`, stored as a dense matrix (36 N² bytes in single precision,
  the default ``BemOptions.single_precision``, applied in double; 72 N² in double).
* :class:`CorrectedBackend` - a point sum over the density points (N² kernel evaluations,
  against 3·N·T ≈ 6 N² for the full quadrature) plus a sparse *near-field correction*: for the
  elements within ``correction_ratio`` diameters of a target, the exact element integral
  minus the point-sum terms it replaces. The point sum's kernel matrix is symmetric and is
  stored once for each pair (:mod:`vesifem.bem.symmetric`: 18 N² bytes in single precision,
  applied in double) where it fits ``kernel_bytes_max``, else the kernels are evaluated
  matrix-free at every apply; the correction is a sparse matrix in double precision.
* :class:`FmmBackend` - the same point sum by the fast multipole method (fmm3dpy, ``fmm_eps``):
  free space by one Stokes FMM; the wall by the half-space representation of Gimbutas,
  Greengard & Veerapaneni (J. Fluid Mech. 776, R1, 2015): Blake's tensor is

      G(x, y) f = S(x - y) f - S(x - y*) f̃ + x_W ∇φ(x) - e_W φ(x),

  y* the mirror image of y, f̃ the mirrored force (normal component negated), and φ the
  harmonic potential of a charge 2 f_W and a dipole -2 h f̃ at y* (h = y_W):
  φ(x) = 2 f_W/|x - y*| + (x - y*)·(-2h f̃)/|x - y*|³. (Derivation: the Stokeslet pair leaves
  only a normal velocity φ e_W on the wall, which the Papkovich-Neuber-type field
  x_W ∇φ - e_W φ, itself a Stokes flow for harmonic φ, cancels; checked against
  :func:`vesifem.bem.green.blake` in tests/test_bem_backends.py.) One Stokes FMM over the 2N
  sources and images and one Laplace FMM (charges and dipoles, potential and gradient).

Accuracy: the point sum is the vertex rule of each element (exact for linear integrands), so a
backend's error against the dense quadrature falls with the correction radius like
(1/correction_ratio)²; tests/test_bem_backends.py asserts the stated tolerance.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from vesifem.bem.point_sum import (
    bsr_apply,
    kernel_apply,
    mixed_matvec,
    pair_block_slots,
    pair_block_sum,
    pair_point_subtract,
    self_image_apply,
)
from vesifem.bem.single_layer import BemOptions, BemSurface, SingleLayer
from vesifem.bem.symmetric import SlabSymmetric, symmetric_entries
from vesifem.conventions import WALL_AXIS
from vesifem.geometry.arrays import kernel_input

logger = logging.getLogger(__name__)


# -- near-field pairs -----------------------------------------------------------------------
@dataclass(frozen=True)
class NearPairs:
    """(target, element) pairs, sorted by target (CSR).

    Attributes:
        ptr: (M + 1,) pairs of target i are ptr[i]:ptr[i+1].
        elem: (P,) the element of each pair.
        target: (P,) the target of each pair.
        ratio: (P,) distance from the target to the element's centre over its diameter.
    """

    ptr: np.ndarray
    elem: np.ndarray
    target: np.ndarray
    ratio: np.ndarray

    @property
    def size(self) -> int:
        return int(self.elem.size)

    def subset(self, keep: np.ndarray) -> NearPairs:
        """The pairs where ``keep`` (P,) is True."""
        t = self.target[keep]
        counts = np.bincount(t, minlength=self.ptr.size - 1)
        ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return NearPairs(ptr, self.elem[keep], t, self.ratio[keep])


def near_pairs(targets: np.ndarray, centre: np.ndarray, diam: np.ndarray, ratio: float,
               dofs: np.ndarray, ndofs: np.ndarray) -> NearPairs:
    """Pairs (i, e) with |x_i - c_e| < ratio · D_e, and every pair whose element has target
    i's own dof (so that the self terms the point sum leaves out are always corrected).

    Args:
        targets: (M, 3) x_i (collocation point i belongs to dof i).
        centre, diam: (E, 3), (E,) element centres and diameters.
        ratio: the radius in element diameters.
        dofs, ndofs: (E, nmax), (E,) the element dofs.
    """
    M, E = targets.shape[0], centre.shape[0]
    tt, tc = cKDTree(targets), cKDTree(centre)
    rec = tt.sparse_distance_matrix(tc, ratio * float(diam.max()), output_type="ndarray")
    i, e = rec["i"].astype(np.int64), rec["j"].astype(np.int64)
    keep = rec["v"] < ratio * diam[e]
    own_e = np.repeat(np.arange(E), dofs.shape[1])
    own_i = dofs.ravel()
    mask = (np.arange(dofs.shape[1])[None, :] < ndofs[:, None]).ravel() & (own_i < M)
    key = np.unique(np.concatenate([i[keep] * E + e[keep], own_i[mask] * E + own_e[mask]]))
    ti, te = key // E, key % E
    r = np.linalg.norm(targets[ti] - centre[te], axis=1) / diam[te]
    ptr = np.concatenate([[0], np.cumsum(np.bincount(ti, minlength=M))]).astype(np.int64)
    return NearPairs(ptr, np.ascontiguousarray(te), np.ascontiguousarray(ti), r)


@dataclass(frozen=True)
class BlockSparse:
    """A (3M, 3N) sparse matrix of 3 × 3 blocks (BSR), in the arrays the kernels take.

    Attributes:
        indptr: (M + 1,) block row i is indptr[i]:indptr[i+1].
        indices: (B,) the block columns.
        data: (B, 3, 3) the blocks.
        shape: (3M, 3N).
    """

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    shape: tuple[int, int]

    @property
    def nbytes(self) -> int:
        return int(self.indptr.nbytes + self.indices.nbytes + self.data.nbytes)

    def apply(self, f: np.ndarray, u: np.ndarray) -> np.ndarray:
        """u (M, 3) += B f for f (N, 3) (rows in parallel); returns u."""
        bsr_apply(self.indptr, self.indices, self.data, kernel_input(f), u)
        return u

    def tosparse(self) -> sp.bsr_matrix:
        return sp.bsr_matrix((self.data, self.indices, self.indptr), shape=self.shape)

    def tocsr(self) -> sp.csr_matrix:
        """The same matrix in CSR, column indices sorted in each row."""
        A = self.tosparse().tocsr()
        A.sort_indices()
        return A


def blocks_to_bsr(pairs: NearPairs, blocks: np.ndarray, dofs: np.ndarray, ndofs: np.ndarray,
                  shape: tuple[int, int]) -> BlockSparse:
    """The (3M, 3N) block-sparse matrix of per-pair element blocks (P, nmax, 3, 3), the
    blocks of each (target, dof) summed, made in O(P nmax) without sorting."""
    elem, ndofs = kernel_input(pairs.elem, np.int64), kernel_input(ndofs, np.int64)
    dofs, ptr = kernel_input(dofs, np.int64), kernel_input(pairs.ptr, np.int64)
    slots = np.empty((pairs.size, dofs.shape[1]), dtype=np.int64)
    indptr, indices = pair_block_slots(ptr, elem, dofs, ndofs, shape[1] // 3, slots)
    data = np.zeros((indices.size, 3, 3))
    pair_block_sum(ptr, elem, ndofs, kernel_input(slots, np.int64),
                   kernel_input(blocks, np.float64), data)
    return BlockSparse(kernel_input(indptr, np.int64), kernel_input(indices, np.int64),
                       kernel_input(data, np.float64), shape)


# -- the operator interface ---------------------------------------------------------------
def stored_dtype(options: BemOptions) -> type:
    """The dtype a backend stores a dense matrix in: float32 where
    ``options.single_precision`` (applied in double by :func:`stored_apply`), else float64."""
    return np.float32 if options.single_precision else np.float64


def stored_apply(A: np.ndarray, f: np.ndarray) -> np.ndarray:
    """A f for a stored (3M, 3N) matrix and a density f (N, 3) -> (M, 3): numpy's product in
    float64, :func:`~vesifem.bem.point_sum.mixed_matvec` (double-precision products and sums
    of the float32 entries, so that a Krylov method sees a linear map) in float32."""
    x = np.ascontiguousarray(f, dtype=np.float64).ravel()
    if A.dtype == np.float64:
        return (A @ x).reshape(-1, 3)
    out = np.empty(A.shape[0])
    mixed_matvec(A, x, out)
    return out.reshape(-1, 3)


class SingleLayerOperator(ABC):
    """The single layer at one geometry (see the module docstring).

    Attributes:
        layer: the :class:`~vesifem.bem.single_layer.SingleLayer` (geometry, quadrature).
        timings: seconds of the set-up steps.
    """

    def __init__(self, layer: SingleLayer):
        self.layer = layer
        self.timings: dict[str, float] = {}
        self._near: sp.csr_matrix | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.layer.shape

    @abstractmethod
    def apply(self, f: np.ndarray) -> np.ndarray:
        """Velocities (M, 3) at the collocation points for the density f (N, 3)."""

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """G x for a flat node-major (3N,) vector."""
        return self.apply(np.asarray(x).reshape(-1, 3)).ravel()

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return self.matvec(x)

    def matmat(self, W: np.ndarray) -> np.ndarray:
        """G W for k flat node-major columns W (3N, k) -> (3M, k).

        Where the backend stores its matrix (:attr:`stores_matrix`), BLAS products in the
        stored precision (in float32 for the default single-precision matrix: 2^-24
        relative per rounding, for preconditioners, not the Krylov operator itself); else
        k applies."""
        return np.column_stack([self.matvec(W[:, j]) for j in range(W.shape[1])])

    @property
    def stores_matrix(self) -> bool:
        """Whether the backend holds its matrix: :meth:`matmat` is then one pass over it."""
        return False

    def dense(self) -> np.ndarray | None:
        """The (3M, 3N) matrix where the backend stores one, else None."""
        return None

    def storage(self) -> np.ndarray | None:
        """The array that holds the stored matrix, for the next geometry's ``buffer``."""
        return None

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the operator's matrices."""
        return 0

    def _pairs(self, ratio: float) -> NearPairs:
        L = self.layer
        return near_pairs(L.targets, L.centre, L.diam, ratio, L.data[1], L.data[2])

    def near_matrix(self) -> sp.csr_matrix:
        """The exact integrals over the elements within ``preconditioner_ratio`` diameters of
        each target, as a sparse (3M, 3N) matrix: the local part of the operator."""
        if self._near is None:
            t0 = time.perf_counter()
            pairs = self._pairs(self.layer.options.preconditioner_ratio)
            self._near = blocks_to_bsr(pairs, self.layer.pair_blocks(pairs.ptr, pairs.elem),
                                       self.layer.data[1], self.layer.data[2],
                                       self.shape).tocsr()
            self.timings["near_matrix"] = time.perf_counter() - t0
        return self._near


class DenseBackend(SingleLayerOperator):
    """The full quadrature as a dense matrix, in single precision where
    ``BemOptions.single_precision`` (applied with double-precision products and sums).

    Args:
        layer: the single layer.
        buffer: optional (3M, 3N) array of the stored precision to assemble into (reused
            across steps).
    """

    def __init__(self, layer: SingleLayer, buffer: np.ndarray | None = None):
        super().__init__(layer)
        t0 = time.perf_counter()
        dtype = stored_dtype(layer.options)
        if buffer is None or buffer.shape != layer.shape or buffer.dtype != dtype:
            buffer = np.empty(layer.shape, dtype=dtype)
        self.G = layer.matrix(out=buffer)
        self.timings["assembly"] = time.perf_counter() - t0

    def apply(self, f: np.ndarray) -> np.ndarray:
        return stored_apply(self.G, f)

    def matmat(self, W: np.ndarray) -> np.ndarray:
        return np.asarray(self.G @ np.asarray(W, dtype=self.G.dtype), dtype=np.float64)

    @property
    def stores_matrix(self) -> bool:
        return True

    def dense(self) -> np.ndarray:
        return self.G

    def storage(self) -> np.ndarray:
        return self.G

    @property
    def memory_bytes(self) -> int:
        return int(self.G.nbytes)


class _PointSumBackend(SingleLayerOperator):
    """Shared part of the point-sum backends: density points, weights and the sparse
    near-field correction (exact minus point sum) within ``correction_ratio`` diameters, as
    a (3M, 3N) sparse matrix in double precision."""

    def __init__(self, layer: SingleLayer):
        super().__init__(layer)
        L = layer
        t0 = time.perf_counter()
        self.sources = L.targets  # dof j's point: node j, or the limit point of control j
        W = L.element_weights()
        self.weights = np.zeros(L.surface.n_dofs)
        dofs, ndofs = L.data[1], L.data[2]
        valid = np.arange(dofs.shape[1])[None, :] < ndofs[:, None]
        np.add.at(self.weights, dofs[valid], W[valid])
        pairs = self._pairs(L.options.correction_ratio)
        exact = L.pair_blocks(pairs.ptr, pairs.elem)
        t1 = time.perf_counter()
        pair_point_subtract(L.green, L.targets, self.sources, pairs.ptr, pairs.elem, dofs,
                            ndofs, W, True, L.scale, exact)  # exact - point sum
        self.pairs = pairs
        # exact - point sum, the pairs' blocks summed per (row, column)
        self.correction = blocks_to_bsr(pairs, exact, dofs, ndofs, self.shape)
        self.n_pairs = pairs.size
        self.timings.update(near_quadrature=t1 - t0, correction=time.perf_counter() - t1)

    def correct(self, f: np.ndarray, u: np.ndarray) -> np.ndarray:
        """u (M, 3) += the near-field correction applied to f (N, 3); returns u."""
        return self.correction.apply(f, u)

    @property
    def memory_bytes(self) -> int:
        return self.correction.nbytes


class CorrectedBackend(_PointSumBackend):
    """Point sum plus sparse near-field correction (see the module docstring).

    Args:
        layer: the single layer.
        store_kernel: keep the point sum's symmetric kernel matrix
            (:class:`~vesifem.bem.symmetric.SlabSymmetric`: 18 N² bytes in single
            precision, ``BemOptions.single_precision``, applied in double; 36 N² in double)
            instead of evaluating the N² kernels at every apply.
        buffer: optional flat array of that length and precision to fill (reused across
            steps).
    """

    def __init__(self, layer: SingleLayer, store_kernel: bool = True,
                 buffer: np.ndarray | None = None):
        super().__init__(layer)
        self.S: SlabSymmetric | None = None
        # the weights per flat node-major entry: S diag(w3) is the point sum
        self.w3 = np.repeat(self.weights, 3)
        if store_kernel:
            t0 = time.perf_counter()
            # each entry the rounded scale G(x_i, x_j) (2^-24 relative in float32)
            self.S = SlabSymmetric(layer.green, self.sources, layer.scale,
                                   stored_dtype(layer.options), buffer)
            self.timings["kernel_matrix"] = time.perf_counter() - t0

    def apply(self, f: np.ndarray) -> np.ndarray:
        f = np.ascontiguousarray(f, dtype=np.float64).reshape(-1, 3)
        if self.S is not None:
            u = self.S.matvec(self.w3 * f.ravel()).reshape(-1, 3)
        else:
            u = np.empty((self.layer.targets.shape[0], 3))
            kernel_apply(self.layer.green, self.layer.targets, self.sources, self.weights, f,
                         True, self.layer.scale, u)
        return self.correct(f, u)

    def matmat(self, W: np.ndarray) -> np.ndarray:
        if self.S is None:
            return super().matmat(W)
        W = np.asarray(W, dtype=np.float64)
        return np.asarray(self.S.matmat(self.w3[:, None] * W), dtype=np.float64) \
            + self.correction.tosparse() @ W

    @property
    def stores_matrix(self) -> bool:
        return self.S is not None

    def dense(self) -> np.ndarray | None:
        """The operator's (3M, 3N) matrix in double precision (its entries exactly: the
        stored kernels times the weights, plus the correction), made on each call."""
        if self.S is None:
            return None
        A = self.S.toarray().astype(np.float64)
        A *= self.w3[None, :]
        C = self.correction.tosparse().tocoo()
        np.add.at(A, (C.row, C.col), C.data)
        return A

    def storage(self) -> np.ndarray | None:
        return None if self.S is None else self.S.buffer

    @property
    def memory_bytes(self) -> int:
        return super().memory_bytes + (0 if self.S is None else self.S.nbytes)


class FmmBackend(_PointSumBackend):
    """Point sum by fmm3dpy plus sparse near-field correction (see the module docstring).

    Raises:
        ImportError: fmm3dpy is not installed (scripts/setup.sh installs it).
    """

    def __init__(self, layer: SingleLayer):
        import fmm3dpy  # noqa: F401  (fail here, before the correction is built)

        super().__init__(layer)

    def apply(self, f: np.ndarray) -> np.ndarray:
        L = self.layer
        f = np.ascontiguousarray(f, dtype=np.float64).reshape(-1, 3)
        wf = self.weights[:, None] * f
        u = fmm_point_sum(self.sources, wf, L.wall, L.options.fmm_eps) * (L.scale * 8 * np.pi)
        return self.correct(f, u)


def fmm_point_sum(y: np.ndarray, F: np.ndarray, wall: bool, eps: float) -> np.ndarray:
    """u_i = Σ_{j≠i} G(y_i, y_j) F_j / (8π) at the sources themselves, by fmm3dpy (G the
    Oseen or Blake tensor of :mod:`vesifem.bem.green`; the module docstring gives the wall's
    representation). Args: y (N, 3) points, F (N, 3) forces; returns (N, 3)."""
    import fmm3dpy

    n = y.shape[0]
    if not wall:
        out = fmm3dpy.stfmm3d(eps=eps, sources=np.ascontiguousarray(y.T), stoklet=F.T.copy(),
                              ifppreg=1)
        return np.asarray(out.pot).reshape(3, n).T.copy()
    W = WALL_AXIS
    h = y[:, W]
    ystar = y.copy()
    ystar[:, W] = -h
    Ft = F.copy()
    Ft[:, W] = -F[:, W]
    src = np.ascontiguousarray(np.vstack([y, ystar]).T)
    st = fmm3dpy.stfmm3d(eps=eps, sources=src, stoklet=np.vstack([F, -Ft]).T.copy(),
                         targets=np.ascontiguousarray(y.T), ifppregtarg=1)
    u = np.asarray(st.pottarg).reshape(3, n).T.copy()
    # the Stokes FMM skips a source sitting on a target (the target's own Stokeslet); its
    # image is never on a target (y_W > 0) and is removed below with the rest of the self
    # term's image
    lap = fmm3dpy.lfmm3d(eps=eps, sources=np.ascontiguousarray(ystar.T),
                         charges=np.ascontiguousarray(2.0 * F[:, W]),
                         dipvec=np.ascontiguousarray((-2.0 * h[:, None] * Ft).T),
                         targets=np.ascontiguousarray(y.T), pgt=2)
    # lfmm3d returns Σ (q/r + ...)/(4π): φ/(4π). The harmonic part enters with the 1/8π of
    # the Stokes sum, (x_W ∇φ - e_W φ)/8π = (x_W ∇pot - e_W pot)/2, pot = φ/4π.
    pot = np.asarray(lap.pottarg).reshape(n)
    grad = np.asarray(lap.gradtarg).reshape(3, n).T
    u += 0.5 * h[:, None] * grad
    u[:, W] -= 0.5 * pot
    self_image_apply(y, np.ones(n), np.ascontiguousarray(F), 1.0 / (8 * np.pi), u)
    return u


# -- choosing a backend ---------------------------------------------------------------------
def fmm_available() -> bool:
    try:
        import fmm3dpy  # noqa: F401
    except ImportError:
        return False
    return True


def kernel_fits(n: int, options: BemOptions) -> bool:
    """Whether the corrected backend's symmetric kernel matrix of n dofs, in the stored
    precision (:func:`stored_dtype`; about 18 N² bytes in float32, 36 N² in float64:
    :func:`~vesifem.bem.symmetric.symmetric_entries`), fits ``options.kernel_bytes_max``."""
    itemsize = np.dtype(stored_dtype(options)).itemsize
    return itemsize * symmetric_entries(n) <= options.kernel_bytes_max


def stored_matrix_bytes(n: int, options: BemOptions) -> int:
    """Bytes of the matrix that the backend a scene gets for n dofs
    (:func:`resolve_backend`) stores, in the stored precision: the (3N)² quadrature matrix of
    ``dense``, the symmetric kernel storage of ``corrected`` while it fits
    ``kernel_bytes_max`` (:func:`kernel_fits`), else 0 (matrix-free, ``fmm``). Equal to the
    ``storage()`` array's bytes of the operator built (tests/test_bem_backends.py)."""
    backend = resolve_backend(n, options)
    itemsize = np.dtype(stored_dtype(options)).itemsize
    if backend == "dense":
        return itemsize * (3 * n) ** 2
    if backend == "corrected" and kernel_fits(n, options):
        return itemsize * symmetric_entries(n)
    return 0


def resolve_backend(n: int, options: BemOptions) -> str:
    """The backend a scene gets for n dofs: the named one, or for "auto" the dense
    quadrature below ``auto_dense_max`` dofs, the corrected point sum (stored kernel while it
    fits ``kernel_bytes_max``, then matrix-free) up to ``auto_fmm_min`` dofs, and the FMM
    beyond (where fmm3dpy is installed)."""
    name = options.backend
    if name != "auto":
        return name
    if n <= options.auto_dense_max:
        return "dense"
    if n >= options.auto_fmm_min and fmm_available():
        return "fmm"
    return "corrected"


def make_single_layer(surface: BemSurface, points: np.ndarray, wall: bool, viscosity: float,
                      options: BemOptions, buffer: np.ndarray | None = None
                      ) -> SingleLayerOperator:
    """The single layer of ``surface`` at ``points`` (N, 3) with the backend of
    ``options.backend`` (:func:`resolve_backend`); ``buffer`` a reusable array for the
    backends that store their matrix (a previous operator's :meth:`storage`)."""
    layer = surface.single_layer(points, wall, viscosity, options)
    name = resolve_backend(surface.n_dofs, options)
    if name == "dense":
        return DenseBackend(layer, buffer)
    if name == "corrected":
        return CorrectedBackend(layer, kernel_fits(surface.n_dofs, options), buffer)
    if name == "fmm":
        return FmmBackend(layer)
    raise ValueError(f"unknown single-layer backend {name!r} (auto, dense, corrected, fmm)")


BACKENDS = ("auto", "dense", "corrected", "fmm")
