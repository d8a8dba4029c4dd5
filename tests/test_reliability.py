"""Bad input and faults end cleanly: one line and exit 2 before any heavy work for bad input;
a named reason in summary.json, the last checkpoint kept and exit 1 for a fault mid-run.

Each case runs the real command line (``python -m vesifem.cli.main``); faults that a small
scene cannot provoke on its own (a singular matrix, running out of memory) are injected by
:file:`tests/fault_runner.py`, which wraps the integrator the run calls and then runs the same
``main()``. The README's table of bad inputs and faults is this file's cases.
"""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import oblate_saddle_system

from vesifem.dynamics.outputs import load_checkpoint, read_diagnostics
from vesifem.dynamics.scene import Scene, SceneError

ROOT = Path(__file__).resolve().parents[1]

SCENE = """
name = "rel"
[shape]
kind = "{kind}"
reduced_volume = {v}
level = 2
file = "{file}"
[model]
operator = "fem-p1-lumped"
wall = {wall}
height = {height}
ca = {ca}
volume_correction = true
area_correction = true
[time]
integrator = "{integrator}"
dt = {dt}
end = {end}
[output]
every = {every}
checkpoint_every = {ckpt}
plots = false
vtu = false
[stop]
min_gap = {min_gap}
area_tol = {area_tol}
max_velocity = {max_velocity}
"""

DEFAULTS = dict(kind="oblate", v=0.75, file="", wall="false", height=1.5, ca=1.0,
                integrator="semi-implicit", dt=0.02, end=0.12, every=0.02, ckpt=0.04,
                min_gap=0.05, area_tol=0.02, max_velocity=1e4)


def write_scene(path: Path, **over) -> Path:
    path.write_text(SCENE.format(**{**DEFAULTS, **over}))
    return path


def cli(*args, runner=None, timeout=600):
    cmd = [sys.executable, str(ROOT / "tests" / "fault_runner.py"), runner] if runner else \
        [sys.executable, "-m", "vesifem.cli.main"]
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout)


def one_line(r) -> str:
    """The error output is one line and has no traceback."""
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    return lines[0]


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


# -- bad input: exit 2, one line, nothing heavy ------------------------------------------------


@pytest.mark.parametrize("key,value,match", [
    ("ca", "nan", "ca must be a finite number"),
    ("dt", "inf", "dt must be a finite number"),
    ("height", "nan", "height must be a finite number"),
    ("v", "1.5", "reduced_volume"),
    ("integrator", "leapfrog", "integrator"),
])
def test_bad_scene_values_are_refused(tmp_path, key, value, match):
    s = write_scene(tmp_path / "s.toml", **{key: value})
    r = cli("run", s, "--out", tmp_path / "o", "--quiet")
    assert r.returncode == 2 and match in one_line(r)
    assert not (tmp_path / "o").exists()


def test_scene_validation_covers_every_float():
    """Every float field of every section is checked for NaN/inf in Scene.validate."""
    import dataclasses

    base = Scene()
    for sec in ("shape", "model", "time", "output", "stop", "bem"):
        for f in dataclasses.fields(getattr(base, sec)):
            if isinstance(getattr(getattr(base, sec), f.name), float):
                with pytest.raises(SceneError, match=f"{f.name} must be a finite number"):
                    Scene.from_dict({sec: {f.name: float("nan")}})


def test_smoothing_passes_are_refused_where_they_cannot_apply():
    with pytest.raises(SceneError, match="smoothing_passes"):
        Scene.from_dict({"shape": {"smoothing_passes": -1}})
    with pytest.raises(SceneError, match="smoothing_passes"):
        Scene.from_dict({"shape": {"kind": "file", "file": "x.vtu", "smoothing_passes": 10}})


@pytest.mark.parametrize("key,value", [("smoothing_passes", 2.5), ("smoothing_passes", True),
                                       ("level", 2.5)])
def test_an_integer_scene_key_refuses_what_it_would_truncate(key, value):
    with pytest.raises(SceneError, match=key):
        Scene.from_dict({"shape": {key: value}})
    assert getattr(Scene.from_dict({"shape": {key: 3.0}}).shape, key) == 3


def test_smoothing_fraction_beyond_one_half_is_refused():
    with pytest.raises(SceneError, match="regularize"):
        Scene.from_dict({"model": {"regularize": 20.0}, "time": {"dt": 0.05}})


def test_level_6_dense_is_refused_with_a_memory_estimate(tmp_path):
    """40962 nodes: the dense single layer alone is 36 N² bytes = 56 GiB."""
    s = write_scene(tmp_path / "s.toml")
    s.write_text(s.read_text().replace("level = 2", "level = 6")
                 + '\n[bem]\nbackend = "dense"\n')
    t0 = time.perf_counter()
    r = cli("run", s, "--out", tmp_path / "o", "--quiet")
    line = one_line(r)
    assert r.returncode == 2 and "40962 nodes" in line and "GiB" in line and "available" in line
    assert time.perf_counter() - t0 < 60  # refused before building anything


def test_memory_estimate_counts_the_stored_matrices():
    from vesifem.bem import BemOptions
    from vesifem.bem.backends import stored_matrix_bytes
    from vesifem.bem.symmetric import symmetric_entries
    from vesifem.dynamics.prepare import memory_estimate

    n = 2562
    auto, double = BemOptions(backend="auto"), BemOptions(backend="auto", single_precision=False)
    # the dense quadrature's (3N)² matrix in the stored precision; the corrected point sum's
    # symmetric kernel storage while it fits kernel_bytes_max; nothing for the FMM
    assert stored_matrix_bytes(n, auto) == 4 * (3 * n) ** 2
    assert stored_matrix_bytes(n, double) == 8 * (3 * n) ** 2
    assert stored_matrix_bytes(4 * n + 2, auto) == 4 * symmetric_entries(4 * n + 2)
    assert stored_matrix_bytes(4 * n + 2, double) == 8 * symmetric_entries(4 * n + 2)
    assert stored_matrix_bytes(4 * n + 2, BemOptions(backend="fmm")) == 0
    assert stored_matrix_bytes(4 * n + 2, BemOptions(backend="corrected",
                                                     kernel_bytes_max=2**30)) == 0
    matrix = stored_matrix_bytes(n, auto)
    explicit = memory_estimate(n, n, 0, matrix)
    semi = memory_estimate(n, n, 1, matrix)
    assert explicit - 500 * 2**20 == matrix + 35_000 * n  # the matrix and the sparse blocks
    # + the single-precision saddle matrix, its transient products and one LU per factorisation
    assert memory_estimate(n, n, 2, matrix) - semi == 4 * (4 * n) ** 2
    # without a stored matrix: the sparse correction and sparse LU, linear in N
    sparse = memory_estimate(4 * n, 4 * n, 2, 0, dense_lu=False)
    assert sparse - 500 * 2**20 == 4 * n * (35_000 + 2 * 150_000)


def test_the_dense_lu_stays_within_its_memory_estimate():
    """tracemalloc (numpy reports its buffers) around one factorisation at 162 nodes: the
    peak stays below the estimate's share for one LU, and what is kept is the
    single-precision factor, 4 (3N + n_c)² bytes."""
    import tracemalloc

    from vesifem.dynamics.prepare import memory_estimate
    from vesifem.dynamics.semi_implicit import dense_lu

    system = oblate_saddle_system()
    n, nt = system.n, system.D.shape[0]
    system.DT  # the system's own cached Dᵀ, formed before: not the LU's
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        solve = dense_lu(system)
        kept, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak - before <= memory_estimate(n, nt, 1, 0) - memory_estimate(n, nt, 0, 0)
    assert kept - before == pytest.approx(4 * system.size**2, rel=0.02)
    assert callable(solve)


def test_vesicle_through_the_wall_is_refused(tmp_path):
    s = write_scene(tmp_path / "s.toml", wall="true", height=0.2)
    r = cli("run", s, "--out", tmp_path / "o", "--quiet")
    assert r.returncode == 2 and "below the wall" in one_line(r)


@pytest.mark.parametrize("content,match", [
    (None, "no such file"),
    ("not a mesh\n", "cannot read"),
    ("open", "boundary"),
])
def test_bad_mesh_file_is_one_line(tmp_path, content, match):
    mesh = tmp_path / "shape.vtu"
    if content == "open":  # a closed icosphere with one triangle removed
        import meshio

        from vesifem.geometry import icosphere

        m = icosphere(1)
        meshio.write(mesh, meshio.Mesh(np.asarray(m.points),
                                       [("triangle", np.asarray(m.triangles)[1:])]))
    elif content is not None:
        mesh.write_text(content)
    s = write_scene(tmp_path / "s.toml", kind="file", file=mesh.name)
    r = cli("run", s, "--out", tmp_path / "o", "--quiet")
    line = one_line(r)
    assert r.returncode == 2 and line.startswith("vesifem: invalid mesh") and match in line, line


def test_resume_refuses_a_changed_scene(tmp_path):
    s = write_scene(tmp_path / "s.toml")
    out = tmp_path / "o"
    assert cli("run", s, "--out", out, "--quiet").returncode == 0
    changed = write_scene(tmp_path / "c.toml", ca=2.0)
    r = cli("run", changed, "--resume", out, "--quiet")
    assert r.returncode == 2 and "only move its end time" in one_line(r)
    r = cli("run", "--resume", tmp_path / "nowhere", "--quiet")
    assert r.returncode == 2 and "not a run directory" in one_line(r)


# -- faults mid-run: exit 1, reason in summary.json, checkpoint kept ---------------------------


def assert_fault(r, out: Path, reason: str, status: str = "failed") -> dict:
    assert r.returncode == 1, r.stderr
    assert f"[{reason}]" in one_line(r)
    s = summary(out)
    assert s["status"] == status and s["error"]["reason"] == reason, s.get("error")
    state, _ = load_checkpoint(out / "checkpoint.npz")
    assert np.isfinite(state.points).all()
    return s


@pytest.mark.parametrize("exc,reason", [
    ("FloatingPointError", "nan"),
    ("MemoryError", "memory"),
    ("LinAlgError", "solver"),
    ("KrylovError", "solver"),
    ("SolverError", "solver"),
])
def test_injected_faults_end_cleanly(tmp_path, exc, reason):
    """The exception is raised by the integrator at step 4 (after the step-4 checkpoint)."""
    s = write_scene(tmp_path / "s.toml")
    out = tmp_path / "o"
    r = cli("run", s, "--out", out, "--quiet", runner=f"{exc}@4")
    sm = assert_fault(r, out, reason)
    assert sm["steps"] == 4 and load_checkpoint(out / "checkpoint.npz")[0].step == 4


def test_blow_up_and_drift_are_caught_at_the_step_they_happen(tmp_path):
    """Drift and velocity are checked after every step, not only at output steps (one output
    row at the end here)."""
    s = write_scene(tmp_path / "a.toml", area_tol=1e-12, every=0.12)
    s.write_text(s.read_text().replace("area_correction = true", "area_correction = false"))
    r = cli("run", s, "--out", tmp_path / "a", "--quiet")
    sm = assert_fault(r, tmp_path / "a", "area-drift")
    assert sm["error"]["t"] == pytest.approx(0.02)
    s = write_scene(tmp_path / "b.toml", max_velocity=1e-6, every=0.12)
    r = cli("run", s, "--out", tmp_path / "b", "--quiet")
    sm = assert_fault(r, tmp_path / "b", "blow-up")
    assert sm["error"]["t"] == pytest.approx(0.02)


def test_vesicle_approaching_the_wall_stops_at_min_gap(tmp_path):
    """A prolate vesicle (v = 0.9, semi-axes 1.57 x 0.80 x 0.80) released with its long axis
    along the flow 0.15 above the wall: the shear tilts it, its lower tip moves toward the wall
    and the run stops with reason "gap" once the gap falls below min_gap = 0.1."""
    from vesifem.geometry import spheroid_for_reduced_volume
    from vesifem.io import read_mesh

    a = spheroid_for_reduced_volume(0.9, "prolate")[0]
    s = write_scene(tmp_path / "s.toml", kind="prolate", v=0.9, wall="true", height=a + 0.15,
                    dt=0.05, end=4.0, every=0.1, ckpt=1.0, min_gap=0.1)
    out = tmp_path / "o"
    r = cli("run", s, "--out", out, "--quiet")
    sm = assert_fault(r, out, "gap")
    d = read_diagnostics(out / "diagnostics.csv")
    assert sm["error"]["t"] > 0.5 and len(d["t"]) >= 5  # it ran, then approached
    assert np.all(np.diff(d["theta"]) > 0)  # tilting into the flow
    final, _ = read_mesh(out / "final.vtu")  # the last accepted shape, before the fault
    gap = float(np.asarray(final.points)[:, 1].min())
    assert 0.1 <= gap < 0.12  # released at ≈ 0.15; stopped one step before crossing 0.1


def test_a_signal_inside_a_compiled_callback_is_still_an_interruption():
    """SIGTERM while numba unpickles a cached kernel arrives as numba's SystemError raised
    from our Interrupted (seen under load): it is the fault "interrupted", not a traceback."""
    from vesifem.dynamics.monitor import Interrupted, as_fault

    try:
        try:
            raise Interrupted("signal 15")
        except Interrupted as inner:
            raise SystemError("returned a result with an exception set") from inner
    except SystemError as exc:
        fault = as_fault(exc, 1.5)
    assert fault is not None and fault.reason == "interrupted" and fault.t == 1.5
    assert as_fault(SystemError("unrelated"), 0.0) is None  # a real bug still propagates


def test_sigterm_interrupts_and_resume_finishes_identically(tmp_path):
    s = write_scene(tmp_path / "s.toml", end=2.0, every=0.1, ckpt=0.2)
    ref = tmp_path / "ref"
    assert cli("run", s, "--out", ref, "--quiet").returncode == 0
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "vesifem.cli.main", "run", str(s), "--out",
                          str(out), "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline:
        if (out / "diagnostics.csv").exists() and \
                len((out / "diagnostics.csv").read_text().splitlines()) > 6:
            break
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 1 and "[interrupted]" in err, err
    sm = summary(out)
    assert sm["status"] == "interrupted" and sm["error"]["reason"] == "interrupted"
    assert 0 < sm["steps"] < 100
    r = cli("run", "--resume", out, "--quiet")
    assert r.returncode == 0, r.stderr
    assert np.array_equal(load_checkpoint(out / "checkpoint.npz")[0].points,
                          load_checkpoint(ref / "checkpoint.npz")[0].points)
    d1, d2 = read_diagnostics(ref / "diagnostics.csv"), read_diagnostics(out / "diagnostics.csv")
    assert np.array_equal(d1["step"], d2["step"]) and np.array_equal(d1["beta"], d2["beta"])


def test_resume_with_a_later_end_equals_a_straight_run(tmp_path):
    """Run to 0.1 (not a checkpoint step), extend to 0.2 with --resume --end: identical to a
    straight run to 0.2 (points bitwise, every diagnostics row)."""
    s = write_scene(tmp_path / "s.toml", end=0.1, every=0.04, ckpt=0.08)
    straight = write_scene(tmp_path / "t.toml", end=0.2, every=0.04, ckpt=0.08)
    assert cli("run", straight, "--out", tmp_path / "ref", "--quiet").returncode == 0
    out = tmp_path / "o"
    assert cli("run", s, "--out", out, "--quiet").returncode == 0
    d = read_diagnostics(out / "diagnostics.csv")
    assert d["step"][-1] == 5  # the off-cadence row at the first end
    r = cli("run", "--resume", out, "--end", 0.2, "--quiet")
    assert r.returncode == 0, r.stderr
    d1, d2 = read_diagnostics(tmp_path / "ref" / "diagnostics.csv"), \
        read_diagnostics(out / "diagnostics.csv")
    assert np.array_equal(d1["step"], d2["step"]) and np.array_equal(d1["beta"], d2["beta"])
    assert np.array_equal(d1["area"], d2["area"])
    assert summary(out)["t_final"] == pytest.approx(0.2)


def test_resume_of_a_file_scene(tmp_path):
    """A kind = "file" scene (the final.vtu of an earlier run) resumes bitwise too."""
    first = write_scene(tmp_path / "a.toml", end=0.04)
    assert cli("run", first, "--out", tmp_path / "a", "--quiet").returncode == 0
    s = write_scene(tmp_path / "f.toml", kind="file", file=str(tmp_path / "a" / "final.vtu"),
                    end=0.16, every=0.04, ckpt=0.08)
    assert cli("run", s, "--out", tmp_path / "ref", "--quiet").returncode == 0
    r = cli("run", s, "--out", tmp_path / "o", "--quiet", runner="KeyboardInterrupt@6")
    assert_fault(r, tmp_path / "o", "interrupted", status="interrupted")
    assert cli("run", "--resume", tmp_path / "o", "--quiet").returncode == 0
    assert np.array_equal(load_checkpoint(tmp_path / "o" / "checkpoint.npz")[0].points,
                          load_checkpoint(tmp_path / "ref" / "checkpoint.npz")[0].points)


def test_progress_and_provenance_for_a_log_file(tmp_path):
    """stdout/stderr are pipes here: plain progress lines (at most one per tenth of the run),
    no tqdm redraws; summary.json says which code, command and threads made the run."""
    s = write_scene(tmp_path / "s.toml", end=0.4, every=0.04, ckpt=0.2)
    r = cli("run", s, "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert 5 <= len(lines) <= 11 and "\r" not in r.stderr
    assert all(ln.startswith("rel: step ") for ln in lines), lines
    prov = summary(tmp_path / "o")["provenance"]
    assert str(s) in prov["command"]
    assert prov["threads"]["numba"] >= 1 and prov["bem_options"]["n_duffy"] > 0
    # (None: the element's own radius, BemSurface.near_ratio / far_ratio)
    assert prov["bem_options"]["far_ratio"] is None and prov["bem_options"]["near_ratio"] is None
    assert prov["git_commit"] is None or len(prov["git_commit"].split("+")[0]) == 40
