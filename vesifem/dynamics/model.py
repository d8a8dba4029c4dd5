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
  ``gmres_rtol`` (default 1e-8, reported per step). The optional last term (``area_relaxation``
  α, default 0) relaxes the nodal areas a = M_q 1 toward their initial values a0 (a
  first-order drift correction of local area).

A scene builds only what it needs: no wall -> the Oseen kernel only; Ca = 0 -> no background
flow is evaluated.
"""

from __future__ import annotations

import inspect
import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as sla

from vesifem.bem import BemOptions, BemSurface
from vesifem.conventions import FLOW_AXIS, WALL_AXIS
from vesifem.operators import MassSolver, SurfaceOperator, SurfaceState

logger = logging.getLogger(__name__)

_GMRES_TOL = "rtol" if "rtol" in inspect.signature(sla.gmres).parameters else "tol"


class SolverError(RuntimeError):
    """A linear or nonlinear solve failed to converge (the message says which)."""


@dataclass
class VelocityField:
    """Everything computed at one geometry.

    Attributes:
        velocity: (N, 3) membrane velocity coefficients (node velocities; Loop: coefficients).
        collocation_velocity: (N, 3) velocities at the collocation points.
        tension: (n_t,) γ.
        bending_force, tension_force: (N, 3) force densities on the fluid.
        state: the operator's :class:`SurfaceState` (energy, mass, divergence).
        gmres_iterations, gmres_residual: of the tension solve.
        timings: seconds spent in "bending", "bem", "tension".
    """

    velocity: np.ndarray
    collocation_velocity: np.ndarray
    tension: np.ndarray
    bending_force: np.ndarray
    tension_force: np.ndarray
    state: SurfaceState
    single_layer: np.ndarray
    gmres_iterations: int
    gmres_residual: float
    timings: dict = field(default_factory=dict)


class VesicleModel:
    """Membrane velocity of a vesicle (see the module docstring).

    Args:
        operator: bending/mass/divergence operator (:func:`vesifem.make_operator`).
        wall: no-slip wall at y = 0 (Blake kernel) or free space (Oseen kernel).
        shear_rate: γ̇ = Ca (0: no background flow).
        viscosity: η.
        gmres_rtol: relative residual of the tension solve.
        area_relaxation: α of the local-area drift correction (0: off).
        bem_options: quadrature options of the single layer.
    """

    def __init__(self, operator: SurfaceOperator, wall: bool = False, shear_rate: float = 0.0,
                 viscosity: float = 1.0, gmres_rtol: float = 1e-8, area_relaxation: float = 0.0,
                 bem_options: BemOptions | None = None, gmres_maxiter: int = 400):
        if shear_rate < 0 or not np.isfinite(shear_rate):
            raise ValueError(f"the shear rate (capillary number) must be >= 0, got {shear_rate}")
        self.op = operator
        self.wall = bool(wall)
        self.shear_rate = float(shear_rate)
        self.viscosity = float(viscosity)
        self.gmres_rtol = float(gmres_rtol)
        self.gmres_maxiter = int(gmres_maxiter)
        self.area_relaxation = float(area_relaxation)
        self.bem_options = bem_options or BemOptions()
        self.is_loop = operator.name == "loop"
        self.bem = BemSurface.from_loop(operator) if self.is_loop else BemSurface.from_mesh(
            operator.mesh)
        self._buffer: np.ndarray | None = None
        self.reference_area: float | None = None
        self._si_cache: dict | None = None
        self.refactor_every = 20
        self.refactor_iterations = 8

    # -- pieces --------------------------------------------------------------------------------
    def collocation_points(self, X: np.ndarray) -> np.ndarray:
        return self.op.surface_points(X)

    def background(self, xc: np.ndarray) -> np.ndarray:
        """v∞ = γ̇ y e_x at the collocation points (zeros, without evaluating, at Ca = 0)."""
        u = np.zeros_like(xc)
        if self.shear_rate > 0.0:
            u[:, FLOW_AXIS] = self.shear_rate * xc[:, WALL_AXIS]
        return u

    def single_layer_matrix(self, X: np.ndarray) -> np.ndarray:
        S = self.bem.single_layer(X, wall=self.wall, viscosity=self.viscosity,
                                  options=self.bem_options)
        if self._buffer is None or self._buffer.shape != S.shape:
            self._buffer = np.zeros(S.shape)
        return S.matrix(out=self._buffer)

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

    # -- the velocity --------------------------------------------------------------------------
    def solve(self, X: np.ndarray, gamma0: np.ndarray | None = None,
              state: SurfaceState | None = None, G: np.ndarray | None = None) -> VelocityField:
        """Velocity, tension and forces at points ``X`` (see the module docstring)."""
        X = np.asarray(X, dtype=np.float64)
        t0 = time.perf_counter()
        if state is None:
            state = self.op.evaluate(X)
        t1 = time.perf_counter()
        if G is None:
            G = self.single_layer_matrix(X)
        t2 = time.perf_counter()
        n = self.op.n_nodes
        D = state.divergence
        mass = state.solver if state.solver._lu is not None or state.solver._diag is not None \
            else MassSolver(state.mass, method="direct")
        Lsolve = self.op.coefficients_from_values
        xc = self.collocation_points(X)
        u_rhs = self.background(xc).ravel() + G @ state.force.ravel()
        b = D @ Lsolve(u_rhs.reshape(n, 3)).ravel()
        b = b - self.area_rhs(X)

        def T(g):  # D L⁻¹ G M⁻¹ Dᵀ γ
            mg = mass.solve((D.T @ g).reshape(n, 3))
            return D @ Lsolve((G @ mg.ravel()).reshape(n, 3)).ravel()

        nt = D.shape[0]
        Top = sla.LinearOperator((nt, nt), matvec=T, dtype=np.float64)
        x0 = np.zeros(nt) if gamma0 is None or np.size(gamma0) != nt else np.asarray(gamma0)
        count = [0]

        def cb(_):
            count[0] += 1

        bnorm = np.linalg.norm(b)
        if bnorm == 0.0:
            gamma = np.zeros(nt)
            info = 0
        else:
            gamma, info = sla.gmres(Top, b, x0=x0, restart=60, maxiter=self.gmres_maxiter,
                                    atol=0.0, callback=cb, callback_type="pr_norm",
                                    **{_GMRES_TOL: self.gmres_rtol})
        res = float(np.linalg.norm(T(gamma) - b) / bnorm) if bnorm > 0 else 0.0
        if info != 0 or not np.isfinite(res) or res > 10 * self.gmres_rtol:
            raise SolverError(f"the tension solve (GMRES) did not converge: relative residual "
                              f"{res:.2e} after {count[0]} iterations (tolerance "
                              f"{self.gmres_rtol:.1e})")
        f_gamma = -mass.solve((D.T @ gamma).reshape(n, 3))
        u = self.background(xc) + (G @ (state.force + f_gamma).ravel()).reshape(n, 3)
        v = Lsolve(u)
        t3 = time.perf_counter()
        return VelocityField(v, u, gamma, state.force, f_gamma, state, G, count[0], res,
                             {"bending": t1 - t0, "bem": t2 - t1, "tension": t3 - t2})

    # -- semi-implicit step ----------------------------------------------------------------
    def solve_semi_implicit(self, X: np.ndarray, dt: float,
                            gamma0: np.ndarray | None = None) -> VelocityField:
        """Velocity of the semi-implicit step X_{n+1} = X_n + dt v (see
        :mod:`vesifem.dynamics.integrators`): the bending force is linearised at X_n,

            f^κ(X_n + dt v) ≈ f^κ(X_n) - dt κ B v,   B = M⁻¹K M⁻¹K (per component),

        K the Laplace-Beltrami stiffness and M the operator's own mass matrix of the current
        surface (the consistent one: a lumped M misses the high-frequency stiffness of smooth
        bases - Loop's consistent mass is far smaller than its lumped one on mesh-scale modes -
        and those modes then blow up), and (v, γ) solve the saddle system

            (L + dt κ G B) v + G M⁻¹Dᵀ γ = v∞ + G f^κ,    D v = 0.

        It is solved by GMRES (matrix-free: one dense G product and a few sparse solves per
        iteration) preconditioned with the dense LU factorisation of the same system at an
        earlier step; the factorisation (O(N³), a few seconds at 642 nodes) is rebuilt when dt
        changes, every ``refactor_every`` steps, or when GMRES needs more than
        ``refactor_iterations`` iterations.
        """
        import scipy.linalg as sla_dense
        import scipy.sparse as sp

        X = np.asarray(X, dtype=np.float64)
        t0 = time.perf_counter()
        op = self.op
        state = op.evaluate(X)
        K = op.stiffness(X).tocsr()
        M = state.mass
        mass = MassSolver(M, method="direct")
        t1 = time.perf_counter()
        G = self.single_layer_matrix(X)
        t2 = time.perf_counter()
        n = op.n_nodes
        D = state.divergence.tocsr()
        nt = D.shape[0]
        kappa = op.kappa
        L3 = (sp.kron(getattr(op, "L"), sp.eye(3), format="csr") if self.is_loop
              else sp.eye(3 * n, format="csr"))
        xc = self.collocation_points(X)
        rhs_u = self.background(xc).ravel() + G @ state.force.ravel()
        rhs_d = self.area_rhs(X)
        rhs = np.concatenate([rhs_u, rhs_d])

        def bilap(v):  # (N, 3) -> M⁻¹K M⁻¹K v
            return mass.solve(K @ mass.solve(K @ v))

        def matvec(z):
            v = z[: 3 * n].reshape(n, 3)
            g = z[3 * n:]
            top = (L3 @ z[: 3 * n] + (dt * kappa) * (G @ bilap(v).ravel())
                   + G @ mass.solve((D.T @ g).reshape(n, 3)).ravel())
            return np.concatenate([top, D @ z[: 3 * n]])

        cache: dict | None = self._si_cache
        fresh = (cache is None or cache["dt"] != dt or cache["n"] != n
                 or cache["age"] >= self.refactor_every)
        if fresh:
            Y = mass.solve(K.toarray())  # M⁻¹K, dense (N, N)
            Bs = Y @ Y
            A = np.empty((3 * n, 3 * n))
            for comp in range(3):  # column 3b + l of G (Bs ⊗ I3) is Σ_a G[:, 3a + l] Bs[a, b]
                # (a contiguous copy: numpy hands strided operands to a slow non-BLAS loop)
                A[:, comp::3] = (dt * kappa) * (np.ascontiguousarray(G[:, comp::3]) @ Bs)
            A += L3.toarray()
            DT = D.T.tocsr()
            MinvDT = np.empty((3 * n, nt))
            for k in range(3):
                MinvDT[k::3] = mass.solve(DT[k::3].toarray())
            Ksys = np.block([[A, G @ MinvDT], [D.toarray(), np.zeros((nt, nt))]])
            cache = {"lu": sla_dense.lu_factor(Ksys, check_finite=True), "dt": dt, "n": n,
                     "age": 0}
            self._si_cache = cache
        assert cache is not None
        lu = cache["lu"]
        P = sla.LinearOperator((3 * n + nt,) * 2, dtype=np.float64,
                               matvec=lambda r: sla_dense.lu_solve(lu, r))
        Aop = sla.LinearOperator((3 * n + nt,) * 2, dtype=np.float64, matvec=matvec)
        x0 = P @ rhs
        count = [0]

        def cb(_):
            count[0] += 1

        sol, info = sla.gmres(Aop, rhs, x0=x0, M=P, restart=40, maxiter=10, atol=0.0,
                              callback=cb, callback_type="pr_norm",
                              **{_GMRES_TOL: self.gmres_rtol})
        res = float(np.linalg.norm(matvec(sol) - rhs)) / max(float(np.linalg.norm(rhs)), 1e-300)
        if info != 0 or not np.isfinite(res) or res > 10 * self.gmres_rtol:
            if not fresh:  # a stale factorisation: rebuild it once and retry
                cache["age"] = self.refactor_every
                return self.solve_semi_implicit(X, dt, gamma0)
            raise SolverError(f"the semi-implicit solve did not converge: relative residual "
                              f"{res:.2e} after {count[0]} GMRES iterations")
        cache["age"] += 1
        if count[0] > self.refactor_iterations:
            cache["age"] = self.refactor_every
        v = sol[: 3 * n].reshape(n, 3)
        gamma = sol[3 * n:]
        f_gamma = -mass.solve((D.T @ gamma).reshape(n, 3))
        f_bend_new = state.force - dt * kappa * bilap(v)
        u = self.background(xc) + (G @ (f_bend_new + f_gamma).ravel()).reshape(n, 3)
        t3 = time.perf_counter()
        return VelocityField(v, u, gamma, state.force, f_gamma, state, G, count[0], res,
                             {"bending": t1 - t0, "bem": t2 - t1, "tension": t3 - t2,
                              "factorised": float(fresh)})
