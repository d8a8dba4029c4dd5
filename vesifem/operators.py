"""The common interface of the membrane operators (bending force, mass, surface divergence).

``make_operator(name, mesh, kappa=1.0)`` returns an object with

* ``energy(points) -> float``: the discrete Helfrich energy (κ/2)∫(2H)² dS;
* ``energy_gradient(points) -> (N, 3)``: ∂E/∂X;
* ``force(points) -> (N, 3)``: the nodal bending force density on the fluid, f = -M⁻¹ ∂E/∂X;
* ``mass(points)``: the (N, N) scalar mass matrix M (scipy CSR) of the velocity space;
* ``divergence(points)``: the (n_t, 3N) surface-divergence matrix D (node-major columns), with
  D_{a,(b,k)} = ∫ q_a ∇s·(φ_b e_k) dS;
* ``tension_force(points, gamma) -> (N, 3)``: f^γ = -M⁻¹Dᵀγ;
* ``surface_points(points) -> (N, 3)``: where the nodes' values live on the surface;
* ``evaluate(points) -> SurfaceState``: all of the above at one geometry, computed once.

What "points" means depends on the operator. For the finite-element operators ("fem-p1",
"fem-p1-lumped", "fem-p2") they are the mesh nodes, which lie on the surface. For "loop" they
are the Loop *control points*: the surface is their limit surface, which does not pass through
them; ``surface_points`` gives the limit positions of the control vertices (L X with the sparse
limit matrix L), ``fit_control_points`` inverts that map (a sparse solve), and every nodal field
(force, velocity) is a vector of coefficients of the Loop basis, whose values at the limit
vertices are again L times the coefficients.

Conventions (signs, factors): :mod:`vesifem.conventions`.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from vesifem import linalg
from vesifem.geometry.measures import area_volume_with_gradients
from vesifem.geometry.mesh import SurfaceMesh, edge_node_parents


class MassSolver:
    """Solves M x = b for the scalar mass matrix, for (N,) or (N, 3) right-hand sides.

    A diagonal (lumped) M is divided out. Otherwise the default is scipy's conjugate
    gradients with a Jacobi preconditioner to relative residual ``rtol`` (mass matrices are
    well conditioned: about 60 for Loop, 4 for P1, independent of the mesh size, so CG needs a
    fixed number of iterations); ``method="direct"`` factorises M with SuperLU instead.

    Args:
        M: sparse symmetric positive definite (N, N).
        method: "cg" or "direct".
        rtol: relative residual of the CG solves.
    """

    def __init__(self, M: sp.spmatrix, method: str = "cg", rtol: float = 1e-11):
        self.M = sp.csr_matrix(M)
        self.rtol = float(rtol)
        diag = self.M.diagonal()
        self._lu = None
        self._diag = None
        self._jacobi = None
        if (self.M - sp.diags(diag)).count_nonzero() == 0:  # lumped: a diagonal solve
            self._diag = diag
        elif method == "direct":
            self._lu = sla.splu(sp.csc_matrix(self.M), permc_spec="MMD_AT_PLUS_A",
                                diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        elif method == "cg":
            self._jacobi = sp.diags(1.0 / diag)
        else:
            raise ValueError(f"unknown mass solver method {method!r}")
        self.iterations = 0

    @property
    def diagonal(self) -> np.ndarray | None:
        """(N,) the diagonal of a lumped (diagonal) M, else None."""
        return self._diag

    @property
    def is_direct(self) -> bool:
        """True when a solve is exact (diagonal or factorised M), not an iterative CG."""
        return self._diag is not None or self._lu is not None

    def _cg(self, b: np.ndarray) -> np.ndarray:
        r = linalg.cg(self.M, b, self.rtol, M=self._jacobi, maxiter=10 * b.size)
        if r.info != 0:
            raise linalg.KrylovError(f"the mass-matrix CG did not converge (info={r.info}, "
                                     f"relative residual {r.residual:.1e})")
        self.iterations += r.iterations
        return r.x

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        if self._diag is not None:
            return b / (self._diag[:, None] if b.ndim == 2 else self._diag)
        if self._lu is not None:
            return self._lu.solve(b)
        if b.ndim == 1:
            return self._cg(b)
        return np.stack([self._cg(b[:, k]) for k in range(b.shape[1])], axis=1)


@dataclass(frozen=True, eq=False)
class SurfaceState:
    """Membrane operators evaluated at one geometry.

    Attributes:
        points: (N, 3) the operator's points (control points for Loop).
        energy: discrete bending energy.
        gradient: (N, 3) ∂E/∂X.
        force: (N, 3) bending force density on the fluid, -M⁻¹∂E/∂X.
        mass: (N, N) scalar mass matrix.
        divergence: (n_t, 3N) surface divergence D.
        solver: the factorised mass matrix.
    """

    points: np.ndarray
    energy: float
    gradient: np.ndarray
    force: np.ndarray
    mass: sp.csr_matrix
    divergence: sp.csr_matrix
    solver: MassSolver

    def tension_force(self, gamma: np.ndarray) -> np.ndarray:
        """f^γ = -M⁻¹Dᵀγ (N, 3) for tensions γ (n_t,)."""
        return -self.solver.solve((self.divergence.T @ np.asarray(gamma)).reshape(-1, 3))

    def tension_force_operator(self) -> sla.LinearOperator:
        """γ (n_t,) -> f^γ flattened (3N,), as a LinearOperator."""
        nt, n3 = self.divergence.shape
        return sla.LinearOperator((n3, nt), matvec=lambda g: self.tension_force(g).ravel(),
                                  dtype=np.float64)


class SurfaceOperator(abc.ABC):
    """Base class of the membrane operators (see the module docstring)."""

    name: str = ""

    def __init__(self, mesh: SurfaceMesh, kappa: float = 1.0):
        if not kappa > 0:
            raise ValueError(f"bending modulus kappa must be > 0, got {kappa!r}")
        self.mesh = mesh
        self.kappa = float(kappa)

    @property
    def n_nodes(self) -> int:
        return self.mesh.n_points

    @property
    @abc.abstractmethod
    def tension_nodes(self) -> np.ndarray:
        """(n_t,) mesh nodes carrying a tension unknown."""

    @abc.abstractmethod
    def evaluate(self, points: np.ndarray, divergence: bool = True) -> SurfaceState:
        """Everything at one geometry."""

    def _check(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        if p.shape != (self.n_nodes, 3):
            raise ValueError(f"points must have shape ({self.n_nodes}, 3), got {p.shape}")
        if not np.isfinite(p).all():
            raise FloatingPointError("non-finite node coordinates (NaN or inf)")
        return p

    def energy(self, points) -> float:
        return self.evaluate(points, divergence=False).energy

    def energy_gradient(self, points) -> np.ndarray:
        return self.evaluate(points, divergence=False).gradient

    def force(self, points) -> np.ndarray:
        return self.evaluate(points, divergence=False).force

    def mass(self, points) -> sp.csr_matrix:
        return self.evaluate(points, divergence=False).mass

    def divergence(self, points) -> sp.csr_matrix:
        return self.evaluate(points).divergence

    def tension_force(self, points, gamma) -> np.ndarray:
        return self.evaluate(points).tension_force(gamma)

    @abc.abstractmethod
    def stiffness(self, points) -> sp.csr_matrix:
        """(N, N) Laplace-Beltrami stiffness matrix K (∫∇sφ_a·∇sφ_b dS) of the velocity space;
        -M⁻¹K X is the curvature vector, M⁻¹KM⁻¹K the discrete bi-Laplacian."""

    def bending_hessian(self, points) -> sp.csr_matrix | None:
        """(N, N) the principal part K₂ of the bending energy's Hessian (κ K₂ ⊗ I3) where
        the operator's basis has one (``∫Δsφ_aΔsφ_b dS`` needs a C1 basis: Loop), or None:
        the semi-implicit schemes then use the mixed form K M⁻¹K (finite elements)."""
        return None

    def tension_mass(self, points) -> sp.csr_matrix:
        """(n_t, n_t) mass matrix of the tension space (the velocity mass matrix when the
        tension uses the same space)."""
        return self.mass(points)

    def surface_points(self, points) -> np.ndarray:
        """Positions on the surface of the nodal values (the nodes themselves for FE)."""
        return self._check(points)

    def conserved_measures(self, points) -> tuple[float, float, np.ndarray, np.ndarray]:
        """(A, V, ∂A/∂points, ∂V/∂points (N, 3)): the total area and the enclosed volume that
        the dynamics conserves, and their gradients with respect to the operator's points.

        Both are those of the (flat or curved) triangles through :meth:`surface_points`, for
        every operator: for the finite-element operators the area is also the one their
        tension constrains (the sum of the tension mass matrix). For Loop it is not (the
        tension holds the limit surface's area, 0.5 % larger at 642 nodes), but restoring
        the limit surface's area and volume instead was measured not to help its long runs
        (642 control points, wall shear at Ca = 2: still no transition by γ̇t = 5.25, where
        the P1 operator's t_tr is 4.71) and drifts the flat reduced volume that the
        diagnostics report (+2.4e-3 over a t = 2 relaxation at 162 nodes), so Loop keeps the
        flat measures.
        """
        A, V, gA, gV = area_volume_with_gradients(self.surface_points(points),
                                                  self.mesh.triangles)
        L = self.values_matrix()
        return A, V, np.asarray(L.T @ gA), np.asarray(L.T @ gV)

    def fit_control_points(self, surface_points) -> np.ndarray:
        """Inverse of :meth:`surface_points` (identity for FE operators)."""
        return self._check(surface_points)

    def control_net(self, surface_points) -> np.ndarray | None:
        """(N, 3) points of a control net that carries the discretisation besides the
        surface points, on the mesh's triangles, or None (finite elements: the nodes lie on
        the surface). What :class:`~vesifem.dynamics.monitor.Monitor` also checks the
        ``[stop] min_angle`` floor on."""
        return None

    def values_at_nodes(self, coefficients: np.ndarray) -> np.ndarray:
        """Values of a nodal field at :meth:`surface_points` (identity for FE operators)."""
        return np.asarray(coefficients)

    def coefficients_from_values(self, values: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`values_at_nodes`."""
        return np.asarray(values)

    def values_matrix(self) -> sp.csr_matrix:
        """(N, N) sparse V with values_at_nodes(c) = V c (the identity for FE operators)."""
        return sp.eye(self.n_nodes, format="csr")

    def tension_at_nodes(self, gamma: np.ndarray) -> np.ndarray:
        """(N,) values of the tension field γ (n_t,) at every mesh node: the tension nodes
        carry their own; edge nodes of 6-node meshes (P1 tension on P2 geometry) the mean of
        their edge's two vertices."""
        out = np.full(self.n_nodes, np.nan)
        out[self.tension_nodes] = gamma
        if self.mesh.order == 2:
            node, i, j = edge_node_parents(self.mesh.triangles)
            out[node] = 0.5 * (out[i] + out[j])
        return out

    def bem_surface(self):
        """The boundary-element surface (:class:`vesifem.bem.BemSurface`) of this operator:
        the mesh's P1/P2 elements for finite elements, collocated at the nodes."""
        from vesifem.bem import BemSurface

        return BemSurface.from_mesh(self.mesh)


@dataclass(frozen=True)
class OperatorTraits:
    """What a scene needs to know about an operator before building it.

    Attributes:
        mesh_order: 1 (3-node triangles) or 2 (6-node curved triangles).
        edge_flips: whether the operator can be rebuilt on the same nodes with flipped edges
            (:mod:`vesifem.geometry.flips`): the finite-element meshes (on 6-node meshes the
            flipped edge's node moves onto the curved surface); not Loop: a flip on a regular
            control mesh makes two valence-5 and two valence-7 vertices that share a
            triangle, which the patch evaluation refuses (tried with refitted control points:
            the demo at 642 control points stopped at γ̇t 4.75, after 298 flips, on that
            check).
    """

    mesh_order: int = 1
    edge_flips: bool = False


_TRAITS: dict[str, OperatorTraits] = {
    "loop": OperatorTraits(),
    "fem-p1": OperatorTraits(edge_flips=True),
    "fem-p1-lumped": OperatorTraits(edge_flips=True),
    "fem-p2": OperatorTraits(mesh_order=2, edge_flips=True),
}


def operator_traits(name: str) -> OperatorTraits:
    """The :class:`OperatorTraits` of operator ``name``."""
    if name not in _TRAITS:
        raise ValueError(f"unknown operator {name!r}; choose one of {available_operators()}")
    return _TRAITS[name]


_REGISTRY: dict[str, tuple[str, str, dict]] = {
    "loop": ("vesifem.loop.operator", "LoopOperator", {}),
    "fem-p1": ("vesifem.fem.bending", "FemBendingOperator", {"lumped": False, "order": 1}),
    "fem-p1-lumped": ("vesifem.fem.bending", "FemBendingOperator", {"lumped": True, "order": 1}),
    "fem-p2": ("vesifem.fem.bending", "FemBendingOperator", {"order": 2}),
}


def available_operators() -> list[str]:
    return list(_REGISTRY)


def make_operator(name: str, mesh: SurfaceMesh, kappa: float = 1.0, **options) -> SurfaceOperator:
    """Build the membrane operator ``name`` on ``mesh`` (see the module docstring).

    Args:
        name: one of :func:`available_operators` ("loop", "fem-p1", "fem-p1-lumped", "fem-p2").
        mesh: flat mesh for "loop" (the control mesh) and the P1 operators; a 6-node mesh for
            "fem-p2".
        kappa: bending modulus.
        options: operator-specific options (for "loop": ``degree``, ``levels`` of the
            quadrature).
    """
    import importlib

    if name not in _REGISTRY:
        raise ValueError(f"unknown operator {name!r}; choose one of {available_operators()}")
    module, cls, fixed = _REGISTRY[name]
    Op = getattr(importlib.import_module(module), cls)
    op = Op(mesh, kappa=kappa, **fixed, **options)
    op.name = name
    return op
