"""The single layer as an operator with interchangeable backends.

Every backend represents the same discrete operator, the collocated single layer
u(x_i) = (1/8πη) ∫_S G(x_i, y) f(y) dS(y) of :mod:`vesifem.bem.single_layer`, and offers

* ``apply(f)`` (N, 3) -> (M, 3) and ``matvec`` on flat node-major vectors;
* ``near_matrix()``: the sparse local part (the exact integrals over the elements within
  ``BemOptions.preconditioner_ratio`` element diameters of each target), from which the
  solvers build their preconditioners;
* ``dense()``: the (3M, 3N) matrix where the backend stores one, else None.

Backends:

* :class:`DenseBackend` - today's full quadrature, every (target, element) pair by the rules of
  :mod:`vesifem.bem.quadrature`, stored as a dense matrix (36 N² bytes in single precision,
  the default ``BemOptions.single_precision``, applied in double; 72 N² in double).
* :class:`CorrectedBackend` - a point sum over the density points (N² kernel evaluations,
  against 3·N·T ≈ 6 N² for the full quadrature) plus a sparse *near-field correction*: for the
  elements within ``correction_ratio`` diameters of a target, the exact element integral
  minus the point-sum terms it replaces. Point sum and correction are stored as one matrix
  where it fits (``kernel_bytes_max``; single precision as the dense backend's), else the
  kernels are evaluated matrix-free at every apply.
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
    kernel_apply,
    kernel_matrix,
    mixed_matvec,
    pair_add_dense,
    pair_apply,
    pair_point_blocks,
    self_image_apply,
)
from vesifem.bem.single_layer import BemOptions, BemSurface, SingleLayer
from vesifem.conventions import WALL_AXIS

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


def blocks_to_csr(pairs: NearPairs, blocks: np.ndarray, dofs: np.ndarray, ndofs: np.ndarray,
                  shape: tuple[int, int]) -> sp.csr_matrix:
    """The (3M, 3N) sparse matrix of per-pair element blocks (P, nmax, 3, 3) (duplicates
    summed)."""
    nmax = blocks.shape[1]
    d = dofs[pairs.elem]  # (P, nmax)
    valid = np.arange(nmax)[None, :] < ndofs[pairs.elem][:, None]
    k = np.arange(3)
    rows = 3 * pairs.target[:, None, None, None] + k[None, None, :, None]
    cols = 3 * d[:, :, None, None] + k[None, None, None, :]
    rows = np.broadcast_to(rows, blocks.shape)[valid]
    cols = np.broadcast_to(cols, blocks.shape)[valid]
    return sp.csr_matrix((blocks[valid].ravel(), (rows.ravel(), cols.ravel())), shape=shape)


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

        Where the backend stores its matrix, one BLAS product in the stored precision (in
        float32 for the default single-precision matrix: 2^-24 relative per rounding, for
        preconditioners, not the Krylov operator itself); else k applies."""
        A = self.dense()
        if A is not None:
            return np.asarray(A @ np.asarray(W, dtype=A.dtype), dtype=np.float64)
        return np.column_stack([self.matvec(W[:, j]) for j in range(W.shape[1])])

    def dense(self) -> np.ndarray | None:
        """The (3M, 3N) matrix if this backend stores it, else None."""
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
            self._near = blocks_to_csr(pairs, self.layer.pair_blocks(pairs.ptr, pairs.elem),
                                       self.layer.data[1], self.layer.data[2], self.shape)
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

    def dense(self) -> np.ndarray:
        return self.G

    @property
    def memory_bytes(self) -> int:
        return int(self.G.nbytes)


class _PointSumBackend(SingleLayerOperator):
    """Shared part of the point-sum backends: density points, weights and the sparse
    near-field correction (exact minus point sum) within ``correction_ratio`` diameters."""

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
        point = np.empty_like(exact)
        pair_point_blocks(L.green, L.targets, self.sources, pairs.ptr, pairs.elem, dofs, ndofs,
                          W, True, L.scale, point)
        exact -= point
        self.pairs, self.correction_blocks = pairs, exact  # exact - point sum, per pair
        self.n_pairs = pairs.size
        self.timings.update(near_quadrature=t1 - t0, correction=time.perf_counter() - t1)

    def correct(self, f: np.ndarray, u: np.ndarray) -> np.ndarray:
        """u (M, 3) += the near-field correction applied to f (N, 3); returns u."""
        L = self.layer
        pair_apply(self.pairs.ptr, self.pairs.elem, L.data[1], L.data[2],
                   self.correction_blocks, np.ascontiguousarray(f, dtype=np.float64), u)
        return u

    @property
    def memory_bytes(self) -> int:
        return int(self.correction_blocks.nbytes)


class CorrectedBackend(_PointSumBackend):
    """Point sum plus sparse near-field correction (see the module docstring).

    Args:
        layer: the single layer.
        store_kernel: keep the (3M, 3N) operator, point sum plus correction, as a matrix
            (36 N² bytes in single precision, ``BemOptions.single_precision``, applied in
            double; 72 N² in double) instead of evaluating the N² kernels at every apply.
        buffer: optional array of that shape and precision to fill with the matrix (reused
            across steps).
    """

    def __init__(self, layer: SingleLayer, store_kernel: bool = True,
                 buffer: np.ndarray | None = None):
        super().__init__(layer)
        self.K: np.ndarray | None = None
        if store_kernel:
            t0 = time.perf_counter()
            dtype = stored_dtype(layer.options)
            if buffer is None or buffer.shape != layer.shape or buffer.dtype != dtype:
                buffer = np.empty(layer.shape, dtype=dtype)
            # in float32 each entry is the rounded point-sum kernel plus its per-element
            # corrections, summed in float32 (a recursive sum of a few terms, error bound in
            # tests/test_bem_backends.py); 2^-24 relative per rounding
            kernel_matrix(layer.green, layer.targets, self.sources, self.weights, True,
                          layer.scale, buffer)
            pair_add_dense(self.pairs.ptr, self.pairs.elem, layer.data[1], layer.data[2],
                           self.correction_blocks, buffer)  # K is now the whole operator
            self.K = buffer
            self.timings["kernel_matrix"] = time.perf_counter() - t0

    def apply(self, f: np.ndarray) -> np.ndarray:
        f = np.ascontiguousarray(f, dtype=np.float64).reshape(-1, 3)
        if self.K is not None:
            return stored_apply(self.K, f)
        out = np.empty((self.layer.targets.shape[0], 3))
        kernel_apply(self.layer.green, self.layer.targets, self.sources, self.weights, f,
                     True, self.layer.scale, out)
        return self.correct(f, out)

    def dense(self) -> np.ndarray | None:
        return self.K

    @property
    def memory_bytes(self) -> int:
        return super().memory_bytes + (0 if self.K is None else int(self.K.nbytes))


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
    """Whether the dense (3N)² matrix of n dofs, in the stored precision (:func:`stored_dtype`:
    36 N² bytes in float32, 72 N² in float64), fits ``options.kernel_bytes_max``."""
    return 9 * np.dtype(stored_dtype(options)).itemsize * n * n <= options.kernel_bytes_max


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
    ``options.backend`` (:func:`resolve_backend`); ``buffer`` a reusable (3M, 3N) array for
    the backends that store a dense matrix."""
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
