"""The membrane velocity at one geometry: bending force, tension solve, single layer.

For node (or Loop control) points X:

* f^κ = -M⁻¹∂E/∂X (the operator's bending force density);
* u(x_i) = v∞(x_i) + Σ_j G_ij (f^κ + f^γ)_j at the collocation points x_i (nodes, or Loop
  limit vertices), G the single-layer matrix (Oseen or Blake, 1/8πη included);
* the membrane velocity field v = L⁻¹u (L = I for finite elements, the limit matrix for Loop);
* the tension γ makes the surface divergence of v vanish at every tension node,
  D v = 0, with f^γ = -M⁻¹Dᵀγ:

      (D L⁻¹ G M⁻¹ Dᵀ) γ = D L⁻¹ (v∞ + G f^κ) - α (A0/A - 1) a,

  solved by restarted GMRES (scipy) warm-started from the previous γ, to relative residual
  ``gmres_rtol`` (default :data:`GMRES_RTOL`, reported per step). The optional last term
  (``area_relaxation`` α, default 0; a = M_q 1 the nodal areas, A their sum, A0 the reference
  area) prescribes the divergence D v = α (A0/A - 1) a: every nodal area grows at the same
  relative rate, so the *total* area relaxes as dA/dt = α (A0 - A) (a global correction: the
  nodal areas are not driven back to their own initial values).

A scene builds only what it needs: no wall -> the Oseen kernel only; Ca = 0 -> no background
flow is evaluated.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from vesifem import linalg
from vesifem.bem import BemOptions
from vesifem.bem.backends import SingleLayerOperator, make_single_layer
from vesifem.conventions import FLOW_AXIS, WALL_AXIS
from vesifem.dynamics.regularize import vertex_normals
from vesifem.dynamics.semi_implicit import (
    COARSE_VELOCITY_MODES,
    CoarseCorrected,
    LaggedFactorisation,
    SaddleSystem,
    dense_lu,
    factorisation_cost,
    near_field_cost,
    near_field_lu,
    smooth_modes_or_none,
    tension_space,
    two_level,
)
from vesifem.operators import MassSolver, SurfaceOperator, SurfaceState

logger = logging.getLogger(__name__)


#: the semi-implicit saddle system: the dense-LU preconditioner up to this many nodes, the
#: sparse near-field LU (MUMPS) beyond. Measured (benchmarks/bench_backends.py, one thread,
#: 10-20 steps of the paper's set-up, both variants in the same conditions): at 642 nodes
#: the dense LU is 1.4x faster per step (0.52-0.59 s against 0.72-0.83 s), at 2562 the
#: near-field LU 1.2-1.3x (6.6-7.1 s against 8.7 s) with 1.14 GB peak RSS against 2.94 GB;
#: the boundary lies between, at their geometric mean
DENSE_LU_MAX = 1300

#: default tolerance of the Krylov solves. scipy's GMRES (1.10) stops on the preconditioned
#: residual |P r| <= rtol |P b|; with P a factorisation of (nearly) the same system that is
#: about the relative error of the solution, the velocity and tension, and the true residual
#: |r| / |b| can be much smaller (measured at 642 nodes, the paper's set-up, dense LU:
#: 4e-13-7e-11 at rtol 1e-8, 2e-7-8e-7 at 1e-6). A relative velocity error ε moves the nodes
#: by ε times the step's own displacement, at most ≈ 0.5 R0 (γ̇Δt ≤ 0.25 across a vesicle
#: of extent 2 R0): at 1e-6 that is 5e-7 R0, below 1 % of the tightest step tolerance used
#: (6.25e-5) and 0.1 % of the default ones. 1e-8 solved 100x tighter than that for ≈ 1.5x
#: the iterations (demo scene, 642 nodes, adaptive SBDF2 to γ̇t 5.5: 305 against 203 GMRES
#: iterations at the output steps, t_tr 4.7106559 against 4.7106568). The tension is less
#: accurate than the velocity: on the paper's set-up at 642 nodes the solutions at 1e-6 and
#: 1e-8 differ by 1.4e-7-5.4e-7 of max |v| in the velocity and 2.5e-5-2.8e-5 of max |γ| in
#: the tension (a scene that reports tensions more finely sets ``[model] gmres_rtol``)
GMRES_RTOL = 1e-6

#: the explicit schemes' tension solve: unpreconditioned up to this many nodes, preconditioned
#: by the near-field LU (built at every solve) beyond
TENSION_NEAR_FIELD_MIN = 3000


class SolverError(RuntimeError):
    """A linear or nonlinear solve failed to converge (the message says which)."""


@dataclass
class VelocityField:
    """Everything computed at one geometry.

    Attributes:
        velocity: (N, 3) membrane velocity coefficients (node velocities; Loop: coefficients).
        collocation_velocity: (N, 3) velocities at the collocation points.
        tension: (n_t,) γ.
        bending_force, tension_force: (N, 3) force densities on the fluid (tension_force
            includes the pressure force of the volume constraint, where on).
        state: the operator's :class:`SurfaceState` (energy, mass, divergence).
        gmres_iterations, gmres_residual: of the tension solve.
        timings: seconds spent in "bending", "bem", "tension".
        pressure: the volume constraint's multiplier p (0 without it).
        node_velocity: (N, 3) the velocity the operator's points move with
            (:meth:`VesicleModel.node_velocity`; None: ``velocity``, the Lagrangian motion).
        solution: (3N + n_c,) the semi-implicit saddle system's solution (v and the
            multipliers; the warm start of later solves), None for the explicit solve.
    """

    velocity: np.ndarray
    collocation_velocity: np.ndarray
    tension: np.ndarray
    bending_force: np.ndarray
    tension_force: np.ndarray
    state: SurfaceState
    gmres_iterations: int
    gmres_residual: float
    timings: dict = field(default_factory=dict)
    pressure: float = 0.0
    node_velocity: np.ndarray | None = None
    solution: np.ndarray | None = None

    @property
    def advection(self) -> np.ndarray:
        """(N, 3) the velocity the integrators move the operator's points with."""
        return self.velocity if self.node_velocity is None else self.node_velocity


class VesicleModel:
    """Membrane velocity of a vesicle (see the module docstring).

    Args:
        operator: bending/mass/divergence operator (:func:`vesifem.make_operator`).
        wall: no-slip wall at y = 0 (Blake kernel) or free space (Oseen kernel).
        shear_rate: γ̇ in 1/simulation time (:func:`vesifem.conventions.shear_rate` from Ca;
            0: no background flow).
        viscosity: η.
        gmres_rtol: the Krylov solves' tolerance (:data:`GMRES_RTOL`): scipy's GMRES stops
            on the preconditioned residual, relative to the preconditioned right-hand
            side.
        area_relaxation: α (1/simulation time) of the total-area drift correction (0: off);
            also the relaxation rate of the volume toward its reference when
            ``volume_constraint`` is on.
        volume_constraint: add the enclosed volume to the constraints: a uniform pressure p
            (a force density -p M⁻¹∂V/∂X) makes dV/dt = ∂V/∂X · v = α (V0 - V) exactly, at
            the same time level as the inextensibility (the collocated single layer alone
            lets the volume drift at a rate set by the mesh, 3 % per unit time at 162 nodes).
        bem_options: quadrature options and backend of the single layer
            (:mod:`vesifem.bem.backends`).
        dense_lu_max: the semi-implicit saddle system is preconditioned by the lagged dense
            LU up to this many nodes (where the backend stores its matrix), by the sparse
            near-field LU beyond (:mod:`vesifem.dynamics.semi_implicit`).
        tension_near_field_min: the explicit schemes' tension solve gets the near-field
            preconditioner beyond this many nodes.
        tangential_motion: λ in [0, 1] of :meth:`node_velocity` (0: the points move with
            the membrane).
        coarse_modes: smooth velocity modes of the near-field LU's coarse correction
            (:class:`~vesifem.dynamics.semi_implicit.CoarseCorrected`; also the tension
            modes of the explicit schemes' tension preconditioner; 0: the near-field LU
            alone).
    """

    def __init__(self, operator: SurfaceOperator, wall: bool = False, shear_rate: float = 0.0,
                 viscosity: float = 1.0, gmres_rtol: float = GMRES_RTOL,
                 area_relaxation: float = 0.0,
                 bem_options: BemOptions | None = None, gmres_maxiter: int = 400,
                 volume_constraint: bool = False, dense_lu_max: int = DENSE_LU_MAX,
                 tension_near_field_min: int = TENSION_NEAR_FIELD_MIN,
                 tangential_motion: float = 0.0,
                 coarse_modes: int = COARSE_VELOCITY_MODES):
        if shear_rate < 0 or not np.isfinite(shear_rate):
            raise ValueError(f"the shear rate must be finite and >= 0, got {shear_rate}")
        self.op = operator
        self.wall = bool(wall)
        self.shear_rate = float(shear_rate)
        self.viscosity = float(viscosity)
        self.gmres_rtol = float(gmres_rtol)
        self.gmres_maxiter = int(gmres_maxiter)
        self.area_relaxation = float(area_relaxation)
        self.bem_options = bem_options or BemOptions()
        self.bem = operator.bem_surface()
        self.values3 = sp.kron(operator.values_matrix(), sp.eye(3), format="csr")
        self._buffer: np.ndarray | None = None
        self.reference_area: float | None = None
        self.volume_constraint = bool(volume_constraint)
        self.reference_volume: float | None = None
        self.dense_lu_max = int(dense_lu_max)
        self.tension_near_field_min = int(tension_near_field_min)
        if not 0.0 <= tangential_motion <= 1.0:
            raise ValueError(f"tangential_motion must lie in [0, 1], got {tangential_motion}")
        self.tangential_motion = float(tangential_motion)
        self.coarse_modes = int(coarse_modes)
        dense = self.bem.n_dofs <= self.dense_lu_max
        near = CoarseCorrected(near_field_lu, operator.tension_nodes, coarse_modes)
        self.preconditioner = LaggedFactorisation(
            factorise=dense_lu if dense else near,
            cost=factorisation_cost if dense else near_field_cost)

    # -- pieces --------------------------------------------------------------------------------
    def collocation_points(self, X: np.ndarray) -> np.ndarray:
        return self.op.surface_points(X)

    def background(self, xc: np.ndarray) -> np.ndarray:
        """v∞ = γ̇ y e_x at the collocation points (zeros, without evaluating, at Ca = 0)."""
        u = np.zeros_like(xc)
        if self.shear_rate > 0.0:
            u[:, FLOW_AXIS] = self.shear_rate * xc[:, WALL_AXIS]
        return u

    def single_layer(self, X: np.ndarray) -> SingleLayerOperator:
        """The single layer at points X (N, 3), with the scene's backend; a stored matrix is
        assembled into the previous step's storage (no fresh page faults)."""
        S = make_single_layer(self.bem, X, self.wall, self.viscosity, self.bem_options,
                              self._buffer)
        storage = S.storage()
        if storage is not None:
            self._buffer = storage
        return S

    def nodal_areas(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(self.op.tension_mass(X).sum(axis=1)).ravel()

    def area_rhs(self, X: np.ndarray) -> np.ndarray:
        """α (A0/A - 1) a: the divergence target of the area drift correction (zeros if off)."""
        nt = self.op.tension_nodes.size
        if self.area_relaxation <= 0:
            return np.zeros(nt)
        a = self.nodal_areas(X)
        A = float(a.sum())
        if self.reference_area is None:
            self.reference_area = A
        return self.area_relaxation * (self.reference_area / A - 1.0) * a

    def constraints(self, X: np.ndarray, state: SurfaceState) -> tuple[sp.csr_matrix,
                                                                          np.ndarray]:
        """The constraint matrix C (n_c, 3N) and its targets r (n_c,): C v = r. C is the
        surface divergence D (n_t rows) and, with the volume constraint, one more row
        ∂V/∂X (V: the operator's conserved volume,
        :meth:`~vesifem.operators.SurfaceOperator.conserved_measures`)."""
        D = state.divergence.tocsr()
        r = self.area_rhs(X)
        if not self.volume_constraint:
            return D, r
        _, V, _, gX = self.op.conserved_measures(X)
        if self.reference_volume is None:
            self.reference_volume = V
        rV = self.area_relaxation * (self.reference_volume - V)
        return (sp.vstack([D, sp.csr_matrix(gX.reshape(1, -1))], format="csr"),
                np.concatenate([r, [rV]]))

    # -- the velocity --------------------------------------------------------------------------
    def node_velocity(self, X: np.ndarray, v: np.ndarray, state: SurfaceState,
                      K: sp.spmatrix | None = None) -> np.ndarray | None:
        """The velocity the points move with: the membrane velocity less the fraction λ =
        ``tangential_motion`` of the rotational part of its tangential velocity (None for
        λ = 0: the membrane velocity itself).

        The membrane is a two-dimensional fluid: where its points sit on the surface is a
        choice of the discretisation, and only the normal velocity changes the shape. At the
        surface points u = values(v) (nodes; Loop: the limit vertices), with U = ∫u dS/A the
        mean velocity and n the area-weighted vertex normals, the tangential part
        t = (I - n nᵀ)(u - U) splits (Helmholtz-Hodge) into a gradient ∇sφ, Δsφ = ∇s·t
        (weak form with the operator's stiffness and divergence, φ from the tension space),
        and a divergence-free rest, the circulation of tank-treading that shears a
        Lagrangian mesh. The points move with u - λ (t - (I - n nᵀ)∇sφ): the normal velocity,
        the translation and the area-changing part of the tangential motion are kept (the
        mesh's elements change area as the membrane's do), the circulation is not. The
        shape, the tension and every diagnostic are those of the membrane velocity.

        Args:
            X: (N, 3) the operator's points.
            v: (N, 3) membrane velocity coefficients.
            state: the operator's surface state at X (mass, divergence).
            K: (N, N) the operator's stiffness at X, if already assembled.
        """
        lam = self.tangential_motion
        if lam == 0.0:
            return None
        op = self.op
        if op.tension_nodes.size != op.n_nodes:
            raise ValueError("tangential_motion needs the tension space to be the velocity "
                             "space (fem-p1, fem-p1-lumped, loop)")
        S = op.surface_points(X)
        u = op.values_at_nodes(v)
        w = np.asarray(state.mass @ np.ones(state.mass.shape[0]))
        mean = (w @ v) / w.sum()  # ∫ v dS / A: the basis is a partition of unity
        nrm = vertex_normals(S, np.asarray(op.mesh.triangles), S.shape[0])

        def tangential(a: np.ndarray) -> np.ndarray:
            return a - np.einsum("ij,ij->i", a, nrm)[:, None] * nrm

        t = tangential(u - mean)
        div = state.divergence @ op.coefficients_from_values(t).ravel()  # ∫ q ∇s·t dS
        K = sp.csr_matrix(op.stiffness(X) if K is None else K)  # ∫ ∇sN_a·∇sN_b dS
        phi = np.zeros(K.shape[0])
        phi[1:] = sla.spsolve(sp.csc_matrix(K[1:, 1:]), -div[1:])  # Kφ = -div, up to a constant
        grad = tangential(op.values_at_nodes(state.tension_force(phi)))  # ∇sφ at the points
        return v - lam * op.coefficients_from_values(t - grad)

    def solve(self, X: np.ndarray, gamma0: np.ndarray | None = None,
              state: SurfaceState | None = None) -> VelocityField:
        """Velocity, tension and forces at points ``X`` (see the module docstring).

        Args:
            X: (N, 3) the operator's points.
            gamma0: (n_t,) warm start of the tension solve.
            state: the operator evaluated at X, if already known.

        Raises:
            SolverError: the tension GMRES did not converge.
        """
        X = np.asarray(X, dtype=np.float64)
        t0 = time.perf_counter()
        if state is None:
            state = self.op.evaluate(X)
        t1 = time.perf_counter()
        G = self.single_layer(X)
        t2 = time.perf_counter()
        n = self.op.n_nodes
        D, target = self.constraints(X, state)
        mass = state.solver if state.solver.is_direct else MassSolver(state.mass, "direct")
        Lsolve = self.op.coefficients_from_values
        xc = self.collocation_points(X)
        u_rhs = self.background(xc).ravel() + G @ state.force.ravel()
        b = D @ Lsolve(u_rhs.reshape(n, 3)).ravel() - target

        def T(g):  # D L⁻¹ G M⁻¹ Dᵀ γ
            mg = mass.solve((D.T @ g).reshape(n, 3))
            return D @ Lsolve((G @ mg.ravel()).reshape(n, 3)).ravel()

        nc, nt = D.shape[0], self.op.tension_nodes.size
        Top = sla.LinearOperator((nc, nc), matvec=T, dtype=np.float64)
        x0 = np.zeros(nc)
        if gamma0 is not None and np.size(gamma0) == nt:
            x0[:nt] = gamma0
        P = self._tension_preconditioner(X, G, D, mass) if n > self.tension_near_field_min \
            else None
        r = linalg.gmres(Top, b, self.gmres_rtol, x0=x0, M=P, restart=60,
                         maxiter=self.gmres_maxiter)
        if not r.converged(self.gmres_rtol):
            raise SolverError(f"the tension solve (GMRES) did not converge: relative residual "
                              f"{r.residual:.2e} after {r.iterations} iterations (tolerance "
                              f"{self.gmres_rtol:.1e})")
        lam = r.x
        f_gamma = -mass.solve((D.T @ lam).reshape(n, 3))
        u = self.background(xc) + (G @ (state.force + f_gamma).ravel()).reshape(n, 3)
        v = Lsolve(u)
        t3 = time.perf_counter()
        return VelocityField(v, u, lam[:nt].copy(), state.force, f_gamma, state, r.iterations,
                             r.residual, {"bending": t1 - t0, "bem": t2 - t1,
                                          "tension": t3 - t2},
                             float(lam[nt]) if nc > nt else 0.0,
                             self.node_velocity(X, v, state))

    def _tension_preconditioner(self, X: np.ndarray, G: SingleLayerOperator,
                                D: sp.csr_matrix, mass: MassSolver) -> sla.LinearOperator:
        """(D L⁻¹ G_n M⁻¹Dᵀ)⁻¹ by the sparse near-field LU with dt κ = 0 (the tension
        operator's local part; see :mod:`vesifem.dynamics.semi_implicit`), with the coarse
        correction on the ``coarse_modes`` smoothest modes at the tension nodes where the
        single layer stores its matrix (:func:`~vesifem.dynamics.semi_implicit.two_level`:
        GMRES to 1e-8 on the initial wall-shear oblate, corrected backend: 18, 24 and 43
        iterations without, 10, 15 and 18 with at 162, 642 and 2562 nodes)."""
        system = SaddleSystem(G, sp.csr_matrix(mass.M.shape), mass, D, self.values3, 0.0)
        solve = near_field_lu(system)
        n3, nc = 3 * system.n, D.shape[0]

        def apply(b: np.ndarray) -> np.ndarray:
            # the saddle solve with right-hand side (0, b) gives γ = -(D L⁻¹ G_n M⁻¹Dᵀ)⁻¹ b
            return -solve(np.concatenate([np.zeros(n3), b]))[n3:]

        P: Callable[[np.ndarray], np.ndarray] = apply
        U = smooth_modes_or_none(self.op.stiffness(X), mass.M, self.coarse_modes) \
            if self.coarse_modes > 0 and G.stores_matrix else None
        if U is not None:
            Z = tension_space(U, np.asarray(self.op.tension_nodes), nc)
            P = two_level(apply, Z, self._tension_matmat(G, D, mass, Z)) or apply
        return sla.LinearOperator((nc, nc), matvec=P, dtype=np.float64)

    def _tension_matmat(self, G: SingleLayerOperator, D: sp.csr_matrix, mass: MassSolver,
                        Z: np.ndarray) -> np.ndarray:
        """D L⁻¹ G M⁻¹Dᵀ Z (n_c, k) for k columns Z (n_c, k): one single-layer product
        (:meth:`~vesifem.bem.backends.SingleLayerOperator.matmat`)."""
        n, k = self.op.n_nodes, Z.shape[1]
        mg = mass.solve((D.T @ Z).reshape(n, 3 * k))
        u = G.matmat(mg.reshape(3 * n, k))
        return D @ self.op.coefficients_from_values(u.reshape(n, 3 * k)).reshape(3 * n, k)

    # -- semi-implicit step ----------------------------------------------------------------
    def invalidate_preconditioner(self) -> None:
        """Make the next semi-implicit step refactorise its preconditioner."""
        self.preconditioner.invalidate()

    def solve_semi_implicit(self, X: np.ndarray, dt: float, gamma0: np.ndarray | None = None,
                            weight: float = 1.0,
                            displacement: np.ndarray | None = None,
                            guess: np.ndarray | None = None) -> VelocityField:
        """Velocity v of a linearly implicit step that ends at X + d + w dt v (see
        :mod:`vesifem.dynamics.integrators` and :mod:`vesifem.dynamics.semi_implicit`).

        Everything is evaluated at the geometry X; the bending force at the end of the step is
        linearised about X, f^κ(X + d + w dt v) ≈ f^κ(X) - κ B (d + w dt v), with
        B = M⁻¹H, H the operator's bending Hessian (``bending_hessian``: Loop) or K M⁻¹K
        (finite elements), M the operator's own mass matrix (``SurfaceState.mass``: consistent for
        loop, fem-p1 and fem-p2, lumped for fem-p1-lumped; for Loop it must be the consistent
        one: a lumped M misses the high-frequency stiffness of the smooth basis on mesh-scale
        modes, which then blow up). The semi-implicit Euler step is w = 1, d = 0; the SBDF2
        step evaluates at the extrapolated geometry with its own w and d. The saddle system is
        solved by GMRES (matrix-free: one dense G product and a few sparse solves per
        iteration) preconditioned with a factorisation of the same system at an earlier step
        (:class:`~vesifem.dynamics.semi_implicit.LaggedFactorisation`: dense LU, or the
        sparse near-field LU beyond ``dense_lu_max`` nodes). The returned
        ``velocity`` is v, ``bending_force`` f^κ(X) and ``collocation_velocity``
        v∞ + G(f^κ(X) - κB(d + w dt v) + f^γ).

        Args:
            X: (N, 3) the geometry of the operators (points).
            dt: the step (simulation time).
            gamma0: unused (the saddle solve is warm-started from ``guess``).
            weight: w.
            displacement: d (N, 3), or None for 0.
            guess: (3N + n_c,) the GMRES initial iterate (extrapolated from earlier steps'
                ``solution``: :func:`~vesifem.dynamics.state.extrapolate`), or None (or of
                another length) for the preconditioned right-hand side. Measured with the
                integrators' quadratic extrapolation (2026-12-21): the demo scene (642
                nodes, adaptive semi-implicit-2 to γ̇t 12) 2635 -> 2283 GMRES iterations and
                24 -> 20 dense-LU factorisations, t_tr 4.7106708 -> 4.7106698; the
                benchmark's wall scene at 2562 nodes (fixed dt 0.025, 30 steps, near-field
                LU) 489 iterations either way and 4 -> 2 factorisations (the lagged LU ages
                more slowly: its excess iterations grow less).

        Raises:
            SolverError: GMRES did not converge, even with a fresh factorisation.
        """
        X = np.asarray(X, dtype=np.float64)
        kappa = self.op.kappa
        system, state, target, (t0, t1, t2) = self._saddle_system(X, weight * dt)
        G = system.G
        f_lin = state.force if displacement is None else \
            state.force - kappa * system.bilaplacian(np.asarray(displacement))
        xc = self.collocation_points(X)
        rhs = np.concatenate([self.background(xc).ravel() + G @ f_lin.ravel(), target])
        if guess is not None and np.shape(guess) != rhs.shape:
            guess = None
        r, fresh = self._solve_saddle(system, rhs, weight * dt, X, guess)
        v, lam = system.split(r.x)
        f_gamma = system.tension_force(lam)
        nt = self.op.tension_nodes.size
        f_bend_new = f_lin - system.dt_kappa * system.bilaplacian(v)
        u = self.background(xc) + (G @ (f_bend_new + f_gamma).ravel()).reshape(-1, 3)
        t3 = time.perf_counter()
        return VelocityField(v.copy(), u, lam[:nt].copy(), state.force, f_gamma, state,
                             r.iterations, r.residual,
                             {"bending": t1 - t0, "bem": t2 - t1, "tension": t3 - t2,
                              "factorised": float(fresh)},
                             float(lam[nt]) if lam.size > nt else 0.0,
                             self.node_velocity(X, v, state, system.K), r.x.copy())

    def _saddle_system(self, X: np.ndarray, wdt: float) -> tuple[SaddleSystem, SurfaceState,
                                                                  np.ndarray, tuple]:
        """The saddle system of a step of weight × size ``wdt`` at the geometry X (N, 3), the
        surface state, the constraint targets and the times (start, after the surface
        operators, after the single layer)."""
        t0 = time.perf_counter()
        state = self.op.evaluate(X)
        K = self.op.stiffness(X).tocsr()
        mass = MassSolver(state.mass, method="direct")
        t1 = time.perf_counter()
        G = self.single_layer(X)
        t2 = time.perf_counter()
        C, target = self.constraints(X, state)
        system = SaddleSystem(G, K, mass, C, self.values3, wdt * self.op.kappa,
                              self.op.bending_hessian(X))
        return system, state, target, (t0, t1, t2)

    def saddle_system(self, X: np.ndarray, wdt: float) -> SaddleSystem:
        """The semi-implicit saddle system at the geometry X (N, 3) for a step of weight ×
        size ``wdt`` (what the step's preconditioner factorises)."""
        return self._saddle_system(np.asarray(X, dtype=np.float64), wdt)[0]

    def preconditioner_snapshot(self) -> dict[str, np.ndarray] | None:
        """The lagged factorisations as arrays for a checkpoint, or None (then the run
        invalidates them; :meth:`LaggedFactorisation.snapshot`)."""
        return self.preconditioner.snapshot()

    def restore_preconditioner(self, snapshot: dict[str, np.ndarray]) -> None:
        """Rebuild the lagged factorisations of a checkpoint's snapshot at their geometry."""
        self.preconditioner.restore(
            snapshot, self.saddle_system)

    def _solve_saddle(self, system: SaddleSystem, rhs: np.ndarray, dt: float,
                      points: np.ndarray | None = None, guess: np.ndarray | None = None,
                      spent: linalg.KrylovResult | None = None
                      ) -> tuple[linalg.KrylovResult, bool]:
        """GMRES on the saddle system, preconditioned by a lagged factorisation.

        A kept (stale) factorisation gets a budget of iterations, the price of a new one
        (:meth:`LaggedFactorisation.budget`: 97 at 642 nodes with the dense LU, the restart
        length 40 with the near-field LU, whose price is ≈ 31): if it does not
        converge within them, it is discarded and the solve starts again with a fresh one
        (``spent``: the failed attempt, whose iterations the result includes). Before, a bad
        stale one could take the full 400 iterations before it was dropped (measured: 388 in
        one step after edge flips, a factorisation of the old connectivity being kept across
        them). The fresh attempt starts from ``guess`` again (None: its own preconditioned
        right-hand side), not from the failed iterate: on the 162-node oblate that takes 1
        iteration where the failed iterate took 4."""
        pre = self.preconditioner
        P, fresh = pre.preconditioner(system, dt, points)
        r = linalg.gmres(system.operator(), rhs, self.gmres_rtol,
                         x0=P @ rhs if guess is None else guess, M=P,
                         restart=pre.max_iterations, maxiter=10,
                         budget=None if fresh else pre.budget())
        if spent is not None:
            r = replace(r, iterations=r.iterations + spent.iterations)
        if not r.converged(self.gmres_rtol) and not fresh:
            pre.discard_current()
            del P  # (released before the fresh factorisation is made, not beside it)
            return self._solve_saddle(system, rhs, dt, points, guess, spent=r)
        if not r.converged(self.gmres_rtol):
            raise SolverError(f"the semi-implicit solve did not converge: relative residual "
                              f"{r.residual:.2e} after {r.iterations} GMRES iterations")
        pre.record(r.iterations if spent is None else r.iterations - spent.iterations)
        return r, fresh
