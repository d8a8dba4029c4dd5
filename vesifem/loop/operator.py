"""The Loop-subdivision membrane operator (the paper's discretisation, Boedec, Leonetti & Jaeger,
J. Comput. Phys. 342, 117 (2017), with the thin-shell Loop elements of Cirak & Ortiz 2000).

Points are Loop *control points*; the membrane is their limit surface. Every nodal field is a
vector of Loop-basis coefficients: the force density field is f(x) = Σ_a N_a(x) f_a, and the
tension field γ(x) = Σ_a N_a(x) γ_a uses the same basis (equal-order tension, as in the paper).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from vesifem.geometry.arrays import kernel_input
from vesifem.geometry.mesh import SurfaceMesh
from vesifem.loop import kernels
from vesifem.loop.patches import LoopElements, build_elements
from vesifem.loop.quadrature import LoopQuadrature, build_quadrature
from vesifem.loop.subdivision import limit_matrix
from vesifem.operators import MassSolver, SurfaceOperator, SurfaceState

logger = logging.getLogger(__name__)


class _Scatter:
    """Fast assembly of element matrices (E, n, n) into CSR with a fixed sparsity pattern."""

    def __init__(self, patch: np.ndarray, psize: np.ndarray, n_rows: int, block: int = 1):
        E, nmax = patch.shape
        valid = np.arange(nmax)[None, :] < psize[:, None]
        r = np.broadcast_to(patch[:, :, None], (E, nmax, nmax))
        c = np.broadcast_to(patch[:, None, :], (E, nmax, nmax))
        mask = valid[:, :, None] & valid[:, None, :]
        if block == 1:
            rows, cols = r[mask], c[mask]
            self.mask = mask
        else:
            mask = np.broadcast_to(mask[..., None], (E, nmax, nmax, block))
            rows = np.broadcast_to(r[..., None], mask.shape)[mask]
            cols = (block * np.broadcast_to(c[..., None], mask.shape)
                    + np.arange(block)[None, None, None, :])[mask]
            self.mask = mask
        key = rows * (block * n_rows) + cols
        uniq, self.inv = np.unique(key, return_inverse=True)
        ur, uc = uniq // (block * n_rows), uniq % (block * n_rows)
        self.shape = (n_rows, block * n_rows)
        pattern = sp.csr_matrix((np.arange(uniq.size, dtype=np.float64), (ur, uc)),
                                shape=self.shape)
        self.indptr, self.indices = pattern.indptr, pattern.indices
        self.order = pattern.data.astype(np.int64)  # position in `uniq` of each CSR entry

    def __call__(self, values: np.ndarray) -> sp.csr_matrix:
        summed = np.bincount(self.inv, weights=values[self.mask], minlength=self.order.size)
        return sp.csr_matrix((summed[self.order], self.indices, self.indptr), shape=self.shape)


class LoopOperator(SurfaceOperator):
    """Loop-subdivision bending, mass and divergence operators on a closed control mesh.

    Args:
        mesh: flat control mesh; no triangle may touch two extraordinary vertices (subdivide
            once with :func:`vesifem.loop.subdivide` otherwise).
        kappa: bending modulus.
        degree: polynomial degree of the triangle rule on each (sub-)patch (default 6, 12
            points).
        levels: sub-patch levels at elements with an extraordinary vertex (default 4).
    """

    def __init__(self, mesh: SurfaceMesh, kappa: float = 1.0, degree: int = 6, levels: int = 4):
        super().__init__(mesh, kappa)
        t0 = time.perf_counter()
        self.elements: LoopElements = build_elements(mesh)
        self.quadrature: LoopQuadrature = build_quadrature(self.elements, degree, levels)
        el, q = self.elements, self.quadrature
        self._args = (el.patch, el.patch_size, q.offsets, q.weights, q.basis, q.basis_row)
        self._mass_scatter = _Scatter(el.patch, el.patch_size, mesh.n_points)
        self._div_scatter_: _Scatter | None = None  # built on first use
        self.L = limit_matrix(mesh)
        self._L_lu = sla.splu(sp.csc_matrix(self.L))
        self.setup_seconds = time.perf_counter() - t0
        logger.debug("Loop operator: %d elements (%d irregular), %d quadrature points, %.2f s",
                     el.n_elements, int((el.irregular >= 0).sum()), q.weights.size,
                     self.setup_seconds)

    def _div_scatter(self) -> _Scatter:
        if self._div_scatter_ is None:
            el = self.elements
            self._div_scatter_ = _Scatter(el.patch, el.patch_size, self.n_nodes, block=3)
        return self._div_scatter_

    def _kernel_points(self, points) -> np.ndarray:
        """The checked control points (N, 3) as the Loop kernels take them (read-only, C
        order: :func:`~vesifem.geometry.arrays.kernel_input`), so that each kernel compiles
        once whatever array the caller has (a refit returns F order)."""
        return kernel_input(self._check(points))

    @property
    def tension_nodes(self) -> np.ndarray:
        return np.arange(self.n_nodes)

    def evaluate(self, points, divergence: bool = True) -> SurfaceState:
        X = self._kernel_points(points)
        energy, grad, Me, De, _ = kernels.element_arrays(X, *self._args, self.kappa, True,
                                                         True, divergence, False)
        M = self._mass_scatter(Me)
        D = self._div_scatter()(De) if divergence else sp.csr_matrix((self.n_nodes,
                                                                     3 * self.n_nodes))
        solver = MassSolver(M)
        force = -solver.solve(grad)
        return SurfaceState(X, float(energy), grad, force, M, D, solver)

    def energy(self, points) -> float:
        X = self._kernel_points(points)
        e = kernels.element_arrays(X, *self._args, self.kappa, False, False, False, False)[0]
        return float(e)

    def energy_gradient(self, points) -> np.ndarray:
        X = self._kernel_points(points)
        return kernels.element_arrays(X, *self._args, self.kappa, True, False, False,
                                      False)[1]

    def stiffness(self, points) -> sp.csr_matrix:
        """(N, N) Laplace-Beltrami stiffness ∫∇sN_a·∇sN_b dS of the limit surface."""
        X = self._kernel_points(points)
        Ke = kernels.element_arrays(X, *self._args, self.kappa, False, False, False, True)[4]
        return self._mass_scatter(Ke)

    def bending_hessian(self, points) -> sp.csr_matrix:
        """(N, N) K₂ = ∫ Δs N_a Δs N_b dS of the limit surface: the principal part of the
        bending energy's Hessian (κ K₂ ⊗ I3), which the semi-implicit schemes linearise the
        force with (B = M⁻¹K₂). The mixed form K M⁻¹K of the finite-element operators
        underestimates it on mesh-scale modes of the smooth Loop basis (K M⁻¹K is the
        Hessian of the L² projection of Δs x onto the basis; generalized eigenvalues of K₂
        against it up to 2.7 at 642 control points), and SBDF2 is unstable at large steps
        where the true stiffness exceeds the implicit one by more than 1/3 (its Ca = 0
        relaxation blew up: tests/test_dynamics.py)."""
        X = self._kernel_points(points)
        return self._mass_scatter(kernels.laplacian_arrays(X, *self._args))

    # -- limit surface ---------------------------------------------------------------------
    def surface_points(self, points) -> np.ndarray:
        """Limit positions of the control vertices, L X."""
        return self.L @ self._check(points)

    def fit_control_points(self, surface_points) -> np.ndarray:
        """Control points whose limit vertices are ``surface_points`` (solves L X = P)."""
        return self._L_lu.solve(self._check(surface_points))

    def control_net(self, surface_points) -> np.ndarray:
        """The control points of the limit vertices ``surface_points``: in long shear runs
        their net distorts around a valence-5 vertex well before the limit vertices do
        (README, "`loop` in long shear runs")."""
        return self.fit_control_points(surface_points)

    def values_at_nodes(self, coefficients: np.ndarray) -> np.ndarray:
        return self.L @ np.asarray(coefficients)

    def coefficients_from_values(self, values: np.ndarray) -> np.ndarray:
        return self._L_lu.solve(np.asarray(values, dtype=np.float64))

    def values_matrix(self) -> sp.csr_matrix:
        """The limit matrix L: values at the limit vertices = L × coefficients."""
        return self.L

    def tension_at_nodes(self, gamma: np.ndarray) -> np.ndarray:
        """Values of the tension field (Loop coefficients γ) at the limit vertices."""
        return self.values_at_nodes(gamma)

    def bem_surface(self):
        """Loop elements for the single layer: density dofs are the Loop coefficients,
        collocation points the limit positions of the control vertices."""
        from vesifem.bem import BemSurface

        return BemSurface.from_loop(self.elements, self.L)

    def quadrature_points(self, points):
        """Positions (Q, 3), area weights (Q,), normals (Q, 3), H and K (Q,) at the
        quadrature points of the limit surface."""
        return kernels.surface_quadrature(self._kernel_points(points), *self._args)

    def area_volume(self, points) -> tuple[float, float]:
        """Area and enclosed volume of the limit surface (by the quadrature)."""
        pos, wj, nrm, _, _ = self.quadrature_points(points)
        return float(wj.sum()), float(np.einsum("qk,qk,q->", pos, nrm, wj) / 3.0)
