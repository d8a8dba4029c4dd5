"""Physical validation of the dynamics (long: ``pytest -m slow``). Meshes of 642 nodes,
semi-implicit steps; each test names what it checks and what was measured."""

import numpy as np
import pytest

from vesifem.dynamics.monitor import mesh_quality
from vesifem.dynamics.run import run
from vesifem.dynamics.scene import Scene

pytestmark = pytest.mark.slow


def scene(**over) -> Scene:
    d = {"shape": {"kind": "oblate", "reduced_volume": 0.635, "level": 3},
         "model": {"operator": "fem-p1-lumped", "wall": False, "ca": 0.0,
                   "area_relaxation": 10.0, "volume_correction": True, "area_correction": True,
                   "regularize": 2.0},
         "time": {"integrator": "semi-implicit", "dt": 0.01, "end": 1.0},
         "output": {"every": 0.05, "checkpoint_every": 0.5, "plots": False, "vtu": False}}
    for sec, vals in over.items():
        d.setdefault(sec, {}).update(vals)
    return Scene.from_dict(d, name="validation")


def thickness_profile(P, axis=1):
    """Thickness along ``axis`` of an axisymmetric-ish shape: near the axis and at the rim."""
    others = [k for k in range(3) if k != axis]
    r = np.linalg.norm(P[:, others] - P[:, others].mean(axis=0), axis=1)
    rmax = r.max()
    def thick(lo, hi):
        sel = (r >= lo * rmax) & (r <= hi * rmax)
        return float(np.ptp(P[sel, axis]))
    return thick(0.0, 0.15), max(thick(a, a + 0.1) for a in np.arange(0.4, 0.85, 0.05))


def test_relaxation_oblate_becomes_biconcave(tmp_path):
    """v = 0.635 oblate spheroid at Ca = 0 without drift corrections or regularisation (they
    are not energy-neutral: with them on, E rises by 4e-5 relative near equilibrium, measured):
    E decreases at every output (a gradient flow; measured 51.97 -> 46.20 at t = 1), area and
    volume drift by at most 0.36 % and 0.46 % (asserted: 0.5 %), and the shape relaxes to a
    discocyte whose centre is thinner than its rim (measured thickness 0.39 at the centre,
    0.81 at the rim)."""
    s = scene(model={"area_relaxation": 0.0, "volume_correction": False, "regularize": 0.0})
    res = run(s, out=tmp_path, progress=False)
    d = res.diagnostics
    assert np.all(np.diff(d["energy"]) < 0)
    assert np.abs(d["area_drift"]).max() < 5e-3 and np.abs(d["volume_drift"]).max() < 5e-3
    P = res.operator.surface_points(res.state.points)
    centre, rim = thickness_profile(P, axis=1)
    assert centre < 0.8 * rim, (centre, rim)


def test_relaxation_prolate_stays_prolate(tmp_path):
    res = run(scene(shape={"kind": "prolate", "reduced_volume": 0.9}), out=tmp_path,
              progress=False)
    d = res.diagnostics
    assert np.all(d["beta"] > 0)
    assert np.all(np.diff(d["energy"]) < 1e-9 * d["energy"][0])


def test_free_shear_tank_treading(tmp_path):
    """v = 0.9, Ca = 1, free space: after a transient, θ and D_xy are constant while the
    membrane keeps moving (tank-treading)."""
    s = scene(shape={"kind": "prolate", "reduced_volume": 0.9},
              model={"ca": 1.0}, time={"dt": 0.05, "end": 12.0}, output={"every": 0.25})
    res = run(s, out=tmp_path, progress=False)
    d = res.diagnostics
    late = d["t"] > 8.0
    assert np.ptp(d["theta"][late]) < 0.01 and np.ptp(d["taylor_dxy"][late]) < 0.01
    assert 0.1 < d["theta"][late].mean() < 0.785  # inclined toward the flow, below π/4
    # the membrane still moves: velocities relative to the centroid are of order γ̇R0
    from vesifem.dynamics.model import VesicleModel

    model = VesicleModel(res.operator, wall=False, shear_rate=1.0)
    vf = model.solve(res.state.points)
    v = vf.collocation_velocity - vf.collocation_velocity.mean(axis=0)
    assert np.linalg.norm(v, axis=1).mean() > 0.2


def test_wall_shear_ca2_oblate_to_prolate(tmp_path):
    """The paper's set-up (v = 0.635, h0 = 1.1, Ca = 2): Ca is four times the paper's
    Ca_c ≈ 0.52 for this v near the wall (Degonville et al., Fig. 4b/5b), so β must cross 0
    (oblate -> prolate) and stay positive. Measured t_tr 4.85 (γ̇t) with fem-p1-lumped at 642
    nodes; the value itself is checked by the convergence demo, not against a range here."""
    s = scene(model={"wall": True, "height": 1.1, "ca": 2.0},
              shape={"relax_time": 0.5, "relax_dt": 0.02},
              time={"dt": 0.05, "end": 7.0}, output={"every": 0.25})
    res = run(s, out=tmp_path, progress=False)
    tt = res.summary["transition_time"]
    assert tt is not None
    assert res.diagnostics["beta"][-1] > 0


def test_wall_shear_ca0375_stays_oblate_and_lifts_off(tmp_path):
    """Ca = 0.375, below the paper's Ca_c ≈ 0.52 (v = 0.635, h0 = 1.1): β stays negative (the
    oblate shape is stable), the centroid rises (lift) and the vesicle tilts (θ > 0), as in the
    paper's Fig. 5."""
    s = scene(model={"wall": True, "height": 1.1, "ca": 0.375},
              shape={"relax_time": 0.5, "relax_dt": 0.02},
              time={"dt": 0.05, "end": 10.0}, output={"every": 0.5})
    res = run(s, out=tmp_path, progress=False)
    d = res.diagnostics
    assert np.all(d["beta"] < 0)
    assert d["height"][-1] > d["height"][0] + 0.02
    assert d["theta"][-1] > 0


def _demo(operator: str, level: int, end: float) -> Scene:
    """The README demo scene (v = 0.635, h0 = 1.1, Ca = 2, semi-implicit-2) at fixed
    γ̇Δt = 0.05 with ``operator`` on the level-``level`` mesh."""
    from dataclasses import replace
    from pathlib import Path

    s = Scene.from_toml(Path(__file__).resolve().parents[1] / "demos" / "scenes" / "demo.toml")
    return replace(s, shape=replace(s.shape, level=level),
                   model=replace(s.model, operator=operator),
                   time=replace(s.time, adaptive=False, end=end),
                   output=replace(s.output, plots=False, vtu=False))


def test_loop_and_dolfinx_transition_times_agree(tmp_path):
    """t_tr with the Loop reference and with fem-p1-lumped on the demo set-up at 642 nodes
    agree within their combined discretisation error, each estimated by its own change from
    162 to 642 nodes (for a method converging at order >= 1, the error at 642 nodes is at
    most that change). Measured (2026-12-15): Loop 4.813 -> 4.569, fem-p1-lumped 4.716 ->
    4.709; difference at 642 nodes 0.140 (3.0 %) against the bound 0.251. (Loop is
    linearised with its own Hessian; before, SBDF2 was unstable with Loop at 642 control
    points and this set-up did not transition by γ̇t = 6.) Loop runs to γ̇t = 7: at 642
    control points its run ends at γ̇t ≈ 8.1 (its Lagrangian control mesh shears in
    tank-treading until the fixed step no longer resolves it, the open defect of Loop;
    README)."""
    tts = {}
    for op in ("loop", "fem-p1-lumped"):
        for level in (2, 3):
            res = run(_demo(op, level, 7.0), out=tmp_path / f"{op}{level}", progress=False)
            assert res.summary["status"] == "completed"
            tts[op, level] = res.summary["transition_time"]
    assert None not in tts.values(), tts
    bound = sum(abs(tts[op, 3] - tts[op, 2]) for op in ("loop", "fem-p1-lumped"))
    assert abs(tts["loop", 3] - tts["fem-p1-lumped", 3]) <= bound, tts


def _tank_treading(level, ca, wall, flip_angle, end, length_equalisation=0.0,
                   regularize=2.0, smoothing_passes=0, operator="fem-p1-lumped"):
    """The prolate v = 0.635 tank-treading scene (``dt_max`` 0.25, lowered to the
    smoothing's limit 0.5/regularize; benchmarks/bench_mesh_quality.py runs the same)."""
    return scene(shape={"kind": "prolate", "level": level, "relax_time": 0.2,
                        "relax_dt": 0.02, "smoothing_passes": smoothing_passes},
                 model={"operator": operator, "wall": wall, "height": 1.1, "ca": ca,
                        "flip_angle": flip_angle,
                        "volume_constraint": True, "regularize": regularize,
                        "length_equalisation": length_equalisation},
                 time={"integrator": "semi-implicit-2", "adaptive": True, "tol": 1e-3,
                       "dt": 0.05, "dt_max": min(0.25, 0.5 / regularize), "end": end},
                 output={"every": 0.5, "checkpoint_every": 2.0})


def _quality_cases():
    for operator in ("fem-p1-lumped", "fem-p2"):
        for ca in (0.7, 2.0, 10.0):
            for wall in (True, False):
                yield pytest.param(ca, wall, operator,
                                   id=f"{ca}-{'wall' if wall else 'free'}-{operator}")


@pytest.mark.parametrize("ca, wall, operator", list(_quality_cases()))
def test_flipped_mesh_keeps_its_quality_over_40_shear_times(tmp_path, ca, wall, operator):
    """Mesh quality over γ̇t = 40 of tank-treading (v = 0.635 prolate, 642 nodes,
    fem-p1-lumped, the initial mesh smoothed on the exact spheroid by smoothing_passes = 200,
    flip_angle = 20, the two-sided length-equalising spring length_equalisation = 0.7,
    length_repulsion = 1, regularize = 3): the issue's targets, smallest angle >= 15° and
    largest edge ratio <= 5 in the initial mesh and at every row, area and volume kept.
    Without flips the same set-up falls to 4.7° and edge ratio 14 by γ̇t = 10 (measured).

    Measured (2026-12-19, benchmarks/bench_mesh_quality.py --smoothing-passes 200, the same
    scenes; smallest angle / largest ratio): initial 27.0° / 2.53; Ca = 0.7 wall 20.1° /
    4.14, free space 19.7° / 3.47; Ca = 2 wall 20.1° / 3.68, free space 20.0° / 3.90; Ca = 10
    wall 20.2° / 3.58, free space 20.0° / 3.82. From the unsmoothed icosahedral mesh (12.4° /
    6.5 before the first step, which the rows, from γ̇t = 0.5 on, did not show): 20.0-20.3° /
    3.61-4.96, the largest a transient at γ̇t 3.5-4.5 at Ca = 10 near the wall. Before, with
    the one-sided spring (length_repulsion = 0, regularize = 2): 16.0-18.8° / 5.68-6.77; the
    umbrella alone: 8.04 (Ca = 2 free).

    fem-p2 (642 nodes = 162 vertices; the curved meshes' smoothing and flips, measured
    2026-12-21 by benchmarks/bench_mesh_quality.py --operators fem-p2 --smoothing-passes 200):
    initial 31.8° / 1.91; Ca = 0.7 wall 19.7° / 3.85, free space 10.97° / 4.55 (dips at
    γ̇t 4, 17.5 and 18: a cap whose flip the flat meshes' 40° dihedral limit refused);
    Ca = 2 wall 19.0° / 3.94, free 20.0° / 3.45; Ca = 10 wall 20.1° / 3.71, free 20.3° /
    3.22. With the curved meshes' 80° limit (flips.CURVED_MAX_DIHEDRAL_DEG, later that day):
    Ca = 0.7 free space 20.0° / 3.39; Ca = 2 and 10 free space unchanged to every printed
    digit (20.0° / 3.45, 20.3° / 3.22: no pair there needed the wider limit); the wall cases
    were not rerun."""
    from vesifem.dynamics.prepare import initial_mesh

    sc = _tank_treading(3, ca, wall, 20.0, 40.0, length_equalisation=0.7, regularize=3.0,
                        smoothing_passes=200, operator=operator)
    m0 = initial_mesh(sc)
    angle0, ratio0 = mesh_quality(np.asarray(m0.points), np.asarray(m0.corners))
    assert angle0 >= 15.0 and ratio0 <= 5.0, (angle0, ratio0)
    res = run(sc, out=tmp_path, progress=False)
    d = res.diagnostics
    assert res.summary["status"] == "completed"
    assert d["min_angle_deg"].min() >= 15.0, d["min_angle_deg"].min()
    assert d["edge_ratio"].max() <= 5.0, d["edge_ratio"].max()
    assert np.abs(d["reduced_volume"] - d["reduced_volume"][0]).max() < 1e-3


@pytest.mark.parametrize("operator", ["fem-p1-lumped", "fem-p2"])
def test_flips_change_the_shape_less_than_the_discretisation_error(tmp_path, operator):
    """Free space, Ca = 2, γ̇t = 10 of tank-treading: β and θ with and without flips at 642
    nodes differ by less than the 642-node discretisation error, estimated from the 162- and
    642-node runs as |x_162 - x_642| / 3 (second order in h); so do flips together with the
    long tank-treading test's smoothing (two-sided spring ε = 0.7, ρ = 1, regularize = 3).
    Measured (fixed steps 0.05, γ̇t = 10): β 0.3683 / 0.3699, θ 0.2073 / 0.2055 with /
    without flips; at 162 nodes β ≈ 0.34. fem-p2 (2026-12-21, these scenes, adaptive as
    here; β / θ over γ̇t 8-10): 0.37770 / 0.20048 without flips, 0.37712 / 0.20526 with,
    0.37685 / 0.20493 with the spring; 162 nodes (42 vertices) 0.212 / -0.128, so the bound
    is loose for fem-p2."""
    out = {}
    for name, level, flips, eps, rate in (("coarse", 2, 0.0, 0.0, 2.0),
                                          ("fine", 3, 0.0, 0.0, 2.0),
                                          ("flipped", 3, 20.0, 0.0, 2.0),
                                          ("equalised", 3, 20.0, 0.7, 3.0)):
        d = run(_tank_treading(level, 2.0, False, flips, 10.0, length_equalisation=eps,
                               regularize=rate, operator=operator),
                out=tmp_path / name, progress=False).diagnostics
        late = d["t"] >= 8.0
        out[name] = (d["beta"][late].mean(), d["theta"][late].mean())
    for k in range(2):
        err = abs(out["coarse"][k] - out["fine"][k]) / 3
        for name in ("flipped", "equalised"):
            assert abs(out[name][k] - out["fine"][k]) <= err, out
