"""Krylov solves behind one interface (the scipy keyword shim and the iteration counter), and
the sparse direct solver.

scipy renamed the relative tolerance of its Krylov solvers ``tol`` -> ``rtol`` (1.12) and
dropped ``tol`` (1.14); Debian 12 ships 1.10, Debian 13 1.15. Every Krylov call in vesifem
goes through :func:`gmres` or :func:`cg`, which pass the tolerance under the name the installed
scipy knows, count the iterations once, and return the true relative residual.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla


def tolerance_keyword(fn: Callable) -> str:
    """The name of the relative-tolerance argument of the installed scipy's Krylov ``fn``."""
    return "rtol" if "rtol" in inspect.signature(fn).parameters else "tol"


class KrylovError(RuntimeError):
    """A Krylov solve did not converge (the message says which and how far it got)."""


@dataclass(frozen=True)
class KrylovResult:
    """Outcome of one Krylov solve.

    Attributes:
        x: (n,) the solution.
        info: scipy's exit code (0: converged).
        iterations: inner iterations (GMRES) or iterations (CG).
        residual: |A x - b| / |b| (0 for b = 0).
    """

    x: np.ndarray
    info: int
    iterations: int
    residual: float

    def converged(self, rtol: float, slack: float = 10.0) -> bool:
        """True if scipy reported success and the true residual is within ``slack`` × rtol."""
        return self.info == 0 and bool(np.isfinite(self.residual)) and \
            self.residual <= slack * rtol


class _Budget(Exception):
    """The iteration budget of a Krylov solve is spent (raised from its callback)."""


#: KrylovResult.info of a solve stopped by its iteration budget
BUDGET_SPENT = -100


def _solve(fn: Callable, A, b: np.ndarray, rtol: float, budget: int | None = None,
           **kwargs) -> KrylovResult:
    b = np.asarray(b, dtype=np.float64)
    bnorm = float(np.linalg.norm(b))
    if bnorm == 0.0:
        return KrylovResult(np.zeros_like(b), 0, 0, 0.0)
    count = [0]

    def cb(_):
        count[0] += 1
        if budget is not None and count[0] > budget:
            raise _Budget

    try:
        x, info = fn(A, b, atol=0.0, callback=cb, **{tolerance_keyword(fn): rtol}, **kwargs)
    except _Budget:  # scipy keeps its iterate to itself: the solve is abandoned
        return KrylovResult(np.full_like(b, np.nan), BUDGET_SPENT, count[0], np.inf)
    residual = float(np.linalg.norm(A @ x - b)) / bnorm
    return KrylovResult(x, int(info), count[0], residual)


def gmres(A, b: np.ndarray, rtol: float, *, x0: np.ndarray | None = None, M=None,
          restart: int = 60, maxiter: int | None = None,
          budget: int | None = None) -> KrylovResult:
    """Restarted GMRES (scipy) for A x = b to relative residual ``rtol``.

    Args:
        A: (n, n) matrix or LinearOperator.
        b: (n,) right-hand side.
        rtol: relative residual (absolute tolerance 0).
        x0: initial guess.
        M: preconditioner (a matrix or LinearOperator approximating A⁻¹).
        restart: restart length.
        maxiter: restart cycles.
        budget: inner iterations in all (across restarts) beyond which the solve is abandoned
            unconverged (at the iteration after them): ``info`` :data:`BUDGET_SPENT`, x NaN,
            residual inf (None: no budget beyond ``maxiter`` cycles). A cycle can end early,
            on scipy's estimate of the preconditioned residual, and the next one go on to
            the tolerance: a budget counts iterations where ``maxiter`` counts cycles.

    Returns:
        :class:`KrylovResult` (iterations: inner iterations); b = 0 gives x = 0 at once.
    """
    return _solve(sla.gmres, A, b, rtol, budget, x0=x0, M=M, restart=restart,
                  maxiter=maxiter, callback_type="pr_norm")


def cg(A, b: np.ndarray, rtol: float, *, x0: np.ndarray | None = None, M=None,
       maxiter: int | None = None) -> KrylovResult:
    """Conjugate gradients (scipy) for a symmetric positive definite A; arguments as
    :func:`gmres`."""
    return _solve(sla.cg, A, b, rtol, x0=x0, M=M, maxiter=maxiter)


def mumps_available() -> bool:
    """Whether petsc4py (installed with DOLFINx) is importable and its PETSc has MUMPS."""
    try:
        from petsc4py import PETSc
    except ImportError:
        return False
    return bool(PETSc.Sys.hasExternalPackage("mumps"))


def sparse_lu(A: sp.spmatrix) -> Callable[[np.ndarray], np.ndarray]:
    """Factorise a sparse square matrix; returns its solve b (n,) -> x (n,).

    MUMPS (sequential, through petsc4py) where PETSc has it, else scipy's SuperLU with the
    COLAMD ordering. MUMPS orders the matrix for fill far better than COLAMD does on the
    surface-mesh systems of the near-field preconditioner (:mod:`vesifem.dynamics.semi_implicit`):
    on the 642-node system (size 6421) its factors hold 4.0e6 entries against SuperLU's 8.5e6
    and it factorises in 1.4 s against 11.4 s; at 2562 nodes (size 25621) 2.3e7 entries in
    ≈ 10 s, where SuperLU took 122 s (one core; the second pair measured on a shared machine).

    Args:
        A: (n, n) sparse matrix.

    Raises:
        RuntimeError: the matrix is singular (either solver's message).
    """
    A = sp.csr_matrix(A, dtype=np.float64)
    A.sort_indices()
    if not mumps_available():
        lu = sla.splu(A.tocsc(), permc_spec="COLAMD")
        return lu.solve
    from petsc4py import PETSc

    # petsc4py >= 3.18 does not destroy a PETSc object when its Python wrapper is freed: it
    # queues it for PETSc.garbage_cleanup. Without this call every factorisation dropped by
    # the caller stayed in memory (measured: a 2562-node sweep case grew by 0.6 GB/min until
    # its Dask worker was killed at its memory limit); here the earlier ones are destroyed.
    if hasattr(PETSc, "garbage_cleanup"):
        PETSc.garbage_cleanup(PETSc.COMM_SELF)
    n = A.shape[0]
    it = PETSc.IntType
    mat = PETSc.Mat().createAIJ(size=A.shape, comm=PETSc.COMM_SELF,
                                csr=(A.indptr.astype(it), A.indices.astype(it), A.data))
    ksp = PETSc.KSP().create(PETSc.COMM_SELF)
    ksp.setOperators(mat)
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("lu")
    pc.setFactorSolverType("mumps")
    try:
        ksp.setUp()
    except PETSc.Error as exc:
        raise RuntimeError(f"the MUMPS factorisation failed (PETSc error {exc.ierr})") from None
    status = pc.getFactorMatrix().getMumpsInfog(1)  # < 0: an error, -10: singular
    if status < 0:
        raise RuntimeError(f"the MUMPS factorisation failed (INFOG(1) = {status}"
                           f"{': the matrix is singular' if status == -10 else ''})")

    def solve(b: np.ndarray) -> np.ndarray:
        x = np.empty(n)
        bv = PETSc.Vec().createWithArray(np.ascontiguousarray(b, dtype=np.float64),
                                         comm=PETSc.COMM_SELF)
        xv = PETSc.Vec().createWithArray(x, comm=PETSc.COMM_SELF)
        ksp.solve(bv, xv)
        bv.destroy()
        xv.destroy()
        return x

    return solve  # (its closure keeps the KSP, and with it the matrix and the factors)
