"""Single-layer backends (vesifem.bem.backends): the FMM point sum against the direct one,
the corrected and fmm backends against the dense quadrature, and the near-field
preconditioner's iteration counts."""

import numpy as np
import pytest

from vesifem.bem import BemOptions, BemSurface
from vesifem.bem.backends import fmm_available, fmm_point_sum, make_single_layer
from vesifem.bem.green import BLAKE, OSEEN
from vesifem.bem.point_sum import kernel_apply
from vesifem.dynamics.scene import Scene, SceneError
from vesifem.geometry import icosphere

needs_fmm = pytest.mark.skipif(not fmm_available(), reason="fmm3dpy is not installed")


@needs_fmm
@pytest.mark.parametrize("wall", [False, True])
def test_fmm_point_sum_equals_the_direct_sum(wall, rng):
    """One Stokes FMM (free space), or one Stokes and one Laplace FMM with the half-space
    representation of Gimbutas, Greengard & Veerapaneni (wall), against the direct O(N²) sum
    of the Oseen/Blake tensors of vesifem.bem.green (an independent implementation: Blake
    as written by Pozrikidis 1992), to the requested FMM precision."""
    n = 400
    y = rng.normal(size=(n, 3))
    y[:, 1] = np.abs(y[:, 1]) + 0.05
    F = rng.normal(size=(n, 3))
    ref = np.empty((n, 3))
    kernel_apply(BLAKE if wall else OSEEN, y, y, np.ones(n), F, True, 1 / (8 * np.pi), ref)
    u = fmm_point_sum(y, F, wall, 1e-10)
    assert np.abs(u - ref).max() < 1e-8 * np.abs(ref).max()


def _case(level, kind):
    m = icosphere(level)
    P = m.points.copy()
    if kind == "spheroid":
        P *= [1.3, 0.6, 1.3]
    if kind == "wall":  # the oblate spheroid at h/a = 1.1 above the wall
        P *= [1.3, 0.6, 1.3]
        P[:, 1] += 1.1 * 0.6
    f = np.sin(2 * P[:, [1, 2, 0]]) + 0.3
    return m, P, f


def _error(level, kind, backend, ratio=4.0):
    m, P, f = _case(level, kind)
    surf = BemSurface.from_mesh(m)
    wall = kind == "wall"
    u_ref = make_single_layer(surf, P, wall, 1.0, BemOptions(backend="dense")).apply(f)
    S = make_single_layer(surf, P, wall, 1.0,
                          BemOptions(backend=backend, correction_ratio=ratio, fmm_eps=1e-9))
    h = float(np.linalg.norm(P[m.triangles[:, 0]] - P[m.triangles[:, 1]], axis=1).max())
    return float(np.abs(S.apply(f) - u_ref).max() / np.abs(u_ref).max()), h


@pytest.mark.parametrize("kind", ["sphere", "spheroid", "wall"])
def test_corrected_backend_agrees_with_the_dense_quadrature(kind):
    """The point sum is each far element's vertex rule: its error per element is
    O((h/d)²), which summed over the surface beyond the correction radius d = ρh is of order
    h/ρ (relative, the leading term of the estimate ∫_{ρh} h² d⁻³ dS). Asserted: the error is
    below h/ρ at 642 nodes and falls at first order, by at least 0.6x, from 642 to 2562
    nodes (expected: 0.5x)."""
    e3, h3 = _error(3, kind, "corrected")
    e4, h4 = _error(4, kind, "corrected")
    assert e3 < h3 / 4.0 and e4 < h4 / 4.0
    assert e4 < 0.6 * e3


@needs_fmm
@pytest.mark.parametrize("kind", ["sphere", "wall"])
def test_fmm_backend_equals_the_corrected_one(kind):
    """Same point sum, same correction: the two backends differ by the FMM's precision (the
    corrected matrix stored in float64 here; its float32 rounding has its own test)."""
    m, P, f = _case(3, kind)
    surf = BemSurface.from_mesh(m)
    wall = kind == "wall"
    a = make_single_layer(surf, P, wall, 1.0, BemOptions(backend="corrected",
                                                         single_precision=False)).apply(f)
    b = make_single_layer(surf, P, wall, 1.0,
                          BemOptions(backend="fmm", fmm_eps=1e-10)).apply(f)
    assert np.abs(a - b).max() < 1e-8 * np.abs(a).max()


@needs_fmm
def test_the_default_fmm_precision_is_far_below_the_point_sums_own_error():
    """The FMM at the default ``fmm_eps`` changes the corrected point sum by less than 1 % of
    the point sum's own error against the dense quadrature (the independent reference:
    the full element integrals), on the 2562-node spheroid at h/b = 1.1 above the wall."""
    m, P, f = _case(4, "wall")
    surf = BemSurface.from_mesh(m)
    dense = make_single_layer(surf, P, True, 1.0, BemOptions(backend="dense")).apply(f)
    corr = make_single_layer(surf, P, True, 1.0, BemOptions(backend="corrected",
                                                            single_precision=False)).apply(f)
    fmm = make_single_layer(surf, P, True, 1.0, BemOptions(backend="fmm")).apply(f)
    assert np.abs(fmm - corr).max() < 0.01 * np.abs(corr - dense).max()


def test_matrix_free_corrected_equals_its_stored_matrix():
    m, P, f = _case(2, "wall")
    surf = BemSurface.from_mesh(m)
    stored = make_single_layer(surf, P, True, 1.0, BemOptions(backend="corrected",
                                                              single_precision=False))
    free = make_single_layer(surf, P, True, 1.0,
                             BemOptions(backend="corrected", kernel_bytes_max=0))
    assert free.dense() is None and stored.dense() is not None
    a, b = stored.apply(f), free.apply(f)
    assert np.abs(a - b).max() < 1e-12 * np.abs(a).max()


def _single_and_double(backend: str):
    """The density, the backend stored in single and in double precision (162-node oblate
    near the wall) and their two matrices (float32, float64: asserted)."""
    m, P, f = _case(2, "wall")
    surf = BemSurface.from_mesh(m)
    single = make_single_layer(surf, P, True, 1.0, BemOptions(backend=backend))
    double = make_single_layer(surf, P, True, 1.0,
                               BemOptions(backend=backend, single_precision=False))
    A32, A64 = single.dense(), double.dense()
    assert A32.dtype == np.float32 and A64.dtype == np.float64
    return f, single, double, A32, A64


def test_single_precision_dense_backend_applies_its_entries_exactly(rng):
    """The dense backend stores the matrix in float32 (BemOptions.single_precision) and
    applies it in double precision: each entry is the double-precision one rounded
    (|G32 - G64| <= 2^-24 |G64| entry by entry, the float32 rounding bound), the apply is
    the product with exactly those entries (to double rounding, so GMRES sees a linear
    map), and the matrix takes half the memory."""
    f, single, double, G32, G64 = _single_and_double("dense")
    assert (np.abs(G32.astype(np.float64) - G64) <= 2.0**-24 * np.abs(G64)).all()
    assert single.memory_bytes * 2 == double.memory_bytes
    g = rng.normal(size=f.shape)
    exact = (G32.astype(np.float64) @ (f - 3 * g).ravel()).reshape(-1, 3)
    scale = np.abs(G32).max() * np.abs(f - 3 * g).sum()
    assert np.abs(single.apply(f - 3 * g) - exact).max() < 1e-15 * scale
    assert np.abs(single.apply(f) - 3 * single.apply(g) - exact).max() < 1e-15 * scale


def test_single_precision_corrected_backend_stores_each_kernel_pair_once(rng):
    """The corrected backend stores the point sum's kernel matrix S, scale G(x_i, x_j)
    without the weights, by its upper slabs (vesifem.bem.symmetric) and the correction as a
    sparse matrix in double precision. Asserted: the full S it represents equals the
    kernel matrix of every pair evaluated separately (point_sum.kernel_matrix; the lower
    triangle stands for G(x_j, x_i)ᵀ: Blake's reciprocity) to double rounding; in float32
    each entry is the float64 one rounded (|S32 - S64| <= 2^-24 |S64|); the apply is the
    operator S32 diag(w) + C with exactly those entries (to double rounding, so GMRES sees a
    linear map), which ``dense()`` returns; the float32 storage takes half the bytes of the
    float64 one, about half of the (3N)² matrix's at 10242 nodes, and ``kernel_fits``
    counts it (the default 4 GiB holds 15383 nodes in float32)."""
    from vesifem.bem.backends import kernel_fits
    from vesifem.bem.point_sum import kernel_matrix
    from vesifem.bem.symmetric import symmetric_entries

    m, P, f = _case(2, "wall")
    surf = BemSurface.from_mesh(m)
    single = make_single_layer(surf, P, True, 1.0, BemOptions(backend="corrected"))
    double = make_single_layer(surf, P, True, 1.0,
                               BemOptions(backend="corrected", single_precision=False))
    S32, S64 = single.S.toarray(), double.S.toarray()
    assert S32.dtype == np.float32 and S64.dtype == np.float64
    L, n = single.layer, P.shape[0]
    full = np.empty(S64.shape)
    kernel_matrix(L.green, L.targets, single.sources, np.ones(n), True, L.scale, full)
    assert np.abs(S64 - full).max() <= 1e-15 * np.abs(full).max()
    err = np.abs(S32.astype(np.float64) - S64)
    assert (err <= 2.0**-24 * np.abs(S64)).all() and err.max() > 0  # (really rounded)
    C = single.correction.tosparse().toarray()
    A = S32.astype(np.float64) * single.w3[None, :] + C
    assert np.array_equal(single.dense(), A)
    g = rng.normal(size=f.shape)
    exact = (A @ (f - 3 * g).ravel()).reshape(-1, 3)
    scale = np.abs(A).max() * np.abs(f - 3 * g).sum()
    assert np.abs(single.apply(f - 3 * g) - exact).max() < 1e-15 * scale
    assert np.abs(single.apply(f) - 3 * single.apply(g) - exact).max() < 1e-15 * scale
    assert single.S.nbytes * 2 == double.S.nbytes == 8 * symmetric_entries(n)
    assert symmetric_entries(10242) < 0.51 * (3 * 10242) ** 2
    assert kernel_fits(15383, BemOptions()) and not kernel_fits(15384, BemOptions())


def test_bad_bem_settings_are_refused():
    with pytest.raises(SceneError, match="backend"):
        Scene.from_dict({"bem": {"backend": "multipole"}})
    with pytest.raises(SceneError, match="fmm_eps"):
        Scene.from_dict({"bem": {"fmm_eps": 0.5}})
    with pytest.raises(SceneError, match="correction_ratio"):
        Scene.from_dict({"bem": {"correction_ratio": 1.0}})


def _iterations(level, explicit=False):
    from vesifem.dynamics.model import VesicleModel
    from vesifem.dynamics.prepare import spheroid_mesh
    from vesifem.operators import make_operator

    mesh = spheroid_mesh(0.635, "oblate", level, 1)
    P = np.asarray(mesh.points).copy()
    P[:, 1] += 1.1 - P[:, 1].mean()
    op = make_operator("fem-p1-lumped", mesh)
    model = VesicleModel(op, wall=True, shear_rate=2.0, volume_constraint=True,
                         bem_options=BemOptions(backend="corrected"), dense_lu_max=0,
                         tension_near_field_min=0, gmres_rtol=1e-8)
    if explicit:
        return model.solve(P).gmres_iterations
    return model.solve_semi_implicit(P, 0.05).gmres_iterations


#: the bound asserted on the preconditioned GMRES iterations, 162 to 10242 nodes
MAX_ITERATIONS = 60


@pytest.mark.parametrize("level", [2, 3])
def test_near_field_preconditioner_bounds_the_iterations(level):
    """Semi-implicit saddle system (dt = 0.05) and explicit tension solve, preconditioned by
    the sparse near-field LU: GMRES to 1e-8 in at most MAX_ITERATIONS (the levels 4 and 5
    are in the slow test)."""
    assert _iterations(level) <= MAX_ITERATIONS
    assert _iterations(level, explicit=True) <= MAX_ITERATIONS


def test_near_field_preconditioner_with_loops_own_hessian():
    """Loop (162 control points): the sparse near-field system with Loop's bending Hessian
    (no auxiliary w) preconditions the same saddle system as the dense LU: GMRES (to 1e-8)
    converges within MAX_ITERATIONS and both give the same velocity to 100 times the GMRES
    tolerance (the preconditioned residual it stops on is about the relative error)."""
    from vesifem.dynamics.model import VesicleModel
    from vesifem.dynamics.prepare import spheroid_mesh
    from vesifem.operators import make_operator

    mesh = spheroid_mesh(0.635, "oblate", 2, 1)
    op = make_operator("loop", mesh)
    X = op.fit_control_points(np.asarray(mesh.points))
    X[:, 1] += 1.1 - X[:, 1].mean()
    rtol = 1e-8
    fields = [VesicleModel(op, wall=True, shear_rate=2.0, volume_constraint=True,
                           dense_lu_max=m, gmres_rtol=rtol).solve_semi_implicit(X, 0.05)
              for m in (0, 10**6)]
    assert fields[0].gmres_iterations <= MAX_ITERATIONS
    v0, v1 = fields[0].velocity, fields[1].velocity
    assert np.abs(v0 - v1).max() < 100 * rtol * np.abs(v1).max()


@pytest.mark.slow
@pytest.mark.parametrize("level", [4, 5])
def test_near_field_preconditioner_bounds_the_iterations_fine(level):
    assert _iterations(level) <= MAX_ITERATIONS
    assert _iterations(level, explicit=True) <= MAX_ITERATIONS


@pytest.mark.parametrize("backend", ["dense", "corrected", "fmm"])
@pytest.mark.parametrize("single", [True, False])
def test_stored_matrix_bytes_are_the_operators_storage(backend, single):
    """What the memory check counts for the stored single layer
    (:func:`~vesifem.bem.backends.stored_matrix_bytes`) is the array the operator holds,
    byte for byte (the FMM holds none)."""
    from vesifem.bem.backends import stored_matrix_bytes

    if backend == "fmm" and not fmm_available():
        pytest.skip("fmm3dpy is not installed")
    m, P, _ = _case(2, "wall")
    opts = BemOptions(backend=backend, single_precision=single)
    G = make_single_layer(BemSurface.from_mesh(m), P, True, 1.0, opts)
    stored = G.storage()
    assert stored_matrix_bytes(P.shape[0], opts) == (0 if stored is None else stored.nbytes)
    assert (stored is None) == (backend == "fmm")
