"""The saddle system of the semi-implicit step and its lagged dense-LU preconditioner.

With the bending force linearised at X_n, f^κ(X_n + dt v) ≈ f^κ(X_n) - dt κ B v with
B = M⁻¹H per component, M the operator's own mass matrix of the current surface and H the
principal part of the bending energy's Hessian: the operator's own
(:meth:`~vesifem.operators.SurfaceOperator.bending_hessian`, Loop: ∫ΔsN_aΔsN_b dS) or the
mixed form K M⁻¹K (K the Laplace-Beltrami stiffness; finite elements), the velocity v (N, 3)
and the tension γ (n_t,) solve

    (L + dt κ G B) v + G M⁻¹Dᵀ γ = v∞ + G f^κ,    D v = r,

L the values matrix of the operator (identity for finite elements, the Loop limit matrix), G the
single layer (:mod:`vesifem.bem.backends`), D the surface divergence and r the area-relaxation
target. :class:`SaddleSystem` is that system at one geometry (a matvec and, for the
preconditioner, its dense matrix); :class:`LaggedFactorisation` keeps a factorisation of the
system at an earlier step, made by one of two factorisers:

* :func:`dense_lu` - the single-precision LU of the dense (3N + n_t)² system (O(N³):
  for small meshes);
* :func:`near_field_lu` - the sparse LU of the same system with G replaced by its sparse local
  part G_n (``SingleLayerOperator.near_matrix``), written with auxiliary unknowns so that it
  stays sparse, s = dt κ B v + M⁻¹Dᵀγ and w = M⁻¹K v:

      L v + G_n s = r_1,   M s - dt κ K w - Dᵀγ = 0,   M w - K v = 0,   D v = r_2

  (with the operator's own H: M s - dt κ H v - Dᵀγ = 0, and no w; with a lumped, diagonal
  M the same with H = K M⁻¹K, w eliminated exactly: 6N + n_c unknowns instead of 9N + n_c,
  at 2562 nodes a MUMPS factorisation of 0.86 s and solves of 17.8 ms against 0.98 s and
  23.0 ms, the same solution to 4e-13 (``benchmarks/bench_near_field.py``, two threads,
  2026-12-22); from
  :data:`NEAR_FIELD_ELIMINATE_S_MIN` nodes on s is eliminated too, 3N + n_c unknowns,
  whose factors are the smaller ones there).

  The high-frequency modes, the stiff ones, are local: G_n acts on them as G does, and GMRES
  absorbs the smooth remainder in a number of iterations that grows slowly with N
  (tests/test_bem_backends.py asserts the bound from 162 to 10242 nodes).

  :class:`CoarseCorrected` (the model's default beyond the dense LU) adds a Galerkin
  correction on the smoothest Laplace-Beltrami modes, which supplies what the far field does
  to them: at 2562 nodes the GMRES iterations fall from a median of 24.5 to 13.5 per step.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg as dense_la
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from vesifem.bem.backends import SingleLayerOperator
from vesifem.linalg import sparse_lu
from vesifem.operators import MassSolver

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class SaddleSystem:
    """The semi-implicit saddle system at one geometry (see the module docstring).

    Attributes:
        G: the single layer (:class:`vesifem.bem.backends.SingleLayerOperator`), node-major
            (1/8πη included).
        K: (N, N) Laplace-Beltrami stiffness.
        mass: solver of the (N, N) velocity mass matrix M.
        D: (n_c, 3N) constraints: the surface divergence (n_t rows), and the volume gradient
            where the volume is constrained.
        L3: (3N, 3N) values matrix ⊗ I3.
        dt_kappa: dt κ (simulation time × bending modulus).
        H: (N, N) the operator's bending Hessian, or None for the mixed form K M⁻¹K.
    """

    G: SingleLayerOperator
    K: sp.csr_matrix
    mass: MassSolver
    D: sp.csr_matrix
    L3: sp.csr_matrix
    dt_kappa: float
    H: sp.csr_matrix | None = None

    @property
    def n(self) -> int:
        return self.K.shape[0]

    @property
    def size(self) -> int:
        return 3 * self.n + self.D.shape[0]

    def bilaplacian(self, v: np.ndarray) -> np.ndarray:
        """B v = M⁻¹H v (or M⁻¹K M⁻¹K v) for v (N, 3)."""
        if self.H is not None:
            return self.mass.solve(self.H @ v)
        return self.mass.solve(self.K @ self.mass.solve(self.K @ v))

    @cached_property
    def DT(self) -> sp.csr_matrix:
        """(3N, n_c) Dᵀ, formed once (a sparse transpose per matvec cost 1 % of the demo)."""
        return self.D.T.tocsr()

    def tension_force(self, gamma: np.ndarray) -> np.ndarray:
        """f^γ = -M⁻¹Dᵀγ (N, 3)."""
        return -self.mass.solve((self.DT @ gamma).reshape(self.n, 3))

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(v (N, 3), multipliers (n_c,)) from a solution vector (3N + n_c,)."""
        return z[: 3 * self.n].reshape(self.n, 3), z[3 * self.n:]

    def matvec(self, z: np.ndarray) -> np.ndarray:
        v, g = self.split(z)
        # one single-layer product per iteration: G (dt κ B v - f^γ)
        load = self.dt_kappa * self.bilaplacian(v) - self.tension_force(g)
        top = self.L3 @ z[: 3 * self.n] + self.G @ load.ravel()
        return np.concatenate([top, self.D @ z[: 3 * self.n]])

    def matmat(self, Z: np.ndarray) -> np.ndarray:
        """The system times k columns Z (size, k) -> (size, k), with one single-layer
        product for all of them (:meth:`SingleLayerOperator.matmat`: in the stored matrix's
        precision)."""
        n, n3 = self.n, 3 * self.n
        k = Z.shape[1]
        V, g = Z[:n3], Z[n3:]
        # a (3N, k) node-major block viewed as (N, 3k): the scalar operators act on its rows
        load = self.dt_kappa * self.bilaplacian(V.reshape(n, 3 * k)) \
            + self.mass.solve((self.DT @ g).reshape(n, 3 * k))
        top = self.L3 @ V + self.G.matmat(load.reshape(n3, k))
        return np.vstack([top, self.D @ V])

    def operator(self) -> sla.LinearOperator:
        return sla.LinearOperator((self.size, self.size), matvec=self.matvec, dtype=np.float64)

    def dense(self, dtype: type = np.float64) -> np.ndarray:
        """The system matrix (3N + n_t)², assembled densely; needs a single-layer backend that
        stores its matrix.

        The bending block G (B ⊗ I3) is formed from Gᵀ by the sparse factors of
        B = M⁻¹H or M⁻¹K M⁻¹K (K, H and M are symmetric, so Bᵀ = K M⁻¹K M⁻¹ or H M⁻¹):
        O(N² nnz) work, not the O(N³) of a dense B.

        Args:
            dtype: of the returned matrix (np.float32 for a single-precision preconditioner).
        """
        G = self.G.dense()
        if G is None:
            raise ValueError("the dense saddle matrix needs a stored single-layer matrix")
        n, nt = self.n, self.D.shape[0]
        n3 = 3 * n
        factors = [self.H] if self.H is not None else [self.K, self.K]
        # column-major, as LAPACK factorises it in place: the transposed blocks are row-major
        A: np.ndarray = np.zeros((self.size, self.size), dtype=dtype, order="F")
        Gt = np.ascontiguousarray(G.T, dtype=np.float64)  # (G may be stored in float32)
        DT = self.DT
        MinvDT = np.empty((n3, nt))
        for k in range(3):
            MinvDT[k::3] = self.mass.solve(DT[k::3].toarray())
        # G M⁻¹Dᵀ = ((M⁻¹Dᵀ)ᵀ Gᵀ)ᵀ, a sparse product where M⁻¹Dᵀ is sparse (a lumped mass)
        A.T[n3:, :n3] = sp.csr_matrix(MinvDT.T) @ Gt
        # Y[a, l, i] = G[i, 3a + l] is Gᵀ viewed as (N, 9N): the sparse factors of Bᵀ act on
        # its rows, and Bᵀ Y viewed as (3N, 3N) is the transposed bending block,
        # (Bᵀ Y)[3b + l, i] = (G (B ⊗ I3))[i, 3b + l]
        Y = Gt.reshape(n, 9 * n)
        del Gt
        for factor in factors:  # Bᵀ Y = ... K M⁻¹ (K M⁻¹ Y)
            Y = factor @ self.mass.solve(Y)
        Y *= self.dt_kappa
        A.T[:n3, :n3] = Y.reshape(n3, n3)
        del Y
        L = self.L3.tocoo()
        L.sum_duplicates()  # (fancy-indexed += adds each index once)
        A[L.row, L.col] += L.data
        Dc = self.D.tocoo()
        Dc.sum_duplicates()
        A[n3 + Dc.row, Dc.col] = Dc.data
        return A

    def near_field(self, eliminate_s: bool = False) -> sp.csc_matrix:
        """The sparse extended system of :func:`near_field_lu`: (9N + n_c)², unknowns
        (v, s, w, γ), or (6N + n_c)², unknowns (v, s, γ), with the operator's own H or,
        for a diagonal M, H = K M⁻¹K; with ``eliminate_s`` (a diagonal M only) also
        s = M⁻¹(dt κ H v + Dᵀγ): (3N + n_c)², unknowns (v, γ),
        (L + dt κ G_n M⁻¹H) v + G_n M⁻¹Dᵀγ = r_1, D v = r_2."""
        n3 = 3 * self.n
        I3 = sp.eye(3, format="csr")
        M3 = sp.kron(self.mass.M, I3, format="csr")
        Gn = self.G.near_matrix()
        DT = self.DT
        nc = self.D.shape[0]
        Z = None
        H = self.H
        diagonal = self.mass.diagonal
        if H is None and diagonal is not None:  # w = M⁻¹K v, eliminated
            H = self.K @ sp.diags(1.0 / diagonal) @ self.K
        if eliminate_s:
            if diagonal is None or H is None:
                raise ValueError("s can be eliminated only with a diagonal (lumped) mass "
                                 "matrix")
            GM = Gn @ sp.diags(np.repeat(1.0 / diagonal, 3))  # G_n M⁻¹ (⊗ I3)
            return sp.bmat([[self.L3 + self.dt_kappa * (GM @ sp.kron(H, I3, format="csr")),
                             GM @ DT],
                            [self.D, sp.csr_matrix((nc, nc))]], format="csc")
        if H is not None:  # no auxiliary w: M s - dt κ H v - Dᵀγ = 0
            H3 = sp.kron(H, I3, format="csr")
            A = sp.bmat([[self.L3, Gn, sp.csr_matrix((n3, nc))],
                         [-self.dt_kappa * H3, M3, -DT],
                         [self.D, Z, sp.csr_matrix((nc, nc))]], format="csc")
            return A
        K3 = sp.kron(self.K, I3, format="csr")
        A = sp.bmat([[self.L3, Gn, Z, sp.csr_matrix((n3, nc))],
                     [Z, M3, -self.dt_kappa * K3, -DT],
                     [-K3, Z, M3, Z],
                     [self.D, Z, Z, sp.csr_matrix((nc, nc))]], format="csc")
        return A


def dense_lu(system: SaddleSystem):
    """Factoriser: the single-precision dense LU of the saddle system; returns its solve
    r -> z (the sparse near-field LU where the single-layer backend stores no matrix).

    A preconditioner needs no more: it is lagged, so it already differs from the current
    system by far more than the 1e-7 relative rounding of float32 (on the 642-node oblate
    at dt = 0.025 its solve departs from the double-precision one by 1e-4), and GMRES in
    double precision takes the residual to its tolerance. The single-precision LU takes half
    the memory, half the factorisation time and half the time per solve (a solve reads the
    whole factor: memory-bound).
    """
    if not system.G.stores_matrix:
        return near_field_lu(system)
    lu, piv = dense_la.lu_factor(system.dense(np.float32), overwrite_a=True,
                                 check_finite=True)
    return lambda r: dense_la.lu_solve((lu, piv), np.asarray(r, dtype=np.float32),
                                       check_finite=False).astype(np.float64)


#: the near-field system of a diagonal (lumped) mass matrix in its (3N + n_c)² form, s
#: eliminated (:meth:`SaddleSystem.near_field`), from this many nodes on; below, the
#: (6N + n_c)² form. Measured (MUMPS, the paper's initial system, two threads, two rounds,
#: 2026-12-22, an experiment reading MUMPS's INFOG(29); the solves and factorisations timed
#: as ``benchmarks/bench_near_field.py`` does): factor entries 2.0e7 (6N) against 3.0e7
#: (3N) at 2562 nodes, solves 18.9-19.5 against 19.5-20.6 ms, factorisations 0.88-1.31
#: against 1.83-2.09 s; at 10242 nodes 1.0e8 against 8.1e7, 77.6-80.6 against 56.7-58.8 ms,
#: 5.97-6.26 against 4.99-5.34 s. The boundary at their geometric mean
NEAR_FIELD_ELIMINATE_S_MIN = 5100


def near_field_lu(system: SaddleSystem):
    """Factoriser: the sparse LU (:func:`vesifem.linalg.sparse_lu`: MUMPS, else SuperLU) of
    the near-field system (module docstring; with a lumped M from
    :data:`NEAR_FIELD_ELIMINATE_S_MIN` nodes on in its (3N + n_c)² form);
    returns r (3N + n_c) -> the (v, γ) part of its solution with right-hand side r_1 in the
    velocity rows, r_2 in the constraint rows and zeros in the auxiliary (s, w) rows."""
    n3, nc = 3 * system.n, system.D.shape[0]
    A = system.near_field(eliminate_s=system.mass.diagonal is not None
                          and system.n >= NEAR_FIELD_ELIMINATE_S_MIN)
    m = A.shape[0] - nc  # the (v, s[, w]) unknowns
    lu = sparse_lu(A)

    def solve(r: np.ndarray) -> np.ndarray:
        rhs = np.zeros(m + nc)
        rhs[:n3] = r[:n3]
        rhs[m:] = r[n3:]
        z = lu(rhs)
        return np.concatenate([z[:n3], z[m:]])

    return solve


#: smooth velocity modes (per component) of :class:`CoarseCorrected`: the spherical
#: harmonics of degree <= 5 on a sphere. Measured (experiment, 2026-12-21: wall shear,
#: oblate v = 0.635, dt = 0.025, GMRES iterations of the first 10 semi-implicit steps, lagged
#: near-field LU, as many tension modes as velocity modes): 642 nodes 20-25 without, 10-22
#: with 16 modes, 12-18 with 36, 11-19 with 64; 2562 nodes 19-60 (median 32.5) without,
#: 10-31 (median 18) with 36, 9-24 (median 18) with 100
COARSE_VELOCITY_MODES = 36
#: smooth tension modes of :class:`CoarseCorrected`. Few: the coarse saddle problem must stay
#: inf-sup stable (36 velocity modes with 100 tension modes diverged at 642 nodes; 0, 9, 16
#: and 36 gave 13-18, 12-15, 12-15, 12-17 iterations)
COARSE_TENSION_MODES = 9


def smooth_modes(K: sp.spmatrix, M: sp.spmatrix, m: int) -> np.ndarray:
    """(N, m) the m lowest eigenvectors of K u = λ M u (the Laplace-Beltrami operator's
    smoothest modes, the constant first), M-orthonormal, by shift-invert Lanczos (ARPACK)
    from a fixed start vector, so that a rebuilt (resumed) factorisation gets the same modes.

    Args:
        K: (N, N) stiffness (symmetric positive semi-definite, constants in its kernel).
        M: (N, N) mass matrix (symmetric positive definite).
        m: modes wanted (at most N - 2).
    """
    n = K.shape[0]
    m = min(int(m), n - 2)
    area = float(M.sum())
    # a shift below the spectrum, relative to the lowest non-zero eigenvalue (2/R² on a
    # sphere of area 4πR²): K - σM is then positive definite
    w, V = sla.eigsh(sp.csc_matrix(K), k=m, M=sp.csc_matrix(M), sigma=-1.0 / area,
                     which="LM", v0=np.linspace(1.0, 2.0, n))
    return np.ascontiguousarray(V[:, np.argsort(w)])


def smooth_modes_or_none(K: sp.spmatrix, M: sp.spmatrix, m: int) -> np.ndarray | None:
    """:func:`smooth_modes`, or None (logged) where ARPACK does not converge: the callers
    then use their local preconditioner alone."""
    try:
        return smooth_modes(K, M, m)
    except sla.ArpackError as exc:  # (ArpackNoConvergence is one)
        logger.warning("coarse correction skipped, the smooth modes did not converge (%s): "
                       "the local preconditioner alone", exc)
        return None


class CoarseCorrected:
    """Factoriser: a base factoriser (the sparse :func:`near_field_lu`) with a coarse
    correction on the smooth modes, where the single-layer backend stores its matrix.

    The near-field LU misses the far part of G, which acts on every mode but matters for
    the smooth ones (its GMRES iterations hardly change when the near field is widened from
    1 to 2 element diameters: 20 and 20 at 642 nodes); a Galerkin problem on a coarse space
    Z of smooth fields, the lowest ``velocity_modes`` Laplace-Beltrami eigenvectors (each
    velocity component) and ``tension_modes`` of them at the tension nodes (plus the further
    multipliers, the volume's), supplies them:

        c = (Zᵀ A Z)⁻¹ Zᵀ r,   z = Z c + P_near (r - A Z c)

    (the coarse solve first, then the near-field LU on what is left: one preconditioner
    solve costs one near-field solve, one dense (size, k) product and two with the sparse
    Z). A Z is made once per
    factorisation by one single-layer product of k ≈ 120 columns
    (:meth:`SaddleSystem.matmat`, float32 BLAS), lagged with the factorisation as the
    near-field LU is. Where G is not stored (matrix-free corrected, FMM) A Z would cost k
    applies: the base factoriser alone is returned.

    Its price is that of the near-field LU (:func:`near_field_cost`): measured as there
    (``benchmarks/bench_refactor.py --prices``, one core,
    ``bench_refactor_prices_1221_coarse.csv``) it is 37, 35, 36 and 52 iterations' worth at
    162, 642, 2562 and 10242 nodes against the near-field LU's 34, 35, 33 and 35 in the same
    run (the factorisation took 0.084 / 0.286 / 2.03 / 22.7 s against 0.065 / 0.250 / 1.51 /
    14.3 s: at 10242 nodes the product with the stored 3.8 GB matrix adds ≈ 8 s). A price
    off by a factor f makes the cycle √f times the best one, which for linearly growing
    iterations costs (√f + 1/√f)/2 times the least: 1.02 for the 1.5 of 10242 nodes.

    Args:
        base: SaddleSystem -> solve of the local preconditioner.
        tension_nodes: (n_t,) the nodes of the tension unknowns (the first n_t rows of D).
        velocity_modes, tension_modes: coarse modes (0 velocity modes: the base alone).
    """

    def __init__(self, base: Callable[[SaddleSystem], Callable[[np.ndarray], np.ndarray]],
                 tension_nodes: np.ndarray, velocity_modes: int = COARSE_VELOCITY_MODES,
                 tension_modes: int = COARSE_TENSION_MODES):
        self.base = base
        self.tension_nodes = np.asarray(tension_nodes, dtype=np.int64)
        self.velocity_modes = int(velocity_modes)
        self.tension_modes = int(tension_modes)

    def space(self, system: SaddleSystem) -> np.ndarray | None:
        """(size, 3 m_v + m_t + n_extra) the coarse space Z, block-diagonal: the smooth
        modes ⊗ I3 in the velocity rows, the tension modes at the tension rows, unit vectors
        for the remaining multipliers; None where the modes did not converge."""
        n, n3, nc = system.n, 3 * system.n, system.D.shape[0]
        mv = min(self.velocity_modes, n - 2)
        mt = min(self.tension_modes, mv, self.tension_nodes.size)
        U = smooth_modes_or_none(system.K, system.mass.M, mv)
        if U is None:
            return None
        Zt = tension_space(U[:, :mt], self.tension_nodes, nc)
        Z = np.zeros((system.size, 3 * mv + Zt.shape[1]))
        for k in range(3):
            Z[k:n3:3, k * mv:(k + 1) * mv] = U
        Z[n3:, 3 * mv:] = Zt
        return Z

    def __call__(self, system: SaddleSystem) -> Callable[[np.ndarray], np.ndarray]:
        solve = self.base(system)
        if self.velocity_modes <= 0 or not system.G.stores_matrix:
            return solve
        Z = self.space(system)
        apply = None if Z is None else two_level(solve, Z, system.matmat(Z))
        return solve if apply is None else apply


def two_level(solve: Callable[[np.ndarray], np.ndarray], Z: np.ndarray,
              AZ: np.ndarray) -> Callable[[np.ndarray], np.ndarray] | None:
    """The coarse-first two-level preconditioner of A: r -> Z c + solve(r - A Z c) with
    c = (Zᵀ A Z)⁻¹ Zᵀ r (:class:`CoarseCorrected`).

    Args:
        solve: r (n,) -> the local preconditioner's approximation of A⁻¹ r.
        Z: (n, k) the coarse space.
        AZ: (n, k) A Z.

    Returns:
        The preconditioner's solve, or None (logged) where Zᵀ A Z is singular.
    """
    coarse = dense_la.lu_factor(Z.T @ AZ, check_finite=False)
    pivots = np.abs(np.diag(coarse[0]))
    # (a regular one: 2e-8 at 2562 nodes, dt = 1; one exactly singular: rounding, 1e-17)
    if not (np.isfinite(coarse[0]).all() and pivots.min() > 1e-14 * pivots.max()):
        logger.warning("coarse correction skipped, its Galerkin matrix is singular: the "
                       "local preconditioner alone")
        return None
    Zs = sp.csr_matrix(Z)  # (the saddle system's: a quarter of its entries are non-zero)
    ZsT = Zs.T.tocsr()

    def apply(r: np.ndarray) -> np.ndarray:
        c = dense_la.lu_solve(coarse, ZsT @ r, check_finite=False)
        return Zs @ c + solve(r - AZ @ c)

    return apply


def tension_space(U: np.ndarray, tension_nodes: np.ndarray, n_constraints: int) -> np.ndarray:
    """(n_c, m + n_c - n_t) a coarse space of the multipliers: the smooth modes U (N, m) at
    the tension nodes (n_t,) in the first n_t rows, unit vectors for the others (the
    volume's pressure)."""
    nt, m = tension_nodes.size, U.shape[1]
    Z = np.zeros((n_constraints, m + n_constraints - nt))
    Z[:nt, :m] = U[tension_nodes]
    Z[nt:, m:] = np.eye(n_constraints - nt)
    return Z


def factorisation_cost(size: int) -> float:
    """Price of one factorisation of a (size)² saddle system in GMRES iterations.

    An empirical model, 1.1 size^0.57, the least-squares power law through three
    measurements on one core of the reference machine (the sweep's set-up, wall shear at
    h0 = 1.1, oblate v = 0.635, fem-p1-lumped, the single-precision :func:`dense_lu`; an
    iteration timed as one preconditioner solve and one matvec, medians): a factorisation
    costs 0.0161 s against 0.000358 s per iteration at 162 nodes (size 649: 45 iterations),
    0.441 s against 0.00485 s at 642 nodes (size 2569: 91) and 13.4 s against 0.0615 s at
    2562 nodes (size 10249: 217). The LU is compute-bound and an iteration memory-bound and
    partly fixed overhead, so the ratio grows more slowly than the size. A deterministic
    count, not a timing, so that a resumed run makes the same choices as an uninterrupted
    one.

    Args:
        size: unknowns of the saddle system (3N + n_c).
    """
    return 1.1 * float(size) ** 0.57


def near_field_cost(size: int) -> float:
    """Price of one :func:`near_field_lu` factorisation of a (size)² saddle system in GMRES
    iterations (as :func:`factorisation_cost` for :func:`dense_lu`).

    An empirical model, 98 size^-0.154, the least-squares power law through four
    measurements on one core (``benchmarks/bench_refactor.py --prices``, table
    ``bench_refactor_prices.csv``; the set-up of :func:`factorisation_cost`, with the
    ``auto`` single-layer backend of each size; an iteration timed as one preconditioner
    solve and one matvec, medians): 32.6 iterations at 162 nodes (size 649), 30.0 at 642
    (2569), 31.3 at 2562 (10249), 15.8 at 10242 (40969, the corrected backend); the model
    is within 25 % of each. The sparse factorisation and its solve grow alike with N, so the
    price stays near 30, where the dense LU's grows from 45 to 217 over the same range:
    priced as a dense LU, a near-field factorisation at 2562 nodes was kept ≈ 7× too long.

    Args:
        size: unknowns of the saddle system (3N + n_c).
    """
    return 98.0 * float(size) ** -0.154


@dataclass
class _Factorisation:
    solve: Callable[[np.ndarray], np.ndarray] | None  # None: retired, not rebuilt on restore
    dt: float
    n: int
    cost: float
    age: int = 0
    iterations: int = 0  # charged so far: beyond the baseline
    points: np.ndarray | None = None  # the geometry its system was built at, if restorable
    baseline: int = 0  # GMRES iterations of its first solve (made fresh)


#: the fields of one factorisation in a :meth:`LaggedFactorisation.snapshot`
_META = ("dt", "n", "cost", "age", "iterations", "baseline")


class LaggedFactorisation:
    """Factorisations of the saddle system at earlier steps, used as GMRES preconditioners
    (``factorise``: :func:`dense_lu` or :func:`near_field_lu`).

    One factorisation serves every step size within a factor ``dt_ratio`` of its own (GMRES
    absorbs the difference in a few iterations: the step size only scales the stiff term
    w dt κ G B against the identity), so that adaptive steps, which change dt at almost every
    step and collapse and regrow it around rejections and flips, reuse at most ``keep``
    factorisations instead of factorising at every change; the iterations that a stale step
    size costs are charged to the rent-or-buy count below. Measured on the demo scene (642
    nodes, adaptive SBDF2 to γ̇t 12, 388 solves): window 1.5: 48 factorisations and 3501
    iterations; window 3: 32 and 3732, 19 % less in the units of the policy
    (10075 → 8115 iterations' worth), t_tr the same to 9 digits.

    When to refactorise is a rent-or-buy choice: a stale factorisation costs GMRES iterations
    that grow as the geometry moves away from it, a new one costs ``cost(size)`` iterations'
    worth of work (:func:`factorisation_cost`, :func:`near_field_cost`). What staleness costs
    is the iterations beyond those of the factorisation's first solve, its baseline (made
    fresh: 1 iteration for the dense LU, ≈ 20 for the near-field LU, which is inexact even
    when fresh; every choice pays the baseline, so only the excess is rent). A factorisation
    is retired once the excess iterations of its solves add up to its price R (for an excess
    that grows linearly with its age this is the cycle length of least total cost; for any
    counts it costs at most 2 + i_max/R times the best choice in hindsight, i_max the largest
    single excess: tests/test_refactor_policy.py), after a solve that needed more than
    ``max_iterations`` (the GMRES restart length), after ``refactor_every`` uses, or after
    :meth:`invalidate`. Charging whole solves instead made the near-field LU, whose solves
    take ≈ 20 iterations at any age, refactorise every second step once priced right
    (2562 nodes, the paper's set-up, 20 steps: 14 factorisations against 3, GMRES median 23
    against 25, 2.80 against 2.43 s per step).

    A checkpoint keeps the factorisations as the geometry each was built at
    (:meth:`snapshot`, a few N × 3 arrays instead of the (4N)² factors); a resumed run
    rebuilds them from it (:meth:`restore`) and makes the same choices, with the same
    factors, as an uninterrupted one, so it ends bitwise identically. A factorisation whose
    geometry is not the current mesh's (kept across edge flips: :meth:`forget_geometry`)
    cannot be rebuilt; then :meth:`snapshot` returns None and the run invalidates instead
    (refactorising at the checkpoint, as a resumed run does).

    Args:
        refactor_every: uses of one factorisation before it is rebuilt.
        max_iterations: GMRES iterations of one solve beyond which it is rebuilt.
        dt_ratio: largest ratio of step sizes one factorisation serves.
        keep: factorisations kept at most.
        factorise: SaddleSystem -> solve function of the preconditioner.
        cost: system size -> price of a factorisation in GMRES iterations.
    """

    def __init__(self, refactor_every: int = 100, max_iterations: int = 40,
                 dt_ratio: float = 3.0, keep: int = 2,
                 factorise: Callable[[SaddleSystem], Callable] = dense_lu,
                 cost: Callable[[int], float] = factorisation_cost):
        self.factorise = factorise
        self.cost = cost
        self.refactor_every = int(refactor_every)
        self.max_iterations = int(max_iterations)
        self.dt_ratio = float(dt_ratio)
        self.keep = int(keep)
        self._entries: list[_Factorisation] = []
        self._current: _Factorisation | None = None
        self.factorisations = 0

    def invalidate(self) -> None:
        """The next call of :meth:`preconditioner` refactorises."""
        self._entries = []
        self._current = None

    def _find(self, dt: float, n: int) -> _Factorisation | None:
        for e in self._entries:
            if e.n == n and max(dt / e.dt, e.dt / dt) <= self.dt_ratio * (1 + 1e-12) \
                    and e.age < self.refactor_every:
                return e
        return None

    def preconditioner(self, system: SaddleSystem, dt: float,
                       points: np.ndarray | None = None) -> tuple[sla.LinearOperator, bool]:
        """The preconditioner for ``system`` at step size ``dt`` and whether it was factorised
        just now. ``points`` (N, 3): the geometry ``system`` was built at, kept with a new
        factorisation so that :meth:`restore` can rebuild it (None: not restorable)."""
        entry = self._find(dt, system.n)
        fresh = entry is None
        if entry is None:
            # the factorisations it replaces are released first (the current one too), so
            # that two of them are never held at once: at 10242 nodes each MUMPS
            # factorisation holds ≈ 1.5 GB
            self._current = None
            self._entries = [e for e in self._entries
                             if not (e.n == system.n and max(dt / e.dt, e.dt / dt)
                                     <= self.dt_ratio * (1 + 1e-12))]
            entry = _Factorisation(self.factorise(system), dt, system.n,
                                   float(self.cost(system.size)),
                                   points=None if points is None else np.array(points))
            self._entries = (self._entries + [entry])[-self.keep:]
            self.factorisations += 1
        self._current = entry
        assert entry.solve is not None  # _find returns usable factorisations only
        P = sla.LinearOperator((system.size,) * 2, dtype=np.float64, matvec=entry.solve)
        return P, fresh

    def forget_geometry(self) -> None:
        """The kept factorisations stay usable but can no longer be rebuilt (the mesh they
        were built on changed)."""
        for e in self._entries:
            e.points = None

    def snapshot(self) -> dict[str, np.ndarray] | None:
        """The kept factorisations as arrays (``precond_meta`` (k, 6): dt, n, cost, age,
        iterations, baseline; ``precond_points`` (k, N, 3)), or None if one of them cannot be
        rebuilt. Retired ones are kept as metadata (their place in the list decides which
        others a new factorisation pushes out)."""
        live = [e for e in self._entries if e.age < self.refactor_every]
        if any(e.points is None for e in live):
            return None
        shape = live[0].points.shape if live else (0, 3)  # type: ignore[union-attr]
        points = np.zeros((len(self._entries), *shape))
        for k, e in enumerate(self._entries):
            if e.age < self.refactor_every:
                points[k] = e.points
        meta = np.array([[float(getattr(e, f)) for f in _META] for e in self._entries])
        return {"precond_meta": meta.reshape(-1, len(_META)), "precond_points": points}

    def restore(self, snapshot: dict[str, np.ndarray],
                build: Callable[[np.ndarray, float], SaddleSystem]) -> None:
        """The factorisations of a :meth:`snapshot`, rebuilt: ``build(points, dt)`` is the
        saddle system at that geometry and step size (the same one the factorisation was made
        of). Rebuilt ones do not count in :attr:`factorisations` (made by this object)."""
        entries = []
        for row, points in zip(snapshot["precond_meta"], snapshot["precond_points"]):
            dt, n, cost, age, iterations = row[:5]
            baseline = row[5] if row.size > 5 else 0.0  # (older checkpoints: no baseline)
            live = age < self.refactor_every
            solve = self.factorise(build(points, float(dt))) if live else None
            entries.append(_Factorisation(solve, float(dt), int(n), float(cost), int(age),
                                          int(iterations), np.array(points) if live else None,
                                          int(baseline)))
        self._entries = entries
        self._current = None

    def budget(self) -> int:
        """GMRES iterations that a solve with the current, kept factorisation may take before
        it is abandoned for a fresh one: the price of a new factorisation (``cost``, at least
        ``max_iterations``). Rent-or-buy within one solve: a stale factorisation that does
        not converge in as many iterations as a new one costs has cost at most twice what
        refactorising at once would have (a kept factorisation across edge flips took up to
        388 iterations in one solve, where the price at 642 nodes is 97)."""
        if self._current is None:
            raise RuntimeError("budget() needs a current factorisation (preconditioner())")
        return max(self.max_iterations, int(np.ceil(self._current.cost)))

    def discard_current(self) -> None:
        """Drop the factorisation just used (it failed: the next call rebuilds it)."""
        self._entries = [e for e in self._entries if e is not self._current]
        self._current = None

    def record(self, iterations: int) -> None:
        """Count one use of the current factorisation and its GMRES iterations beyond its
        baseline (its first solve's, which sets it); retire it once they have paid for a new
        one, or if this solve needed too many."""
        if self._current is None:
            return
        e = self._current
        if e.age == 0:
            e.baseline = int(iterations)
        e.age += 1
        e.iterations += max(0, int(iterations) - e.baseline)
        if e.iterations >= e.cost or iterations > self.max_iterations:
            e.age = self.refactor_every
