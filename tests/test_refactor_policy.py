"""The rent-or-buy refactorisation policy of the lagged saddle-system preconditioner.

The policy (``LaggedFactorisation``) retires a factorisation once the GMRES iterations of its
solves beyond its first (fresh) solve's add up to the price of a new one. For an excess that
grows linearly with the age of the factorisation, it_k = b + c k, a cycle of m solves costs
R + b m + c m²/2, least per solve at m = √(2R/c), which is exactly where the accumulated excess
reaches R; for any sequence the rule costs at most twice the best choice in hindsight (the
ski-rental bound). Both are checked on synthetic iteration counts against the best fixed cycle
length found by enumeration, with b = 1 (an exact preconditioner when fresh: the dense LU) and
b = 20 (the near-field LU).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from conftest import oblate_saddle_system

from vesifem.dynamics.semi_implicit import (
    LaggedFactorisation,
    factorisation_cost,
    near_field_cost,
)


@dataclass(frozen=True)
class _System:  # what the policy reads of a SaddleSystem
    n: int = 10
    size: int = 41


def _policy(price: float, **kw) -> LaggedFactorisation:
    return LaggedFactorisation(factorise=lambda system: (lambda r: r), cost=lambda size: price,
                               **kw)


def _simulate(price: float, iterations, steps: int) -> tuple[float, int]:
    """Total cost (iterations + price per factorisation) of ``steps`` solves whose iteration
    count is ``iterations(age)`` (age: solves since the factorisation, 0 for the first)."""
    pre = _policy(price, refactor_every=10**6, max_iterations=10**6)
    total, age = 0.0, 0
    for _ in range(steps):
        _, fresh = pre.preconditioner(_System(), 0.1)
        age = 0 if fresh else age + 1
        it = iterations(age)
        total += it
        pre.record(it)
    return total + price * pre.factorisations, pre.factorisations


def _best_fixed_cycle(price: float, iterations, steps: int) -> float:
    best = np.inf
    for m in range(1, steps + 1):
        total = 0.0
        for k in range(steps):
            total += iterations(k % m)
        best = min(best, total + price * -(-steps // m))
        if m > 1 and total > best:
            break
    return best


def test_a_factorisation_is_retired_when_its_iterations_pay_for_a_new_one():
    pre = _policy(50.0)
    _, fresh = pre.preconditioner(_System(), 0.1)
    assert fresh
    for it in (1, 10, 15, 20):  # 46 < 50
        pre.record(it)
        assert not pre.preconditioner(_System(), 0.1)[1]
    pre.record(10)  # 56 >= 50
    assert pre.preconditioner(_System(), 0.1)[1]
    assert pre.factorisations == 2


def test_one_slow_solve_or_a_far_step_size_refactorises():
    pre = _policy(1e9, max_iterations=40)
    pre.preconditioner(_System(), 0.1)
    pre.record(41)
    assert pre.preconditioner(_System(), 0.1)[1]
    pre.record(5)
    assert not pre.preconditioner(_System(), 0.25)[1]  # within dt_ratio 3
    pre.record(5)
    assert pre.preconditioner(_System(), 0.35)[1]  # a second one for the other step size
    pre.record(5)
    assert not pre.preconditioner(_System(), 0.1)[1]  # both kept (keep = 2)
    pre.invalidate()
    assert pre.preconditioner(_System(), 0.1)[1]


@pytest.mark.parametrize("price,slope", [(140.0, 1.5), (220.0, 1.3), (60.0, 4.0)])
def test_linear_growth_costs_what_the_best_cycle_costs(price, slope):
    def iterations(age):
        return 1 if age == 0 else 10 + slope * age  # measured shape: a jump, then linear

    steps = 400
    cost, _ = _simulate(price, iterations, steps)
    best = _best_fixed_cycle(price, iterations, steps)
    assert cost <= 1.1 * best


@pytest.mark.parametrize("price,slope", [(30.0, 0.6), (30.0, 2.0), (100.0, 0.6)])
def test_an_inexact_preconditioner_is_charged_only_what_its_age_adds(price, slope):
    """The near-field LU's solves take ≈ 20 iterations even when fresh (measured at 642
    nodes: 24 fresh, +0.6 per step; its price ≈ 30, :func:`near_field_cost`). Charging whole
    solves retired it after two (35 iterations' worth per solve against 26 for the best
    cycle at price 30, slope 0.6): the baseline is paid by every choice."""
    def iterations(age):
        return 20 + slope * age

    steps = 400
    cost, _ = _simulate(price, iterations, steps)
    assert cost <= 1.1 * _best_fixed_cycle(price, iterations, steps)


@pytest.mark.parametrize("f", [1.5, 1 / 1.5])
def test_a_mispriced_factorisation_costs_what_the_square_root_rule_says(f):
    """The coarse-corrected near-field LU is priced as the near-field LU
    (:class:`~vesifem.dynamics.semi_implicit.CoarseCorrected`: 52 against 35 iterations'
    worth at 10242 nodes). Priced f R instead of R, the policy keeps a cycle √f times the
    best, which for linear growth costs (√f + 1/√f)/2 times the least (1.02 at f = 1.5);
    checked with the true price R charged per factorisation and the slack of the exactly
    priced test above (1.1)."""
    price, slope = 30.0, 0.6

    def iterations(age):
        return 12 + slope * age  # inexact even when fresh, as the near-field LU

    steps = 400
    pre = _policy(f * price, refactor_every=10**6, max_iterations=10**6)
    total = 0.0
    age = 0
    for _ in range(steps):
        _, fresh = pre.preconditioner(_System(), 0.1)
        age = 0 if fresh else age + 1
        total += iterations(age)
        pre.record(iterations(age))
    cost = total + price * pre.factorisations
    bound = (np.sqrt(f) + 1 / np.sqrt(f)) / 2
    assert cost <= 1.1 * bound * _best_fixed_cycle(price, iterations, steps)


@pytest.mark.parametrize("jump", [5.0, 40.0, 200.0])
def test_any_growth_costs_at_most_the_ski_rental_bound(jump):
    def iterations(age):  # flat, then a jump: the worst case of rent or buy
        return 1 if age == 0 else (3.0 if age < 6 else jump)

    price = 100.0
    cost, _ = _simulate(price, iterations, 300)
    assert cost <= (2.0 + jump / price) * _best_fixed_cycle(price, iterations, 300)


def test_the_price_grows_with_the_system_as_measured():
    # the docstring's measurements (factorisation / iteration seconds at three sizes)
    assert factorisation_cost(649) == pytest.approx(0.0161 / 0.000358, rel=0.1)
    assert factorisation_cost(2569) == pytest.approx(0.441 / 0.00485, rel=0.1)
    assert factorisation_cost(10249) == pytest.approx(13.4 / 0.0615, rel=0.1)


def test_the_near_field_price_is_the_measured_one():
    # near_field_cost's docstring: factorisation / iteration seconds measured at four sizes
    # (benchmarks/output/bench_refactor_prices.csv); the power law is within 25 % of each
    for size, price in [(649, 32.6), (2569, 30.0), (10249, 31.3), (40969, 15.8)]:
        assert near_field_cost(size) == pytest.approx(price, rel=0.25)


@pytest.mark.parametrize("operator", ["fem-p1-lumped", "loop"])
def test_saddle_matvec_is_the_dense_system(operator, rng):
    """The matrix-free product that GMRES uses (one single-layer product per iteration) is
    the dense saddle matrix that the LU factorises: mixed K M⁻¹K form (finite elements) and
    the operator's own Hessian (Loop), wall, volume constraint, 162 nodes."""
    system = oblate_saddle_system(operator, own_hessian=operator == "loop")
    assert (system.H is None) == (operator != "loop")
    z = rng.normal(size=system.size)
    A = system.dense()
    assert np.abs(system.matvec(z) - A @ z).max() <= 1e-12 * np.abs(A).max() * np.abs(z).sum()


def test_a_snapshot_rebuilds_the_same_factorisations_in_the_same_state():
    """A checkpoint keeps the geometry of each factorisation, not its factors: restore
    rebuilds every usable one from the system at that geometry and step size, with its age,
    charged iterations and baseline, skips retired ones, and the rebuilt policy makes the
    same choices (here: reuse, then retirement at the same solve) as the original."""
    made = []

    def factorise(system):
        made.append(system)
        return lambda r: r

    def policy():
        return LaggedFactorisation(factorise=factorise, cost=lambda size: 50.0)

    pre = policy()
    X1, X2 = np.full((10, 3), 1.0), np.full((10, 3), 2.0)
    pre.preconditioner(_System(), 0.1, X1)
    pre.record(3)  # the fresh solve: baseline 3
    pre.preconditioner(_System(), 0.1, X1)
    pre.record(33)  # 30 of 50
    pre.preconditioner(_System(), 1.0, X2)  # outside the window: a second one
    pre.record(60)  # one solve above max_iterations (40): retired at once
    snap = pre.snapshot()
    assert snap is not None and snap["precond_meta"].shape == (2, 6)

    made.clear()
    built = []
    restored = policy()
    restored.restore(snap, lambda points, dt: built.append((points.copy(), dt)) or _System())
    assert len(built) == 1 and np.array_equal(built[0][0], X1) and built[0][1] == 0.1
    assert len(made) == 1 and restored.factorisations == 0  # rebuilt, not counted as new
    for p in (pre, restored):
        assert not p.preconditioner(_System(), 0.1)[1]  # the kept one is reused
        p.record(18)  # 45 of 50 (beyond the baseline 3)
        assert not p.preconditioner(_System(), 0.1)[1]
        p.record(13)  # 55: retired
        assert p.preconditioner(_System(), 0.1)[1]

    pre.forget_geometry()  # e.g. edge flips changed the mesh it was built on
    assert pre.snapshot() is None


def test_the_sparse_lu_solves_the_near_field_system_as_lapack_does():
    """:func:`vesifem.linalg.sparse_lu` (MUMPS where PETSc has it) on the near-field saddle
    system of 162 nodes: the same solution as a dense LAPACK solve to rounding (residual
    1e-10), the same bits from two factorisations (a resumed run rebuilds it), and a singular
    matrix refused with a RuntimeError."""
    import scipy.sparse as sp

    from vesifem.linalg import sparse_lu

    A = oblate_saddle_system().near_field()
    b = np.random.default_rng(3).normal(size=A.shape[0])
    x = sparse_lu(A)(b)
    ref = np.linalg.solve(A.toarray(), b)
    assert np.linalg.norm(A @ x - b) <= 1e-10 * np.linalg.norm(b)
    assert np.linalg.norm(x - ref) <= 1e-8 * np.linalg.norm(ref)
    assert np.array_equal(sparse_lu(A)(b), x)
    singular = sp.csr_matrix(np.array([[1.0, 2.0], [2.0, 4.0]]))
    with pytest.raises(RuntimeError):
        sparse_lu(singular)(np.ones(2))


def _extended_system_residual(S, z: np.ndarray, r: np.ndarray) -> float:
    """The solve z = (v, γ) of a near-field system with its auxiliary unknowns
    w = M⁻¹K v and s = M⁻¹(dt κ K w + Dᵀγ) put into the extended system of the module
    docstring, built here from the system's parts, with right-hand side (r_1, 0, 0, r_2):
    the largest residual relative to ‖A‖₁‖x‖∞ + ‖rhs‖∞."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    n3, nc = 3 * S.n, S.D.shape[0]
    v, gamma = z[:n3], z[n3:]
    I3 = sp.eye(3, format="csr")
    M3, K3 = sp.kron(S.mass.M, I3, format="csc"), sp.kron(S.K, I3, format="csr")
    w = sla.spsolve(M3, K3 @ v)
    s = sla.spsolve(M3, S.dt_kappa * (K3 @ w) + S.DT @ gamma)
    A = sp.bmat([[S.L3, S.G.near_matrix(), None, sp.csr_matrix((n3, nc))],
                 [None, M3, -S.dt_kappa * K3, -S.DT],
                 [-K3, None, M3, None],
                 [S.D, None, None, sp.csr_matrix((nc, nc))]], format="csr")
    x = np.concatenate([v, s, w, gamma])
    rhs = np.concatenate([r[:n3], np.zeros(2 * n3), r[n3:]])
    return float(np.abs(A @ x - rhs).max()
                 / (sla.norm(A, 1) * np.abs(x).max() + np.abs(rhs).max()))


@pytest.mark.parametrize("operator, eliminate_s, factor",
                         [("fem-p1-lumped", False, 6), ("fem-p1-lumped", True, 3),
                          ("fem-p1", False, 9)])
def test_each_near_field_form_solves_the_extended_system_of_the_module_docstring(
        operator, eliminate_s, factor):
    """Each form of the near-field system (9N + n_c unknowns for a consistent M; 6N + n_c,
    w eliminated, or 3N + n_c, s too, for a lumped one) solved by
    :func:`vesifem.linalg.sparse_lu` satisfies the extended system built from the parts to
    the residual of a backward-stable solve (1e-10 of ‖A‖‖x‖), and so does the
    preconditioner's own solve (:func:`near_field_lu`, which picks the form by the mesh
    size: 6N + n_c at 162 nodes)."""
    from vesifem.dynamics.semi_implicit import NEAR_FIELD_ELIMINATE_S_MIN, near_field_lu
    from vesifem.linalg import sparse_lu

    S = oblate_saddle_system(operator)
    n3, nc = 3 * S.n, S.D.shape[0]
    assert (S.mass.diagonal is not None) == (operator == "fem-p1-lumped")
    A = S.near_field(eliminate_s=eliminate_s)
    assert A.shape[0] == factor * S.n + nc
    r = np.random.default_rng(5).normal(size=n3 + nc)
    m = A.shape[0] - nc
    rhs = np.zeros(A.shape[0])
    rhs[:n3], rhs[m:] = r[:n3], r[n3:]
    z = sparse_lu(A)(rhs)
    assert _extended_system_residual(S, np.concatenate([z[:n3], z[m:]]), r) <= 1e-10
    assert S.n < NEAR_FIELD_ELIMINATE_S_MIN
    assert _extended_system_residual(S, near_field_lu(S)(r), r) <= 1e-10


def test_s_is_eliminated_only_with_a_lumped_mass_matrix():
    with pytest.raises(ValueError, match="diagonal"):
        oblate_saddle_system("fem-p1").near_field(eliminate_s=True)


_LEAK_PROBE = """
import gc, os, numpy as np, scipy.sparse as sp
from vesifem.linalg import sparse_lu
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
n = 150
L1 = sp.diags([-1.0, 2.5, -1.0], [-1, 0, 1], shape=(n, n))
A = (sp.kron(L1, sp.eye(n)) + sp.kron(sp.eye(n), L1)).tocsr()
b = np.ones(A.shape[0])
sparse_lu(A)(b)
gc.collect()
r0 = rss()
live = [sparse_lu(A), sparse_lu(A)]
two = rss() - r0
del live
gc.collect()
r1 = rss()
for _ in range(10):
    sparse_lu(A)(b)
    gc.collect()
print(two, rss() - r1)
"""


def test_dropped_sparse_factorisations_free_their_memory():
    """A run refactorises its near-field preconditioner every few steps and drops the old
    solve: the factors must go with it. petsc4py >= 3.18 only queues a freed wrapper's PETSc
    object for destruction, and every dropped factorisation stayed in memory (a 2562-node
    sweep case grew 0.6 GB/min until its worker was killed). Reference: the resident memory
    that two live factorisations of a 22500-unknown 2D Laplacian take; ten factorisations
    made and dropped one after another must take less than that. Measured in a fresh
    interpreter: in a long one the allocator reuses pages freed by earlier tests, and two
    live factorisations need not grow the resident memory at all."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _LEAK_PROBE], capture_output=True, text=True,
                         check=True, timeout=300)
    two, growth = (int(x) for x in out.stdout.split())
    assert two > 0
    assert growth < two, (growth, two)


def test_a_replaced_factorisation_is_released_before_its_successor_is_made():
    """When a factorisation is retired (its excess iterations paid for a new one) or
    discarded (a failed stale solve), the policy lets go of it before it makes the next:
    two are never alive at once for one step size. At 10242 nodes each near-field MUMPS
    factorisation holds ≈ 1.5 GB; holding the old one while the new one was made raised a
    three-step run's peak from 6.5 to 7.4 GiB (measured, 2026-12-20). Counted by weak
    references to the solve objects the factoriser returns, at the moment it is called."""
    import gc
    import weakref

    alive: weakref.WeakSet = weakref.WeakSet()
    seen: list[int] = []

    class _Solve:
        def __call__(self, r):
            return r

    def factorise(system):
        gc.collect()
        seen.append(len(alive))
        solve = _Solve()
        alive.add(solve)
        return solve

    pre = LaggedFactorisation(factorise=factorise, cost=lambda size: 5.0)
    system = _System()
    P, fresh = pre.preconditioner(system, 0.1)
    assert fresh
    pre.record(3)  # the baseline
    pre.record(20)  # 17 iterations beyond it: more than the price, retired
    del P  # (what the solver holds of it ends with its step)
    P, fresh = pre.preconditioner(system, 0.1)
    assert fresh
    pre.discard_current()  # a failed stale solve
    del P
    _, fresh = pre.preconditioner(system, 0.1)
    assert fresh and seen == [0, 0, 0]


def test_a_krylov_budget_counts_iterations_across_restarts():
    """``linalg.gmres(budget=k)`` abandons a solve at its (k+1)-th inner iteration whatever
    the restart length (info BUDGET_SPENT, no iterate), and leaves a solve that converges
    within k iterations as it is (the same iterate, bit for bit). The system: diagonal, 200
    distinct eigenvalues in [1, 1e3], on which restarted GMRES(20) needs more than 30
    iterations to reach 1e-10 (asserted)."""
    from vesifem import linalg

    A = np.diag(np.linspace(1.0, 1e3, 200))
    b = np.random.default_rng(1).normal(size=200)
    free = linalg.gmres(A, b, 1e-10, restart=20, maxiter=50)
    assert free.info == 0 and free.iterations > 30
    cut = linalg.gmres(A, b, 1e-10, restart=20, maxiter=50, budget=30)
    assert cut.info == linalg.BUDGET_SPENT and cut.iterations == 31
    assert not cut.converged(1e-10)
    whole = linalg.gmres(A, b, 1e-10, restart=20, maxiter=50, budget=free.iterations)
    assert whole.info == 0 and whole.iterations == free.iterations
    assert np.array_equal(whole.x, free.x)


def test_a_stale_factorisation_is_abandoned_after_its_price_in_iterations(monkeypatch):
    """A factorisation kept across edge flips (built on the old connectivity, at the old
    geometry) can be a poor preconditioner: here the 162-node oblate near the wall, twisted
    about the vorticity axis (by ±0.6π from pole to pole) and re-triangulated by 92 flips.
    It gets a budget of as many iterations as a new factorisation costs
    (``LaggedFactorisation.budget``: 45 at this size); then a fresh factorisation takes
    over. Counted as single-layer products (matvecs of the saddle system): at most that budget
    (and the iteration that exceeds it) plus the fresh solve and the residual checks, and the
    reported iterations include the failed attempt; the velocity is the fresh model's to the
    GMRES tolerance. (Before the cap this stale solve ran the full 400 iterations and
    reported only the fresh one's.)"""
    from vesifem.dynamics.model import VesicleModel
    from vesifem.dynamics.prepare import spheroid_mesh
    from vesifem.dynamics.semi_implicit import SaddleSystem
    from vesifem.geometry.flips import delaunay_flips
    from vesifem.geometry.mesh import SurfaceMesh
    from vesifem.operators import make_operator

    mesh = spheroid_mesh(0.635, "oblate", 2, 1)
    X = np.asarray(mesh.points).copy()
    X[:, 1] += 1.1 - X[:, 1].mean()
    tri = np.asarray(mesh.triangles)
    c = X.mean(axis=0)
    P = X - c
    phi = 0.6 * np.pi * P[:, 2] / np.abs(P[:, 2]).max()
    Q = c + np.stack([np.cos(phi) * P[:, 0] - np.sin(phi) * P[:, 1],
                      np.sin(phi) * P[:, 0] + np.cos(phi) * P[:, 1], P[:, 2]], axis=1)
    flipped, n_flips = delaunay_flips(Q, tri)
    assert n_flips > 50

    def model(points, triangles):
        op = make_operator("fem-p1-lumped", SurfaceMesh(points, triangles))
        return VesicleModel(op, wall=True, shear_rate=2.0, volume_constraint=True,
                            gmres_rtol=1e-8)  # (the velocities compared to 100 rtol below)

    old = model(X, tri)
    old.solve_semi_implicit(X, 0.05)
    fresh = model(Q, flipped)
    ref = fresh.solve_semi_implicit(Q, 0.05)
    kept = model(Q, flipped)
    kept.preconditioner = old.preconditioner  # as a run does across flips
    calls = [0]
    matvec = SaddleSystem.matvec

    def counted(self, z):
        calls[0] += 1
        return matvec(self, z)

    monkeypatch.setattr(SaddleSystem, "matvec", counted)
    vf = kept.solve_semi_implicit(Q, 0.05)
    # the price of a factorisation of the (3N + N + 1)² system (velocities, tensions, pressure)
    cycle = int(np.ceil(factorisation_cost(4 * Q.shape[0] + 1)))
    assert old.preconditioner.factorisations == 2  # the stale one was replaced
    assert vf.gmres_iterations > cycle  # the failed attempt is reported
    # one product per iteration, plus three per attempt (scipy's initial and final
    # residuals, the true-residual check of vesifem.linalg)
    assert calls[0] <= vf.gmres_iterations + 6
    assert vf.gmres_iterations <= cycle + 1 + ref.gmres_iterations
    assert np.abs(vf.velocity - ref.velocity).max() <= 1e-6 * np.abs(ref.velocity).max()
