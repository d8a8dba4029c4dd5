"""Edge flips (vesifem.geometry.flips) and the runs that use them ([model] flip_angle)."""

import json

import numpy as np
import pytest

from vesifem.dynamics.monitor import mesh_quality
from vesifem.geometry import icosphere, measures
from vesifem.geometry.flips import delaunay_flips, flip_mesh
from vesifem.geometry.mesh import SurfaceMesh


def _opposite_angle_sums(P, tri):
    """Largest sum of the two angles opposite an edge, over the edges (radians)."""
    opp = {}
    for t in tri:
        for k in range(3):
            a, b, c = t[k], t[(k + 1) % 3], t[(k + 2) % 3]
            u, w = P[a] - P[c], P[b] - P[c]
            ang = np.arccos(np.clip(u @ w / np.linalg.norm(u) / np.linalg.norm(w), -1, 1))
            opp.setdefault((min(a, b), max(a, b)), []).append(ang)
    return max(sum(v) for v in opp.values())


def _twisted_sphere(level=3, turns=0.6):
    """A unit sphere whose nodes are rotated about z by an angle growing with z (an
    area-preserving map): the triangles are sheared along the parallels as in tank-treading,
    the nodes stay on the sphere."""
    m = icosphere(level)
    P = np.array(m.points)
    phi = np.pi * turns * P[:, 2]
    c, s = np.cos(phi), np.sin(phi)
    Q = np.stack([c * P[:, 0] - s * P[:, 1], s * P[:, 0] + c * P[:, 1], P[:, 2]], axis=1)
    return Q, np.array(m.triangles)


def test_flips_restore_a_sheared_mesh_without_moving_nodes():
    P, tri = _twisted_sphere()
    a0, r0 = mesh_quality(P, tri)
    new, n = delaunay_flips(P, tri)
    assert n > 0
    mesh = SurfaceMesh(P, new)  # a valid closed, consistently oriented manifold
    assert mesh.topology.euler_characteristic() == 2
    a1, r1 = mesh_quality(P, new)
    # the untwisted icosphere's smallest angle is 54°, the twist made it 11° and stretched the
    # edges; flips alone cannot move a node (near the valence-5 vertices the twisted nodes
    # themselves make poor triangles: the run's tangential smoothing moves them), but they
    # never make the smallest angle or the edge ratio worse
    assert a0 < 15 and a1 >= a0 and r1 < r0, (a0, a1, r0, r1)
    # Delaunay: no edge's opposite angles sum to more than π (1 + the flip tolerance);
    # on the sphere the criterion is the flat triangles' one, so up to the curvature's O(h²)
    assert _opposite_angle_sums(P, new) <= np.pi * (1 + 1e-3) + 1e-12
    # the nodes are on the sphere: the volume changes only by the chords' O(h²)
    v_exact = 4 * np.pi / 3
    assert abs(mesh.signed_volume() - v_exact) < abs(SurfaceMesh(P, tri).signed_volume()
                                                     - v_exact) + 0.01 * v_exact


def test_a_delaunay_mesh_is_left_alone():
    m = icosphere(3)
    new, n = delaunay_flips(np.array(m.points), np.array(m.triangles))
    assert n == 0 and np.array_equal(new, m.triangles)


def test_a_quad_flips_to_its_short_diagonal_only():
    # two triangles of a flat rhombus sharing its long diagonal (a, b)
    P = np.array([[-2.0, 0, 0], [2.0, 0, 0], [0, 0.5, 0], [0, -0.5, 0]])
    # a tetrahedron-like closed surface is not needed for the local rule: check one pair
    tri = np.array([[0, 1, 2], [1, 0, 3]])
    new, n = delaunay_flips(P, tri, min_valence=0)
    assert n == 1
    assert {tuple(sorted(t)) for t in new} == {(0, 2, 3), (1, 2, 3)}
    # orientation kept: both new normals point like the old ones (+z)
    for t in new:
        nrm = np.cross(P[t[1]] - P[t[0]], P[t[2]] - P[t[0]])
        assert nrm[2] > 0
    again, n2 = delaunay_flips(P, new, min_valence=0)
    assert n2 == 0 and np.array_equal(again, new)


def test_frozen_edges_are_not_flipped():
    """The rhombus of the test above with its long diagonal frozen keeps it; new_edges names
    the diagonal that the flip made (the two edge lists, before and after)."""
    from vesifem.geometry.flips import new_edges

    P = np.array([[-2.0, 0, 0], [2.0, 0, 0], [0, 0.5, 0], [0, -0.5, 0]])
    tri = np.array([[0, 1, 2], [1, 0, 3]])
    kept, n = delaunay_flips(P, tri, min_valence=0, frozen=np.array([[1, 0]]))
    assert n == 0 and np.array_equal(kept, tri)
    flipped, n = delaunay_flips(P, tri, min_valence=0, frozen=np.zeros((0, 2), dtype=int))
    assert n == 1 and {tuple(sorted(t)) for t in flipped} == {(0, 2, 3), (1, 2, 3)}
    assert np.array_equal(new_edges([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3]],
                                    [[0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]), [[2, 3]])


def test_flips_refuse_a_ridge_and_curved_meshes():
    # the same rhombus folded along the long diagonal by 90°: not flipped (a ridge)
    P = np.array([[-2.0, 0, 0], [2.0, 0, 0], [0, 0.5, 0], [0, 0, 0.5]])
    _, n = delaunay_flips(P, np.array([[0, 1, 2], [1, 0, 3]]), min_valence=0)
    assert n == 0
    with pytest.raises(ValueError, match=r"\(T, 3\)"):
        delaunay_flips(P, np.zeros((2, 6), dtype=int))


def test_flip_mesh_of_a_flat_mesh_is_delaunay_flips():
    P, tri = _twisted_sphere()
    Q, new, n = flip_mesh(P, tri)
    ref, n_ref = delaunay_flips(P, tri)
    assert n == n_ref > 0 and np.array_equal(new, ref) and np.array_equal(Q, P)


def test_curved_flips_put_the_new_edge_nodes_on_the_curved_surface():
    """6-node prolate (0.8, 0.8, 1.9) with its vertices distorted tangentially by 0.15 h (on
    the ellipsoid, edge nodes on it at their edges' midpoints): the flips give a valid
    6-node mesh whose corner triangles are no worse in angle and better in edge ratio (as on
    flat meshes, flips cannot move a vertex), keep every node (vertices and kept edge nodes
    unmoved), and the new edges' nodes lie on the old curved surface, so every node is off
    the ellipsoid by at most that surface's own interpolation error (sampled) and the
    error converges as P2 interpolation, O(h³) (fitted order over 642 and 2562 nodes >= 2.5;
    measured 3.9 with the flat meshes' 40° dihedral limit, 3.4 with the curved meshes' 80°).
    A node at its new edge's chord midpoint would be off by the sagitta L²κ/8, O(h²)."""
    from test_regularize import _distorted_curved_mesh, _ellipsoid_distance, _interpolation_error

    axes = np.array([0.8, 0.8, 1.9])
    rng = np.random.default_rng(3)
    hs, errors = [], []
    for level in (2, 3):
        m, Q = _distorted_curved_mesh(axes, level, rng, amplitude=0.15)
        R, tri, n = flip_mesh(Q, m.triangles)
        assert n > 0 and tri.shape == m.triangles.shape
        SurfaceMesh(R, tri)  # a valid closed oriented 6-node mesh
        (a0, r0), (a1, r1) = (mesh_quality(Q, np.asarray(m.corners)),
                              mesh_quality(R, tri[:, :3]))
        assert a1 >= a0 and r1 < r0, (a0, a1, r0, r1)
        moved = np.flatnonzero(np.any(R != Q, axis=1))
        assert set(moved) <= set(np.asarray(tri)[:, 3:].ravel()) and len(moved) <= n
        errors.append(_ellipsoid_distance(R, axes))
        assert errors[-1] <= _interpolation_error(Q, m.triangles, axes, rng, samples=50)
        hs.append(np.sqrt(measures(Q, m.triangles).area / len(m.vertex_indices())))
    order = np.log(errors[0] / errors[1]) / np.log(hs[0] / hs[1])
    assert order >= 2.5, (order, errors)


def test_curved_flips_repair_a_cap_across_the_coarser_corner_mesh():
    """The 642-node fem-p2 mesh of the tank-treading prolate (Ca = 0.7, free space, γ̇t = 4;
    tests/data/p2_cap_mesh.npz, a frame of that run) has a cap triangle of smallest angle
    14.2° (below the issue's 15°) whose long edge is not Delaunay (opposite angles 250.6°)
    but whose two triangles meet at a dihedral angle of 45.5°: the corner triangles span two
    node spacings. The flat meshes' 40° limit leaves it; the curved meshes' limit
    (CURVED_MAX_DIHEDRAL_DEG) flips it, the smallest angle rising above 15° (measured:
    29.9°), with a valid 6-node mesh whose moved nodes are the new edges' only."""
    from pathlib import Path

    data = np.load(Path(__file__).parent / "data" / "p2_cap_mesh.npz")
    P, tri = data["points"], data["triangles"].astype(np.int64)
    before = mesh_quality(P, tri[:, :3])[0]
    assert before < 15.0
    assert delaunay_flips(P, tri[:, :3])[1] == 0  # the 40° limit of flat meshes
    R, new, n = flip_mesh(P, tri)
    assert n > 0
    SurfaceMesh(R, new)
    assert mesh_quality(R, new[:, :3])[0] >= 15.0
    moved = np.flatnonzero(np.any(R != P, axis=1))
    assert set(moved) <= set(new[:, 3:].ravel()) and len(moved) <= n


# -- runs ------------------------------------------------------------------------------------


def _tank_treading(flip_angle, end, relax_time=0.2, time=None, operator="fem-p1-lumped",
                   **stop):
    from vesifem.dynamics.scene import Scene

    return Scene.from_dict({
        "shape": {"kind": "prolate", "reduced_volume": 0.635, "level": 2,
                  "relax_time": relax_time, "relax_dt": 0.02},
        "model": {"operator": operator, "wall": False, "ca": 2.0, "regularize": 2.0,
                  "flip_angle": flip_angle, "area_relaxation": 10.0,
                  "volume_constraint": True, "area_correction": True,
                  "volume_correction": True},
        "time": {"integrator": "semi-implicit", "dt": 0.1, "end": end, **(time or {})},
        "output": {"every": 0.5, "checkpoint_every": 1.0, "vtu": False, "plots": False},
        "stop": stop}, name="tank")


@pytest.mark.parametrize("operator", ["fem-p1-lumped", "fem-p2"])
def test_flips_keep_a_tank_treading_mesh_and_resume_bitwise(tmp_path, operator):
    """162 nodes, v = 0.635, Ca = 2, free space, tank-treading to γ̇t = 6: without flips
    the smallest angle is below 15° (the relaxed 162-node prolate has 11.6°, and 10-12° on
    the way, measured; fem-p2, whose 162 nodes are 42 vertices, 14.3°); with flip_angle = 20
    it stays at or above 15° (the issue's bound) at every row and the edge ratio below that
    of the run without flips (at 162 nodes the prolate's tips and waist differ in edge length:
    the issue's ratio bound 5 is checked at 642 nodes by the slow test), area and volume are
    kept, and a run resumed from a checkpoint taken after flips ends bitwise identically
    (fem-p2: the flipped edges' nodes moved onto the curved surface are in the checkpoint's
    points)."""
    from functools import partial

    from vesifem.dynamics.outputs import load_checkpoint, load_triangles
    from vesifem.dynamics.run import run

    _tank = partial(_tank_treading, operator=operator)
    res = run(_tank(20.0, 6.0), out=tmp_path / "a", progress=False)
    d = res.diagnostics
    assert res.summary["edge_flips"] > 0
    assert d["min_angle_deg"].min() >= 15.0
    assert np.abs(d["area_drift"]).max() < 1e-6 and np.abs(d["volume_drift"]).max() < 1e-6
    ref = run(_tank(0.0, 6.0), out=None, progress=False).diagnostics
    assert ref["min_angle_deg"].min() < 15.0  # the defect the flips cure
    assert d["edge_ratio"].max() < ref["edge_ratio"].max()
    # resume: the run stopped at γ̇t = 3 (after flips), then continued
    part = run(_tank(20.0, 3.0), out=tmp_path / "b", progress=False)
    assert part.summary["edge_flips"] > 0
    assert load_triangles(tmp_path / "b" / "checkpoint.npz") is not None
    again = run(_tank(20.0, 6.0), out=tmp_path / "b", resume=True, progress=False)
    A = load_checkpoint(tmp_path / "a" / "checkpoint.npz")[0]
    B = load_checkpoint(tmp_path / "b" / "checkpoint.npz")[0]
    assert np.array_equal(A.points, B.points)
    assert np.array_equal(load_triangles(tmp_path / "a" / "checkpoint.npz"),
                          load_triangles(tmp_path / "b" / "checkpoint.npz"))
    assert np.array_equal(again.diagnostics["beta"], d["beta"])


def test_a_mesh_below_the_angle_floor_is_a_fault(tmp_path):
    from vesifem.dynamics.run import SimulationError, run

    # unrelaxed (the spheroid's mesh starts above 15°), no flips: the shear brings it below
    with pytest.raises(SimulationError, match="min_angle") as exc:
        run(_tank_treading(0.0, 8.0, relax_time=0.0, min_angle=15.0), out=tmp_path,
            progress=False)
    assert exc.value.reason == "mesh" and exc.value.t > 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["status"] == "failed" and s["error"]["reason"] == "mesh"
    assert (tmp_path / "checkpoint.npz").exists()


def test_flips_are_refused_where_the_operator_cannot_be_rebuilt():
    from vesifem.dynamics.scene import Scene, SceneError

    with pytest.raises(SceneError, match="flip_angle"):
        Scene.from_dict({"model": {"operator": "loop", "flip_angle": 20.0}})


def test_a_multistep_history_is_restarted_across_flips():
    """Edge flips change the discrete operators at the same points: across that change the
    SBDF2 history's estimate falls only like dt (the predictor belongs to the old right-hand
    side), the restarted one (Richardson start-up, first-order local error) like dt². 162
    nodes of the v = 0.75 oblate sheared by x += 0.6 y (non-Delaunay), three SBDF2 steps on
    the old connectivity, then one step on the flipped one at dt = 6.25e-5 ... 3.9e-6."""
    from conftest import fit_order

    from vesifem.analysis.bending import ellipsoid_meshes
    from vesifem.dynamics.integrators import StepOptions, integrator, restart_history
    from vesifem.dynamics.model import VesicleModel
    from vesifem.dynamics.state import VesicleState
    from vesifem.geometry import spheroid_for_reduced_volume
    from vesifem.operators import make_operator

    a, _, c = spheroid_for_reduced_volume(0.75, "oblate")
    m = ellipsoid_meshes([a, c, a], 2)
    P = np.asarray(m.points) + 0.6 * np.asarray(m.points)[:, [1]] * [1.0, 0.0, 0.0]
    flipped, n = delaunay_flips(P, np.asarray(m.triangles))
    assert n > 0
    old = VesicleModel(make_operator("fem-p1-lumped", SurfaceMesh(P, np.asarray(m.triangles))))
    new = VesicleModel(make_operator("fem-p1-lumped", SurfaceMesh(P, flipped)))
    sbdf2, options = integrator("semi-implicit-2"), StepOptions()
    state = VesicleState(P, np.zeros(len(P)))
    for _ in range(3):
        state, _ = sbdf2.step_with_error(old, state, 1e-3, options)
    assert len(state.past) == 2 and restart_history(state).past == ()
    dts = [6.25e-5 / 4**k for k in range(3)]
    kept = [sbdf2.step_with_error(new, state, dt, options)[1].error_estimate for dt in dts]
    restarted = [sbdf2.step_with_error(new, restart_history(state), dt, options)[1]
                 .error_estimate for dt in dts]
    assert fit_order(dts, kept) == pytest.approx(1.0, abs=0.2), kept
    assert fit_order(dts, restarted) == pytest.approx(2.0, abs=0.2), restarted
    assert all(r < k for r, k in zip(restarted, kept))


def test_a_flipping_run_restarts_its_history_at_every_flip(tmp_path, monkeypatch):
    """The run restarts the semi-implicit-2 history after every accepted step that flipped
    edges (162-node tank-treading, adaptive, flips below 20° from the first step)."""
    import importlib

    # the package exports the function run under the module's name
    run_module = importlib.import_module("vesifem.dynamics.run")
    seen = []
    real = run_module.restart_history

    def spy(state):
        seen.append(len(state.past))
        return real(state)

    monkeypatch.setattr(run_module, "restart_history", spy)
    scene = _tank_treading(20.0, 1.5, time={"integrator": "semi-implicit-2", "adaptive": True,
                                            "tol": 1e-3, "dt": 0.05, "dt_max": 0.25})
    res = run_module.run(scene, out=tmp_path, progress=False)
    assert res.summary["edge_flips"] > 0 and len(seen) > 0
    assert max(seen) == 2  # a full history was dropped at least once


def test_a_flipping_run_leaves_the_edges_its_recent_flips_made(tmp_path, monkeypatch):
    """Each flip attempt of a run gets as frozen edges made by its earlier flips (flips on a
    curved mesh can cycle) and leaves them; the frozen set is checkpointed, so a run resumed
    after flips makes the same ones. 162-node tank-treading to γ̇t = 1.5 in steps of 0.02
    (below FROZEN_SPAN), flips below 20°."""
    import importlib

    from vesifem.dynamics.outputs import load_checkpoint
    from vesifem.geometry.flips import new_edges

    run_module = importlib.import_module("vesifem.dynamics.run")
    calls = []
    real = run_module.flip_mesh

    def spy(P, triangles, frozen):
        Q, tri, n = real(P, triangles, frozen=frozen)
        calls.append((np.array(triangles), tri, n, np.array(frozen)))
        return Q, tri, n

    monkeypatch.setattr(run_module, "flip_mesh", spy)
    fine = {"dt": 0.02}
    res = run_module.run(_tank_treading(20.0, 1.5, time=fine), out=tmp_path / "a",
                         progress=False)
    assert res.summary["edge_flips"] > 0
    made: set = set()
    frozen_calls = 0
    for before, after, n, frozen in calls:
        old, new = (SurfaceMesh(res.state.points, t).topology.edges for t in (before, after))
        f = {tuple(e) for e in frozen.tolist()}
        assert f <= made and f <= {tuple(e) for e in new.tolist()}
        frozen_calls += bool(f)
        made |= {tuple(e) for e in new_edges(old, new).tolist()}
    assert frozen_calls > 0
    full = len(calls)
    calls.clear()
    run_module.run(_tank_treading(20.0, 1.0, time=fine), out=tmp_path / "b", progress=False)
    run_module.run(_tank_treading(20.0, 1.5, time=fine), out=tmp_path / "b", resume=True,
                   progress=False)
    assert len(calls) == full
    assert np.array_equal(load_checkpoint(tmp_path / "a" / "checkpoint.npz")[0].points,
                          load_checkpoint(tmp_path / "b" / "checkpoint.npz")[0].points)


def test_a_flipping_run_flips_at_most_every_flip_interval(tmp_path, monkeypatch):
    """Edge flips restart the history, and the new operators' transient costs the adaptive
    steps small steps (vesifem.dynamics.run.FLIP_INTERVAL): a run flips again only
    FLIP_INTERVAL (reported units) after its last flips. 162-node tank-treading in steps
    of 0.01 below FLIP_INTERVAL, flips below 20° from the first step: the history restarts at
    least that far apart, and with the interval set to 0 after consecutive steps."""
    import importlib

    run_module = importlib.import_module("vesifem.dynamics.run")
    times: list[float] = []
    real = run_module.restart_history

    def spy(state):
        times.append(state.t)
        return real(state)

    monkeypatch.setattr(run_module, "restart_history", spy)
    scene = _tank_treading(20.0, 0.6, time={"dt": 0.01})
    assert 0.01 < run_module.FLIP_INTERVAL
    run_module.run(scene, out=tmp_path / "a", progress=False)
    gaps = np.diff(np.array(times) * scene.time_scale)
    assert len(times) >= 3 and gaps.min() >= run_module.FLIP_INTERVAL * (1 - 1e-9), gaps
    times.clear()
    monkeypatch.setattr(run_module, "FLIP_INTERVAL", 0.0)
    run_module.run(scene, out=tmp_path / "b", progress=False)
    assert np.diff(np.array(times) * scene.time_scale).min() < 0.011
