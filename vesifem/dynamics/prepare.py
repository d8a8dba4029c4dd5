"""Everything before the first step: checks of the inputs, the initial mesh and operator, the
Ca = 0 relaxation and the placement above the wall.

The cheap checks come first (:func:`check_memory` from the node count, :func:`check_placement`
on the unrelaxed shape), so that a scene that cannot run is refused with one line before any
heavy work.
"""

from __future__ import annotations

import logging
import os

import numpy as np

from vesifem.conventions import WALL_AXIS
from vesifem.dynamics.integrators import integrator
from vesifem.dynamics.model import VesicleModel
from vesifem.dynamics.monitor import Monitor, SimulationError, conserved_measure, face_normals
from vesifem.dynamics.scene import Scene, SceneError
from vesifem.dynamics.state import VesicleState
from vesifem.dynamics.stepper import Corrections, Stepper
from vesifem.geometry import area_volume, measures, spheroid_for_reduced_volume
from vesifem.geometry.mesh import MeshError, SurfaceMesh
from vesifem.operators import operator_traits

logger = logging.getLogger(__name__)


class ResourceError(SceneError):
    """The scene needs more memory than the machine has (the message gives both)."""


# -- memory ------------------------------------------------------------------------------------


def icosahedral_nodes(level: int) -> int:
    """Nodes of the level-``level`` icosahedral meshes of the scenes (also the P2 meshes of one
    level less plus their edge nodes): 10·4^level + 2."""
    return 10 * 4**level + 2


def memory_estimate(n_nodes: int, n_tension: int, lu_factorisations: int,
                    matrix_bytes: int, dense_lu: bool = True) -> int:
    """Peak bytes of a run's linear algebra.

    The single layer's stored matrix, ``matrix_bytes``
    (:func:`~vesifem.bem.backends.stored_matrix_bytes`: 36 N² for the default
    single-precision ``dense`` backend, about 18 N² for ``corrected``'s symmetric kernel
    storage, 0 for matrix-free and ``fmm``), plus the sparse near-field blocks (the
    correction of the point-sum backends, the preconditioner's local part: about 160 pairs of
    (3 × 3 × 3) blocks per node, counted at 35 kB per node). With the dense LU preconditioner
    (``dense_lu``, small meshes) the semi-implicit schemes also build, transiently, Gᵀ and
    two products of it with the sparse bending factors (3 × 72 N² bytes) and the
    single-precision saddle matrix of size (3N + n_t)², and keep ``lu_factorisations``
    single-precision LU factorisations of it (4 (3N + n_t)² bytes each: one for
    semi-implicit at a fixed step, two for semi-implicit-2 or adaptive steps); the sparse
    near-field LU instead is counted at 150 kB per node and factorisation (MUMPS: 4.0e6
    factor entries at 642 nodes, 2.3e7 at 2562, 8 bytes each: 50 and 71 kB per node, growing
    like log N, plus MUMPS's integer and work arrays). 0.5 GB is added for
    everything else (operators, DOLFINx, numba). At 10242 nodes (corrected, stored, two
    near-field factorisations) that is 5.5 GiB, where a run's process peaked at 3.80 GB (four
    steps after one warm-up step in the same model, 2026-12-25) and the step benchmark's
    process, which builds a second model after its warm-up case, at 5.06 GB; before
    2026-12-25 the estimate counted 72 N² bytes for any stored matrix (10.7 GiB there).
    """
    n, nt = int(n_nodes), int(n_tension)
    total = int(matrix_bytes) + 35_000 * n + 500 * 2**20
    if lu_factorisations > 0:
        if dense_lu:
            total += 216 * n * n + 4 * (1 + lu_factorisations) * (3 * n + nt) ** 2
        else:
            total += 150_000 * n * lu_factorisations
    return total


def lu_factorisations(scene: Scene) -> int:
    """Saddle-system factorisations a scene keeps (explicit schemes: 0, or 1 for the
    semi-implicit initial relaxation)."""
    integ = integrator(scene.time.integrator)
    relaxation = 1 if scene.shape.relax_time > 0 else 0  # RELAX_METHOD is semi-implicit
    if not integ.uses_saddle_lu:
        return relaxation
    return 2 if (scene.time.adaptive or integ.order > 1) else 1


def available_memory() -> int:
    """Bytes available to a new allocation (MemAvailable of /proc/meminfo, else physical)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(scene: Scene, n_nodes: int, n_tension: int | None = None) -> None:
    """Refuse a scene whose dense solves would not fit in the available memory."""
    nt = n_nodes if n_tension is None else n_tension
    from vesifem.bem.backends import resolve_backend, stored_matrix_bytes
    from vesifem.dynamics.model import DENSE_LU_MAX

    lus = lu_factorisations(scene)
    opts = scene.bem_options()
    backend = resolve_backend(n_nodes, opts)
    matrix = stored_matrix_bytes(n_nodes, opts)
    stored = matrix > 0
    dense_lu = stored and n_nodes <= DENSE_LU_MAX
    need = memory_estimate(n_nodes, nt, lus, matrix, dense_lu)
    have = available_memory()
    if need > have:
        raise ResourceError(
            f"{n_nodes} nodes with the {scene.time.integrator} integrator and the {backend} "
            f"single layer need about {need / 2**30:.1f} GiB"
            f"{' (a stored matrix)' if stored else ''}"
            f"{f' and {lus} dense saddle-system LU' if lus and dense_lu else ''}, "
            f"but only {have / 2**30:.1f} GiB is available: use a lower [shape] level"
            + (" or [bem] backend = 'auto'" if stored else ""))


# -- the initial surface -----------------------------------------------------------------------


def _stretch_preserving(mesh: SurfaceMesh, eps: float) -> np.ndarray:
    """Points stretched by 1 + eps along x, with y and z scaled to keep area and volume."""
    from scipy.optimize import fsolve

    P = np.asarray(mesh.points)
    c = P.mean(axis=0)
    A0, V0 = area_volume(P, mesh.triangles)

    def res(s):
        Q = c + (P - c) * np.array([1 + eps, s[0], s[1]])
        A, V = area_volume(Q, mesh.triangles)
        return [A / A0 - 1, V / V0 - 1]

    s, _, ok, msg = fsolve(res, [1 - eps / 2, 1 - eps / 2], full_output=True, xtol=1e-13)
    if ok != 1 or np.abs(res(s)).max() > 1e-10:
        raise SceneError(f"[shape] perturbation = {eps}: cannot elongate the shape by it "
                         f"keeping area and volume ({msg})")
    return c + (P - c) * np.array([1 + eps, s[0], s[1]])


def read_shape_file(scene: Scene, order: int) -> SurfaceMesh:
    """The mesh of a ``kind = "file"`` scene; :class:`MeshError` names what is wrong."""
    from vesifem.io import read_mesh

    path = scene.resolve(scene.shape.file)
    try:
        mesh, _ = read_mesh(path)
    except MeshError as exc:
        raise MeshError(f"[shape] file {exc}") from None
    if mesh.order != order:
        raise MeshError(f"[shape] file {path}: order-{mesh.order} mesh, but operator "
                        f"{scene.model.operator} needs order {order}")
    return mesh


#: The spring of the initial mesh's smoothing (``[shape] smoothing_passes``): the two-sided
#: length spring of :func:`~vesifem.dynamics.regularize.tangential_smoothing` at ε = 0.9,
#: ρ = 1, half a step per pass (the pair of tests/test_regularize.py's static check).
SMOOTHING_SPRING = (0.9, 1.0)  # (length_equalisation, length_repulsion)
#: Delaunay edge flips every this many passes (:func:`~vesifem.geometry.flips.delaunay_flips`)
FLIP_EVERY = 10
#: ... that leave every vertex at least this valence (smoothed_on_ellipsoid: 4 failed)
FLIP_MIN_VALENCE = 5


def smoothed_on_ellipsoid(mesh: SurfaceMesh, axes: np.ndarray, passes: int) -> SurfaceMesh:
    """A flat mesh of the ellipsoid with semi-axes ``axes`` (3,) after ``passes`` passes of
    the length spring (:data:`SMOOTHING_SPRING`) with Delaunay edge flips every
    :data:`FLIP_EVERY` passes, every node moved back onto the exact ellipsoid after each pass:
    the same nodes, more even edges.

    The icosahedral mesh mapped onto an elongated spheroid keeps the sphere's cells
    stretched along the long axis: on the v = 0.635 prolate at 642 nodes its smallest angle
    is 12.4° and its edge ratio 6.5, which the first shear time of a run with flips and
    smoothing then repairs in a transient (measured, fem-p1, Ca = 0.7 near the wall: edge
    ratio 6.0 at γ̇t = 0.05, 4.2 at 0.2). 200 passes make it 27.0° / 2.53 (oblate: 17.2° /
    4.09 → 44.0° / 1.62; at 2562 nodes prolate 12.4° / 7.2 → 25.6° / 2.76, oblate 16.8° /
    4.5 → 20.1° / 2.36), in ≈ 1 s at 642 nodes and 5 s at 2562. Without the flips the spring
    cannot even the prolate's tips on the icosahedral connectivity (its smallest angle fell to
    5° in 400 passes); with flips down to valence 4 it reached 33.6° / 2.12, but the
    fem-p1-lumped run from that mesh inverted triangles within γ̇t 0.07 (Ca = 0.7, near the
    wall and in free space), hence :data:`FLIP_MIN_VALENCE` 5.
    """
    from vesifem.dynamics.regularize import tangential_smoothing
    from vesifem.geometry.flips import delaunay_flips

    P = np.asarray(mesh.points, dtype=np.float64)
    for k in range(passes):
        if k % FLIP_EVERY == 0:
            tri, flips = delaunay_flips(P, mesh.triangles, min_valence=FLIP_MIN_VALENCE)
            if flips:
                mesh = SurfaceMesh(P, tri)
        eps, rho = SMOOTHING_SPRING
        P = _onto_ellipsoid(tangential_smoothing(mesh, P, 0.5, length_equalisation=eps,
                                                 length_repulsion=rho), axes)
    return mesh.with_points(P)


def _onto_ellipsoid(P: np.ndarray, axes: np.ndarray, steps: int = 4) -> np.ndarray:
    """Points (M, 3) near the ellipsoid moved onto it along its normal (Newton steps on
    F = Σ (x_i/a_i)² - 1 along ∇F)."""
    inv2 = 1.0 / np.asarray(axes, dtype=np.float64) ** 2
    for _ in range(steps):
        g = 2.0 * P * inv2
        F = (P * P * inv2).sum(axis=1) - 1.0
        P = P - (F / (g * g).sum(axis=1))[:, None] * g
    return P


def spheroid_mesh(v: float, kind: str, level: int, order: int, tol: float = 1e-10,
                  max_iterations: int = 20, smoothing_passes: int = 0) -> SurfaceMesh:
    """The scenes' spheroid mesh (icosahedral, ``10·4^level + 2`` nodes) whose *discrete*
    reduced volume is ``v``: the spheroid's axis ratio is corrected by a secant iteration
    (an inscribed mesh of the exact v = 0.635 spheroid has v = 0.634 at 642 nodes, and
    t_tr and Ca_c are sensitive to v). The oblate spheroid lies flat on the wall (short axis
    along y), the prolate one has its long axis along the flow (x). ``smoothing_passes`` > 0
    evens the flat mesh's edges on the exact spheroid first (:func:`smoothed_on_ellipsoid`;
    6-node meshes get their edge nodes after it).
    """
    from vesifem.analysis.bending import ellipsoid_meshes
    from vesifem.geometry.shapes import project_to_ellipsoid, to_order2

    def axes_for(vv: float) -> np.ndarray:
        a, _, c = spheroid_for_reduced_volume(vv, kind)
        return np.array([a, c, a]) if kind == "oblate" else np.array([c, a, a])

    coarse = level - (1 if order == 2 else 0)
    smooth: SurfaceMesh | None = None
    if smoothing_passes > 0:  # smoothed once; the secant then stretches it along the axes
        smooth = smoothed_on_ellipsoid(ellipsoid_meshes(axes_for(v), coarse, 1), axes_for(v),
                                       smoothing_passes)

    def mesh_for(vv: float) -> SurfaceMesh:
        axes = axes_for(vv)
        if smooth is None:
            return ellipsoid_meshes(axes, coarse, order)
        m = smooth.with_points(np.asarray(smooth.points) * (axes / axes_for(v)))
        return to_order2(m, lambda p: project_to_ellipsoid(p, axes)) if order == 2 else m

    def discrete_v(m: SurfaceMesh) -> float:
        return measures(m.points, m.triangles).reduced_volume

    if v >= 1.0:
        return mesh_for(v)
    x0, x1 = v, min(v + 1e-3, 1.0 - 1e-9)
    f0, m1 = discrete_v(mesh_for(x0)) - v, mesh_for(x1)
    f1 = discrete_v(m1) - v
    for _ in range(max_iterations):
        if abs(f1) < tol or f1 == f0:
            break
        x0, x1, f0 = x1, float(np.clip(x1 - f1 * (x1 - x0) / (f1 - f0), 1e-3, 1 - 1e-9)), f1
        m1 = mesh_for(x1)
        f1 = discrete_v(m1) - v
    return m1


def initial_mesh(scene: Scene) -> SurfaceMesh:
    """The initial surface (nodes on the surface), R0 = 1, centroid at the origin."""
    sh = scene.shape
    order = operator_traits(scene.model.operator).mesh_order
    if sh.kind == "file":
        mesh = read_shape_file(scene, order)
    else:
        mesh = spheroid_mesh(sh.reduced_volume, sh.kind, sh.level, order,
                             smoothing_passes=sh.smoothing_passes)
    s = measures(mesh.points, mesh.triangles)
    mesh = mesh.with_points((np.asarray(mesh.points) - s.centroid) / s.r0)
    if sh.perturbation:
        mesh = mesh.with_points(_stretch_preserving(mesh, sh.perturbation))
    return mesh


def place(points: np.ndarray, triangles: np.ndarray, scene: Scene) -> np.ndarray:
    """Surface points moved so that the centroid is at (0, h0, 0) (wall) or the origin."""
    s = measures(points, triangles)
    target = np.zeros(3)
    if scene.model.wall:
        target[WALL_AXIS] = scene.model.height
    return points - s.centroid + target


def check_placement(points: np.ndarray, scene: Scene) -> None:
    """Refuse an initial height that puts the vesicle through the wall or inside min_gap."""
    if not scene.model.wall:
        return
    low = float(points[:, WALL_AXIS].min())
    if low < scene.stop.min_gap:
        where = "below the wall y = 0" if low <= 0 else f"within min_gap = {scene.stop.min_gap:g}"
        raise SceneError(f"[model] height = {scene.model.height:g} puts the lowest node of the "
                         f"initial shape at y = {low:.3g}, {where}: raise the height")


# -- relaxation --------------------------------------------------------------------------------


#: Area relaxation rate of the initial relaxation when the scene sets none (1/simulation time).
RELAX_AREA_RELAXATION = 10.0
#: The relaxation's integrator, the same for every scene: runs of one set-up with different
#: integrators start from the same relaxed shape (comparable), and the initial layer of a
#: spheroid far from equilibrium is stepped at ``relax_dt`` without an explicit step limit or
#: the start-up of a multistep scheme (semi-implicit-2 at relax_dt 0.02 on 642 nodes: fine;
#: euler: inverted triangles at its second step).
RELAX_METHOD = "semi-implicit"


def relax(scene: Scene, op, X: np.ndarray, model_kwargs: dict) -> np.ndarray:
    """The Ca = 0 free-space relaxation of ``[shape] relax_time`` (simulation time), with
    :data:`RELAX_METHOD` whatever the scene's integrator, the scene's regularisation and the
    fault checks (not recorded).

    Whatever the scene's drift settings, the relaxation keeps the reduced volume: the total
    area and the volume are restored after every step
    (:func:`~vesifem.dynamics.regularize.restore_area_volume`) and the
    tension solve relaxes the area at the scene's rate or :data:`RELAX_AREA_RELAXATION`.

    Raises:
        SimulationError: on a fault; the message says it happened in the relaxation.
    """
    sh, m = scene.shape, scene.model
    if sh.relax_time <= 0:
        return X
    kwargs: dict = {**model_kwargs,
                    "area_relaxation": max(m.area_relaxation, RELAX_AREA_RELAXATION)}
    model = VesicleModel(op, wall=False, shear_rate=0.0, **kwargs)
    P = op.surface_points(X)
    area0, volume0 = op.conserved_measures(X)[:2]
    monitor = Monitor(scene.stop, False, op.mesh.triangles, area0, volume0,
                      face_normals(P, np.asarray(op.mesh.corners)), conserved_measure(op),
                      op.control_net)
    ts = m.kappa / m.viscosity
    corrections = Corrections(m.regularize * ts, area0, volume0, m.length_equalisation,
                              m.length_repulsion)
    stepper = Stepper(model, RELAX_METHOD, corrections, monitor, ts)
    nsteps = max(1, round(sh.relax_time / sh.relax_dt))
    if abs(nsteps * sh.relax_dt - sh.relax_time) > 1e-9 * sh.relax_time:
        logger.warning("relax_time = %g is not a multiple of relax_dt = %g: %d steps of %g",
                       sh.relax_time, sh.relax_dt, nsteps, sh.relax_time / nsteps)
    st = VesicleState(X, np.zeros(op.tension_nodes.size))
    try:
        for _ in range(nsteps):
            st, _ = stepper.advance(st, sh.relax_time / nsteps)
    except SimulationError as exc:
        raise SimulationError(exc.reason, f"in the initial relaxation: {exc.message}",
                              exc.t) from exc
    da, dv = stepper.last_drifts
    logger.info("relaxation: %d steps, area drift %+.1e, volume drift %+.1e", nsteps, da, dv)
    return np.array(st.points)
