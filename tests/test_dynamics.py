"""Dynamics: the tension constraint, integrators, scenes, faults, outputs and resume."""

import json

import numpy as np
import pytest
from conftest import fit_order

from vesifem.analysis.bending import ellipsoid_meshes
from vesifem.bem.green import BLAKE, OSEEN
from vesifem.dynamics.integrators import step
from vesifem.dynamics.model import GMRES_RTOL, SolverError, VesicleModel
from vesifem.dynamics.run import SimulationError, read_diagnostics, run, transition_time
from vesifem.dynamics.scene import Scene, SceneError
from vesifem.dynamics.state import VesicleState
from vesifem.geometry import spheroid_for_reduced_volume
from vesifem.operators import make_operator


def small_scene(**over) -> Scene:
    d = {"shape": {"kind": "oblate", "reduced_volume": 0.75, "level": 2},
         "model": {"operator": "fem-p1-lumped", "wall": False, "ca": 0.0},
         "time": {"integrator": "semi-implicit", "dt": 0.01, "end": 0.1},
         "output": {"every": 0.02, "checkpoint_every": 0.04, "plots": False}}
    for sec, vals in over.items():
        d.setdefault(sec, {}).update(vals)
    return Scene.from_dict(d, name="small")


@pytest.fixture(scope="module")
def oblate_model():
    a, _, c = spheroid_for_reduced_volume(0.75, "oblate")
    m = ellipsoid_meshes([a, c, a], 2)
    op = make_operator("fem-p1-lumped", m)
    return op, np.asarray(m.points)


# -- scene validation ----------------------------------------------------------------------


@pytest.mark.parametrize("section,key,value,match", [
    ("shape", "reduced_volume", 1.2, "reduced_volume"),
    ("shape", "reduced_volume", 0.0, "reduced_volume"),
    ("model", "ca", -1.0, "capillary"),
    ("model", "operator", "fem-p3", "operator"),
    ("time", "integrator", "leapfrog", "integrator"),
    ("time", "dt", 0.0, "dt"),
    ("model", "height", -0.5, "height"),
    ("stop", "after_transition", -1.0, "after_transition"),
    ("model", "tangential_motion", 1.5, "tangential_motion"),
])
def test_scene_rejects_bad_input(section, key, value, match):
    extra = {"wall": True} if key == "height" else {}
    with pytest.raises(SceneError, match=match):
        small_scene(**{section: {key: value, **extra}})


def test_scene_refuses_tangential_motion_without_a_nodal_tension_space():
    with pytest.raises(SceneError, match="not available for fem-p2"):
        small_scene(model={"operator": "fem-p2", "tangential_motion": 1.0})


def test_scene_unknown_keys_and_toml_round_trip(tmp_path):
    with pytest.raises(SceneError, match="unknown key"):
        Scene.from_dict({"model": {"capillary": 1.0}})
    s = small_scene(model={"ca": 2.0, "wall": True})
    p = tmp_path / "s.toml"
    p.write_text(s.to_toml())
    s2 = Scene.from_toml(p)
    assert s2.to_dict() == s.to_dict()
    assert s2.time_scale == 2.0 and s2.time_label == "γ̇t"
    with pytest.raises(SceneError, match="not found"):
        Scene.from_toml(tmp_path / "missing.toml")


# -- the model -----------------------------------------------------------------------------


def test_model_builds_only_what_it_needs(oblate_model):
    op, P = oblate_model
    free = VesicleModel(op, wall=False, shear_rate=0.0)
    assert free.bem.single_layer(P, wall=False).green == OSEEN
    assert np.all(free.background(P) == 0.0)
    walled = VesicleModel(op, wall=True, shear_rate=2.0)
    Q = P + [0.0, 2.0, 0.0]
    assert walled.bem.single_layer(Q, wall=True).green == BLAKE
    assert np.allclose(walled.background(Q)[:, 0], 2.0 * Q[:, 1])
    with pytest.raises(ValueError, match="shear rate"):
        VesicleModel(op, shear_rate=-1.0)


@pytest.mark.parametrize("rtol", [1e-8, GMRES_RTOL])
@pytest.mark.parametrize("semi", [False, True])
def test_velocity_is_surface_divergence_free(oblate_model, semi, rtol):
    """The constraint D v = 0 holds to the solve's tolerance: the true relative residual
    within 10 rtol (the slack KrylovResult.converged allows), the divergence within
    100 rtol of its scale, at the default tolerance and at 1e-8."""
    op, P = oblate_model
    model = VesicleModel(op, wall=True, shear_rate=1.0, gmres_rtol=rtol)
    Q = P + [0.0, 1.5, 0.0]
    vf = model.solve_semi_implicit(Q, 0.01) if semi else model.solve(Q)
    D = vf.state.divergence
    scale = np.abs(D).sum(axis=1).max() * np.abs(vf.velocity).max()
    assert np.abs(D @ vf.velocity.ravel()).max() < 100 * rtol * scale
    assert vf.gmres_residual < 10 * rtol


def test_relaxation_energy_decreases_and_invariants_hold(oblate_model):
    """Ca = 0: E decreases at every step (a gradient flow in the single-layer metric). Without
    any correction, over 20 semi-implicit steps (t = 0.2, 162 nodes) the area drifts by 0.13 %
    (a time-discretisation error: 0.07 % at half the step) and the volume by 0.6 % (a spatial
    error of the collocated single layer on this coarse mesh, independent of dt); asserted
    with margin at every step."""
    op, P = oblate_model
    model = VesicleModel(op)
    st = VesicleState(P, np.zeros(op.n_nodes))
    from vesifem.geometry import measures

    s0 = measures(P, op.mesh.triangles)
    energies = []
    for _ in range(20):
        st, info = step(model, st, 0.01, "semi-implicit")
        energies.append(info.field.state.energy)
        s = measures(st.points, op.mesh.triangles)
        assert abs(s.area / s0.area - 1) < 2e-3
        assert abs(s.volume / s0.volume - 1) < 1e-2
    assert np.all(np.diff(energies) < 0)


def test_integrator_orders_in_time(oblate_model):
    """Over a short interval, against a fine rk2 reference: euler and semi-implicit converge
    at order 1, rk2, the trapezoidal rule and semi-implicit-2 (SBDF2 after two Richardson
    start-up steps) at order 2 (fitted)."""
    op, P = oblate_model
    model = VesicleModel(op)
    T = 4e-4

    def final(method, n):
        st = VesicleState(P, np.zeros(op.n_nodes))
        for _ in range(n):
            st, _ = step(model, st, T / n, method)
        return np.asarray(st.points)

    ref = final("rk2", 32)
    for method, order in (("euler", 1.0), ("semi-implicit", 1.0), ("rk2", 2.0),
                          ("trapezoidal", 2.0)):
        ns = (2, 4, 8)
        err = [np.abs(final(method, n) - ref).max() for n in ns]
        assert fit_order([T / n for n in ns], err) == pytest.approx(order, abs=0.3), (method, err)
    # semi-implicit-2 over a 10x longer interval (its errors at T = 4e-4 are at the GMRES
    # tolerance); a multistep scheme started inside the initial layer of the mesh-scale modes
    # reaches its order only after some steps (measured 0.6, 1.2, 1.7 from 4 to 32 steps)
    T = 4e-3
    ref = final("rk2", 256)
    ns = (16, 32, 64)
    err = [np.abs(final("semi-implicit-2", n) - ref).max() for n in ns]
    assert fit_order([T / n for n in ns], err) == pytest.approx(2.0, abs=0.3), err


def test_trapezoidal_iteration_failure_is_reported(oblate_model):
    op, P = oblate_model
    model = VesicleModel(op)
    st = VesicleState(P, np.zeros(op.n_nodes))
    with pytest.raises(SolverError, match="trapezoidal fixed-point iteration did not converge"):
        step(model, st, 0.05, "trapezoidal", trap_maxiter=5)


# -- runs, outputs, faults, resume ---------------------------------------------------------


def test_run_writes_outputs(tmp_path):
    # (GMRES to 1e-8: the frames' fields are compared with fresh solves below, whose lagged
    # and fresh preconditioners differ by the solve's tolerance)
    s = small_scene(output={"plots": True}, model={"gmres_rtol": 1e-8})
    res = run(s, out=tmp_path, progress=False)
    d = read_diagnostics(tmp_path / "diagnostics.csv")
    assert len(d["t"]) == 5 and np.allclose(d["t"], [0.02, 0.04, 0.06, 0.08, 0.1])
    assert np.all(np.diff(d["energy"]) < 0)
    series = json.loads((tmp_path / "vesicle.vtu.series").read_text())
    assert [f["step"] for f in series["files"]] == [0, 2, 4, 6, 8, 10]
    from vesifem.geometry import area_volume
    from vesifem.io import read_mesh

    # every frame holds the fields of its own shape (not of the step before): its tension is
    # the one a semi-implicit solve at the frame's points gives (the last frame: an explicit
    # solve), to the GMRES tolerance; its geometry is the diagnostics row's
    model = VesicleModel(res.operator, gmres_rtol=1e-8)
    for f in series["files"][1:]:
        mesh, pd = read_mesh(tmp_path / f["name"])
        assert {"tension", "bending_force", "tension_force", "velocity"} <= set(pd)
        P = np.asarray(mesh.points)
        row = int(np.flatnonzero(d["step"] == f["step"])[0])
        assert area_volume(P, mesh.triangles)[0] == pytest.approx(d["area"][row], rel=1e-12)
        vf = model.solve(P) if f["step"] == 10 else model.solve_semi_implicit(P, 0.01)
        assert np.abs(vf.tension - pd["tension"]).max() < 1e-5 * np.abs(vf.tension).max()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "completed" and "dolfinx" in summary["versions"]
    assert summary["stopped_by"] == "end" and summary["edge_flips"] == 0
    # 10 semi-implicit solves, each preconditioned: at least one iteration and one LU
    assert summary["solver"]["gmres_iterations"] >= 10
    assert 1 <= summary["solver"]["factorisations"] <= 10
    assert (tmp_path / "beta.png").exists() and (tmp_path / "final.vtu").exists()
    assert res.state.step == 10


def _assert_same_run(full, resumed, full_dir, resumed_dir, columns) -> None:
    """The resumed run ends bitwise where the uninterrupted one does, with equal rows."""
    assert np.array_equal(resumed.state.points, full.state.points)
    d1 = read_diagnostics(full_dir / "diagnostics.csv")
    d2 = read_diagnostics(resumed_dir / "diagnostics.csv")
    for c in columns:
        assert np.array_equal(d1[c], d2[c]), c


def test_resume_reproduces_uninterrupted_run(tmp_path):
    """A run killed at step 6 whose last checkpoint is from step 4 (checkpoints every 4
    steps) resumes from step 4, drops the diagnostics rows written after it, and ends exactly
    (bitwise) where the uninterrupted run ends."""
    import shutil

    s = small_scene(time={"end": 0.12})
    full = run(s, out=tmp_path / "full", progress=False)
    run(s, out=tmp_path / "cut", progress=False, max_steps=6)
    run(s, out=tmp_path / "at4", progress=False, max_steps=4)
    shutil.copy(tmp_path / "at4" / "checkpoint.npz", tmp_path / "cut" / "checkpoint.npz")
    assert int(np.load(tmp_path / "cut" / "checkpoint.npz")["step"]) == 4
    assert len(read_diagnostics(tmp_path / "cut" / "diagnostics.csv")["t"]) == 3
    resumed = run(s, out=tmp_path / "cut", resume=True, progress=False)
    _assert_same_run(full, resumed, tmp_path / "full", tmp_path / "cut", ("step", "beta"))


def test_a_run_killed_before_its_summary_counts_its_time_up_to_its_checkpoint(tmp_path):
    """A process killed without writing summary.json (SIGKILL, a dead Dask worker) leaves
    only its checkpoint: the resumed run's wall_seconds_total counts the killed process up
    to that checkpoint (it counted 0 for it before, undercounting the campaign's cost)."""
    s = small_scene(time={"end": 0.12})
    out = tmp_path / "killed"
    run(s, out=out, progress=False, max_steps=6)
    (out / "summary.json").unlink()  # killed: no summary
    before = float(np.load(out / "checkpoint.npz")["wall_seconds"])
    assert before > 0
    resumed = run(s, out=out, resume=True, progress=False)
    summ = resumed.summary
    assert summ["wall_seconds_total"] == pytest.approx(before + summ["wall_seconds"])


def test_checkpoints_keep_the_lagged_factorisation_and_resume_bitwise(tmp_path):
    """A checkpoint at every step no longer throws the lagged LU away (it stores the geometry
    each factorisation was built at; a resumed run rebuilds it): 12 steps with 12
    checkpoints make fewer factorisations than checkpoints (before: at least one per
    checkpoint), and a run resumed from step 5 rebuilds the factorisation and ends bitwise
    where the uninterrupted run ends."""
    s = small_scene(time={"end": 0.12}, output={"every": 0.01, "checkpoint_every": 0.01})
    full = run(s, out=tmp_path / "full", progress=False)
    assert full.summary["steps"] == 12
    assert full.summary["solver"]["factorisations"] < 12 // 2, full.summary["solver"]
    run(s, out=tmp_path / "cut", progress=False, max_steps=5)
    assert "precond_points" in np.load(tmp_path / "cut" / "checkpoint.npz").files
    resumed = run(s, out=tmp_path / "cut", resume=True, progress=False)
    _assert_same_run(full, resumed, tmp_path / "full", tmp_path / "cut",
                     ("step", "beta", "gmres_iterations"))


def test_instability_is_detected_and_the_stable_scheme_is_not_stopped(tmp_path):
    """Explicit Euler at γ̇dt = 0.05, 3.4x its measured h³ step limit at 162 nodes (0.0149,
    demo_stability): the Ca = 0 relaxation is a gradient flow, so a rising energy is the
    signature of the instability; the run must stop on a fault before its end, after the
    energy rose, the checkpoint kept. The semi-implicit scheme at the same step (its limit:
    0.22) runs to the end with the energy falling at every output. Specific fault reasons are
    tested one by one in test_reliability."""
    common = dict(output={"every": 0.05, "checkpoint_every": 0.1},
                  stop={"area_tol": 0.5, "volume_tol": 0.5})
    s = small_scene(time={"integrator": "euler", "dt": 0.05, "end": 2.0}, **common)
    with pytest.raises(SimulationError) as exc:
        run(s, out=tmp_path / "euler", progress=False)
    d = read_diagnostics(tmp_path / "euler" / "diagnostics.csv")
    assert exc.value.t < 2.0 and np.diff(d["energy"]).max() > 0
    assert json.loads((tmp_path / "euler" / "summary.json").read_text())["status"] == "failed"
    assert (tmp_path / "euler" / "checkpoint.npz").exists()
    s = small_scene(time={"integrator": "semi-implicit", "dt": 0.05, "end": 1.0}, **common)
    res = run(s, out=tmp_path / "si", progress=False)
    assert res.summary["status"] == "completed"
    assert np.all(np.diff(res.diagnostics["energy"]) < 0)


def test_relaxation_keeps_the_reduced_volume_for_every_operator():
    """The Ca = 0 relaxation (100 semi-implicit steps, t = 2, 162 nodes) lowers the energy by
    a quarter and keeps v to 1e-3 for every operator (before the fix: +1.8e-3 (fem-p1-lumped)
    to +5.3e-3 (loop) here, +2.4 % on the demo scene with relax_time 5)."""
    from vesifem.dynamics.prepare import initial_mesh, relax
    from vesifem.dynamics.run import _model_kwargs
    from vesifem.geometry import measures

    for name in ("fem-p1-lumped", "fem-p1", "fem-p2", "loop"):
        s = Scene.from_dict({"shape": {"kind": "oblate", "reduced_volume": 0.635, "level": 2,
                                       "relax_time": 2.0, "relax_dt": 0.02},
                             "model": {"operator": name, "wall": False,
                                       "regularize": 0.0 if name == "fem-p2" else 2.0}})
        m = initial_mesh(s)
        op = make_operator(name, m)
        X = op.fit_control_points(np.asarray(m.points))
        Y = relax(s, op, X, _model_kwargs(s))
        v0 = measures(op.surface_points(X), m.triangles).reduced_volume
        v1 = measures(op.surface_points(Y), m.triangles).reduced_volume
        assert v0 == pytest.approx(0.635, abs=1e-9)
        assert abs(v1 - v0) < 1e-3, (name, v0, v1)
        assert op.energy(Y) < 0.8 * op.energy(X), name


def test_area_relaxation_restores_the_area_at_its_rate(oblate_model):
    """With D v = α (A0/A - 1) a, dA/dt = α (A0 - A) exactly (Σ_a D_ab v_b = ∫∇s·v dS is
    the rate of the flat P1 area), so an area 1 % short of A0 recovers as exp(-α t) up to
    the O(dt) error of the step: fitted rate within 3 % of α = 20 on a near-sphere."""
    from vesifem.geometry import area_volume

    a, _, c = spheroid_for_reduced_volume(0.98, "oblate")
    m = ellipsoid_meshes([a, c, a], 2)
    op = make_operator("fem-p1-lumped", m)
    model = VesicleModel(op, area_relaxation=20.0)
    P = np.asarray(m.points)
    A0 = area_volume(P, m.triangles)[0]
    model.reference_area = 1.01 * A0
    st = VesicleState(P, np.zeros(op.n_nodes))
    dt, gaps = 1e-3, []
    for _ in range(30):
        st, _ = step(model, st, dt, "semi-implicit")
        gaps.append(model.reference_area - area_volume(st.points, m.triangles)[0])
    rate = -np.polyfit(dt * np.arange(1, 31), np.log(gaps), 1)[0]
    assert rate == pytest.approx(20.0, rel=0.03)


def test_capillary_number_is_dimensionless():
    """Ca = ηγ̇R0³/κ: doubling κ (γ̇ doubles) or η (γ̇ halves) at the same Ca gives the same
    shapes at the same reported times γ̇t (area relaxation off: its rate is per simulation
    time), to the solver tolerances."""
    def betas(**model):
        model = {"ca": 1.0, "wall": True, "height": 1.5, "volume_correction": True, **model}
        s = small_scene(model=model, time={"dt": 0.02, "end": 0.2}, output={"every": 0.04})
        assert s.shear_rate == pytest.approx(model["ca"] * model.get("kappa", 1)
                                             / model.get("viscosity", 1))
        return run(s, progress=False).diagnostics["beta"]

    ref = betas()
    assert np.allclose(betas(kappa=2.0), ref, rtol=1e-6, atol=1e-9)
    assert np.allclose(betas(viscosity=2.0), ref, rtol=1e-6, atol=1e-9)
    assert not np.allclose(ref, betas(ca=2.0), rtol=1e-3)


@pytest.mark.parametrize("operator,wall,time", [
    ("loop", True, {"integrator": "semi-implicit", "dt": 0.02}),
    ("loop", True, {"integrator": "semi-implicit-2", "dt": 0.02, "adaptive": True,
                    "tol": 1e-3}),
    ("fem-p2", False, {"integrator": "semi-implicit-2", "dt": 0.02, "adaptive": True,
                       "tol": 1e-3}),
])
def test_operators_with_and_without_wall_run_and_are_divergence_free(tmp_path, operator,
                                                                      wall, time):
    """Loop above the wall (Blake kernel, 162 control points) and fem-p2 in free space, fixed
    and adaptive steps with the corrections on: the run ends at its end time and the
    velocity's surface divergence vanishes there."""
    s = small_scene(model={"operator": operator, "wall": wall, "height": 1.4, "ca": 1.0,
                           "volume_constraint": True, "area_relaxation": 10.0,
                           "regularize": 1.0 if operator == "loop" else 0.0},
                    time={"end": 0.08, **time}, output={"every": 0.04})
    res = run(s, out=tmp_path, progress=False)
    assert res.summary["status"] == "completed"
    assert res.summary["t_final"] == pytest.approx(0.08)
    rtol = 1e-8  # the divergence to 100 rtol, as in test_velocity_is_surface_divergence_free
    model = VesicleModel(res.operator, wall=wall, shear_rate=1.0, gmres_rtol=rtol)
    vf = model.solve(res.state.points)
    D = vf.state.divergence
    scale = np.abs(D).sum(axis=1).max() * np.abs(vf.velocity).max()
    assert np.abs(D @ vf.velocity.ravel()).max() < 100 * rtol * scale


@pytest.mark.parametrize("operator", ["fem-p1-lumped", "loop"])
def test_node_velocity_keeps_the_normal_and_gradient_parts_and_drops_the_circulation(
        operator, rng):
    """With tangential_motion λ = 1 the surface points move with the membrane velocity less
    the divergence-free part of its tangential velocity: the normal velocity at every surface
    point is the membrane's (to round-off, with the same vertex normals), a translation is
    kept exactly, λ = 0 is the Lagrangian motion (no node velocity), and on a spheroid of
    revolution a gradient field (∇s x, the tangential part of e_x) is kept and a spin about
    the axis (divergence-free) is dropped, both up to errors that converge at least at
    first order (the P1 gradient's order; measured 1.4-1.9 from 162 to 642 nodes) and stay
    below the mesh size."""
    from vesifem.dynamics.regularize import vertex_normals
    from vesifem.loop import subdivision_sphere

    axes = np.array([0.8, 0.8, 1.5])
    errors = []
    for level in (2, 3):
        m = subdivision_sphere(level)
        op = make_operator(operator, m)
        X = op.fit_control_points(np.asarray(m.points) * axes)
        state = op.evaluate(X)
        S = op.surface_points(X)
        nrm = vertex_normals(S, np.asarray(m.triangles), m.n_points)
        model = VesicleModel(op, tangential_motion=1.0)

        def moved(u):
            return op.values_at_nodes(model.node_velocity(X, op.coefficients_from_values(u),
                                                          state))

        assert VesicleModel(op).node_velocity(X, X, state) is None
        u = rng.normal(size=S.shape)
        assert np.allclose(np.einsum("ij,ij->i", moved(u), nrm),
                           np.einsum("ij,ij->i", u, nrm), atol=1e-12)
        U = np.array([0.3, -0.2, 0.1])
        assert np.allclose(moved(np.tile(U, (m.n_points, 1))), U, atol=1e-12)
        exact = S / axes**2
        exact /= np.linalg.norm(exact, axis=1)[:, None]
        grad_x = np.array([1.0, 0.0, 0.0]) - exact[:, :1] * exact
        spin = np.cross([0.0, 0.0, 1.0], S)
        e = np.asarray(m.topology.edges)
        h = np.linalg.norm(S[e[:, 1]] - S[e[:, 0]], axis=1).mean()
        errors.append((h, np.linalg.norm(moved(grad_x) - grad_x) / np.linalg.norm(grad_x),
                       np.linalg.norm(moved(spin)) / np.linalg.norm(spin)))
    (h2, g2, s2), (h3, g3, s3) = errors
    for coarse, fine in ((g2, g3), (s2, s3)):
        assert np.log(coarse / fine) / np.log(h2 / h3) >= 1.0
        assert fine < h3


def test_transition_time_interpolation():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    assert transition_time(t, np.array([-0.2, -0.1, 0.1, 0.2])) == pytest.approx(1.5)
    assert transition_time(t, np.array([-0.2, -0.1, -0.05, -0.01])) is None


# -- second-order and adaptive stepping ------------------------------------------------------


def relaxation(dt, **time):
    return Scene.from_dict({
        "shape": {"kind": "oblate", "reduced_volume": 0.635, "level": 2},
        "model": {"operator": "fem-p1-lumped", "wall": False, "ca": 0.0,
                  "area_relaxation": 10.0, "volume_constraint": True},
        "time": {"integrator": "semi-implicit-2", "dt": dt, "end": 1.0, **time},
        "output": {"every": 0.1, "checkpoint_every": 0.5, "plots": False, "vtu": False}},
        name="relax")


def test_semi_implicit_2_is_second_order_on_a_relaxation():
    """Ca = 0 relaxation of the v = 0.635 oblate spheroid (162 nodes) to t = 1 at steps 0.05,
    0.025, 0.0125 - up to 3.4 times the explicit limit (0.0149): the successive differences
    of the shape at t = 1 (β and the axes L1, L3) fall at a fitted order >= 1.8 (measured
    2.0-2.05 for β), without any reference solution; semi-implicit at order ≈ 1 (1.2). (The
    energy is not used: its mesh-scale part, set by the tangential node distribution, does
    not converge in dt for either scheme: differences 0.018, 0.018, 0.008 for semi-implicit-2
    from dt = 0.1, while β converges.)"""
    for method, lo, hi in (("semi-implicit-2", 1.8, 3.0), ("semi-implicit", 0.7, 1.4)):
        res = [run(relaxation(dt, integrator=method), progress=False) for dt in
               (0.05, 0.025, 0.0125)]
        for col in ("beta", "L1", "L3"):
            q = np.abs(np.diff([r.diagnostics[col][-1] for r in res]))
            order = np.log2(q[0] / q[1])
            assert lo <= order <= hi, (method, col, q, order)


def test_loop_sbdf2_relaxation_lowers_the_energy_at_every_step():
    """Ca = 0 is a gradient flow of the bending energy: a stable scheme lowers it at every
    step. Loop, 642 control points fitted to the v = 0.635 oblate spheroid, free space, ten
    SBDF2 steps of dt = 0.05 (the demo's first step). Linearised with the mixed K M⁻¹K
    instead of Loop's own Hessian K₂, the same steps raised E/8π from 1.888 to 1.893 at the
    fifth step and blew up by the tenth (4.8e3; measured): the mixed form is the Hessian of
    the L² projection of Δs x and underestimates Loop's mesh-scale stiffness (generalized
    eigenvalues of K₂ against K M⁻¹K up to 2.7 at 642 control points), beyond the 4/3 that
    SBDF2's extrapolated explicit part tolerates at large steps (semi-implicit Euler: 2)."""
    from vesifem.dynamics.integrators import step
    from vesifem.dynamics.state import VesicleState
    from vesifem.geometry import scale_to_ellipsoid, spheroid_for_reduced_volume
    from vesifem.loop import subdivision_sphere
    from vesifem.operators import make_operator

    m = scale_to_ellipsoid(subdivision_sphere(3), spheroid_for_reduced_volume(0.635, "oblate"))
    op = make_operator("loop", m)
    X = op.fit_control_points(np.asarray(m.points))
    model = VesicleModel(op, wall=False, shear_rate=0.0, area_relaxation=10.0,
                         volume_constraint=True)
    st = VesicleState(X, np.zeros(op.n_nodes))
    energies = [op.energy(X)]
    for _ in range(10):
        st, _ = step(model, st, 0.05, "semi-implicit-2")
        energies.append(op.energy(st.points))
    assert np.all(np.diff(energies) < 0), np.array(energies) / (8 * np.pi)


def test_adaptive_outputs_at_exact_times_and_resume_bitwise(tmp_path):
    """Adaptive semi-implicit-2: rows at the exact output times (steps clipped to them), the
    dt history in steps.csv and summary.json, and a run cut after 12 accepted steps resumes
    from its checkpoint bitwise to the uninterrupted run's end."""
    from vesifem.io.tables import read_csv

    s = relaxation(0.02, adaptive=True, tol=1e-3, dt_max=0.2)
    full = run(s, out=tmp_path / "full", progress=False)
    d = full.diagnostics
    assert np.allclose(d["t"], 0.1 * np.arange(1, 11), rtol=0, atol=1e-12)
    steps = read_csv(tmp_path / "full" / "steps.csv")
    acc = [a for a in steps if a["outcome"] == "accepted"]
    ts = full.summary["time_stepping"]
    assert ts["accepted"] == len(acc) == full.state.step and ts["dt_max"] <= 0.2 + 1e-12
    assert max(float(a["error_estimate"]) for a in acc) <= 1e-3
    assert len({round(float(a["dt"]), 9) for a in acc}) > 3  # the step really adapts
    run(s, out=tmp_path / "cut", progress=False, max_steps=12)
    resumed = run(s, out=tmp_path / "cut", resume=True, progress=False)
    assert np.array_equal(resumed.state.points, full.state.points)
    d2 = read_diagnostics(tmp_path / "cut" / "diagnostics.csv")
    assert np.array_equal(d["beta"], d2["beta"]) and np.array_equal(d["dt"], d2["dt"])
    assert read_csv(tmp_path / "cut" / "steps.csv") == steps


def test_a_failed_adaptive_step_is_retried_smaller(tmp_path, monkeypatch):
    """A step whose solve fails (SolverError forced on the 5th attempt) is rejected and
    retried at a quarter of its size; the run completes. A tolerance no step can meet ends
    with the fault "dt-min"."""
    from vesifem.dynamics.integrators import integrator
    from vesifem.io.tables import read_csv

    integ = integrator("semi-implicit-2")
    real = type(integ).step_with_error
    calls = [0]

    def flaky(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == 5:
            raise SolverError("forced failure")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(type(integ), "step_with_error", flaky)
    res = run(relaxation(0.02, adaptive=True, tol=1e-3), out=tmp_path / "a", progress=False)
    steps = read_csv(tmp_path / "a" / "steps.csv")
    k = next(i for i, a in enumerate(steps) if a["outcome"] == "solver")
    assert steps[k + 1]["outcome"] == "accepted"
    assert float(steps[k + 1]["dt"]) == pytest.approx(0.25 * float(steps[k]["dt"]))
    assert res.summary["time_stepping"]["rejected_by"]["solver"] == 1
    monkeypatch.setattr(type(integ), "step_with_error", real)
    with pytest.raises(SimulationError) as exc:
        run(relaxation(0.02, adaptive=True, tol=1e-14, dt_min=1e-3), out=tmp_path / "b",
            progress=False)
    assert exc.value.reason == "dt-min"


def test_adaptive_step_rejects_on_its_error_before_checking_the_trial_state(monkeypatch):
    """A trial step too large for the tolerance may end anywhere, e.g. through the wall: it is
    rejected for its error estimate and retried smaller, not taken as a fault of the vesicle
    (a stub integrator whose error estimate is dt and whose nodes fall at speed 10)."""
    from types import SimpleNamespace

    import vesifem.dynamics.stepper as stepper_module
    from vesifem.dynamics.monitor import Monitor, face_normals
    from vesifem.geometry import icosphere

    m = icosphere(1)
    P0 = np.asarray(m.points) + [0.0, 1.5, 0.0]  # lowest node at y = 0.5

    class Falling:
        error_order = 1

        def step_with_error(self, model, state, dt, options):
            new = VesicleState(np.asarray(state.points) - [0.0, 10.0 * dt, 0.0], state.tension,
                               state.t + dt, state.step + 1)
            v = np.tile([0.0, -10.0, 0.0], (m.n_points, 1))
            return new, SimpleNamespace(error_estimate=dt, field=SimpleNamespace(velocity=v))

    monkeypatch.setattr(stepper_module, "integrator", lambda name: Falling())
    from vesifem.dynamics.scene import StopSpec

    monitor = Monitor(StopSpec(min_gap=0.01), True, m.triangles, 1.0, 1.0,
                      face_normals(P0, np.asarray(m.corners)), lambda P: (1.0, 1.0))
    st = SimpleNamespace(model=None, op=SimpleNamespace(surface_points=lambda X: X),
                         method="stub", trap_tol=1e-6, trap_maxiter=30, monitor=monitor,
                         corrections=stepper_module.Corrections(), time_scale=1.0,
                         last_drifts=(0.0, 0.0))
    control = stepper_module.StepControl(tol=1e-2, dt_min=1e-8, dt_max=1.0)
    state = VesicleState(P0, np.zeros(m.n_points))
    new, _, _, attempts = stepper_module.advance_adaptive(st, state, 0.1, 1.0, control)
    # the first trial (dt 0.1) would have ended 0.5 below the wall
    assert attempts[0].outcome == "error" and attempts[0].dt == pytest.approx(0.1)
    assert attempts[-1].outcome == "accepted" and attempts[-1].dt <= 1e-2
    assert np.asarray(new.points)[:, 1].min() > 0.4


def test_the_min_angle_floor_holds_for_the_loop_control_net():
    """`[stop] min_angle` checks Loop's control net as well as its limit vertices: in long
    shear runs the net around a valence-5 vertex collapses while the limit vertices stay
    regular (measured on the demo set-up with tangential_motion = 1: the control net's
    smallest angle 9.9° → 2.0° over the last five steps before the blow-up, the limit
    vertices' 10.4°; README). Here one control point of the 162-point sphere is moved 80 % of
    the way to a neighbour: a sliver of the control net (about 9°) whose limit vertices keep
    angles above 35°. Finite-element operators have no control net (None): the nodes are
    the mesh."""
    from vesifem.dynamics.monitor import Monitor, face_normals, mesh_quality
    from vesifem.dynamics.scene import StopSpec
    from vesifem.loop import subdivision_sphere

    m = subdivision_sphere(2)
    T = np.asarray(m.triangles)
    op = make_operator("loop", m)
    X = op.fit_control_points(np.asarray(m.points))
    edges = np.asarray(m.topology.edges)
    j = int(edges[(edges == 0).any(axis=1)][0].max())  # a neighbour of vertex 0 (valence 5)
    X[0] += 0.8 * (X[j] - X[0])
    S = op.surface_points(X)
    floor = 15.0
    assert mesh_quality(S, T)[0] > 2 * floor > 2 * mesh_quality(X, T)[0]
    for control, faults in ((None, False), (op.control_net, True)):
        monitor = Monitor(StopSpec(min_angle=floor), False, T, 1.0, 1.0,
                          face_normals(S, T), lambda P: (1.0, 1.0), control)
        if faults:
            with pytest.raises(SimulationError, match="control net") as exc:
                monitor.accept(S, 1.0, 0.0)
            assert exc.value.reason == "mesh"
        else:
            monitor.accept(S, 1.0, 0.0)  # the limit vertices alone pass
    assert make_operator("fem-p1-lumped", m).control_net(S) is None


def test_extrapolate_is_exact_for_quadratics_and_refuses_another_system():
    """The warm start's Lagrange extrapolation reproduces a quadratic in t from three
    solutions at uneven times (as adaptive steps leave them), a line from two, a constant
    from one; vectors of different lengths (a changed system) give None."""
    from vesifem.dynamics.state import extrapolate

    c = np.random.default_rng(0).normal(size=(3, 5))
    z = lambda t: c[0] + c[1] * t + c[2] * t * t  # noqa: E731
    ts = (0.31, 0.2, 0.05)  # newest first
    hist = tuple((t, z(t)) for t in ts)
    assert np.allclose(extrapolate(hist, 0.47), z(0.47), rtol=0, atol=1e-12)
    line = lambda t: c[0] + c[1] * t  # noqa: E731
    assert np.allclose(extrapolate(tuple((t, line(t)) for t in ts[:2]), 0.5), line(0.5),
                       rtol=0, atol=1e-12)
    assert np.array_equal(extrapolate(hist[:1], 9.0), z(0.31))
    assert extrapolate(hist[:2] + ((0.05, np.zeros(6)),), 0.47) is None
    assert extrapolate((), 0.47) is None


def test_the_warm_start_saves_saddle_iterations_and_keeps_the_solution(oblate_model):
    """semi-implicit-2 at a fixed step (162 nodes, Ca = 1 free shear, 40 steps of dt = 0.02):
    starting each saddle GMRES from the extrapolated earlier solutions takes fewer iterations
    in all than starting it from the preconditioned right-hand side (measured 181 against
    232: the cold start's count grows as the lagged factorisation ages, the warm start's
    stays at 2-5), and both runs end within 1 % of the time discretisation's own error (the
    sum of the steps' local error estimates, 6.6e-3) of a run solved to 1e-11 (measured:
    7e-8 and 8e-8)."""
    op, P = oblate_model
    ends, its, errs = [], [], []
    for warm, rtol in ((True, GMRES_RTOL), (False, GMRES_RTOL), (False, 1e-11)):
        model = VesicleModel(op, shear_rate=1.0, area_relaxation=10.0, volume_constraint=True,
                             gmres_rtol=rtol)
        state = VesicleState(P, np.zeros(op.tension_nodes.size))
        total, err = 0, 0.0
        for _ in range(40):
            if not warm:
                state = state.replace(solutions=())
            state, info = step(model, state, 0.02, "semi-implicit-2")
            total += info.gmres_iterations
            err += 0.0 if np.isnan(info.error_estimate) else info.error_estimate
        ends.append(np.asarray(state.points))
        its.append(total)
        errs.append(err)
    assert its[0] < its[1], its
    for end in ends[:2]:
        assert np.abs(end - ends[2]).max() < 0.01 * errs[2]
