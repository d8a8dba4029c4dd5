"""Sweeps: bisection and saddle-node fits on synthetic data, sweep files, and the quick sweep
on a real LocalCluster of 2 workers (resume, skip, failure)."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vesifem.sweep.analysis import analyze, fit_saddle_node
from vesifem.sweep.bisect import max_cases, next_values
from vesifem.sweep.spec import SweepError, SweepSpec

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "demos" / "sweeps" / "quick.toml"


# -- bisection -------------------------------------------------------------------------------

def _bisect(threshold: float, low: float, high: float, width: float, log: bool = False,
            parallel: int = 1, fails_below: float = 0.0):
    results: dict[float, bool | None] = {}
    for _ in range(100):
        br = next_values(results, low, high, width, log, parallel)
        if br.status != "running":
            return br, len(results)
        for v in br.pending:
            results[v] = None if v < fails_below else v > threshold
    raise AssertionError("the bisection did not end")


@pytest.mark.parametrize("threshold", [0.1234, 0.537, 1.999])
def test_bisection_brackets_a_known_threshold(threshold):
    br, n = _bisect(threshold, 0.05, 2.0, 0.01)
    assert br.status == "converged"
    assert br.low < threshold < br.high and br.high - br.low <= 0.01
    assert n <= max_cases(0.05, 2.0, 0.01)


@pytest.mark.parametrize("parallel", [1, 2, 3])
def test_geometric_bisection_has_a_relative_width(parallel):
    for threshold in (0.03, 0.07, 0.52, 1.7):
        br, n = _bisect(threshold, 0.02, 2.0, 0.05, log=True, parallel=parallel)
        assert br.status == "converged" and br.low < threshold < br.high
        assert br.high / br.low <= 1.05 * (1 + 1e-12)
        assert n <= max_cases(0.02, 2.0, 0.05, log=True, parallel=parallel)


@pytest.mark.parametrize("parallel", [1, 2])
def test_bisection_moves_up_from_a_failed_lower_end(parallel):
    """Cases below 0.06 fail (a vesicle tumbling into the wall at small Ca): the threshold
    above them is still bracketed; failures up to the threshold itself end as "failed" with
    the bracket (highest failure, lowest value above)."""
    for threshold in (0.07, 0.52):
        br, _ = _bisect(threshold, 0.02, 2.0, 0.05, log=True, parallel=parallel,
                        fails_below=0.06)
        assert br.status == "converged" and br.low < threshold < br.high, (threshold, br)
        assert br.high / br.low <= 1.05 * (1 + 1e-12)
    br, _ = _bisect(0.3, 0.02, 2.0, 0.05, log=True, parallel=parallel, fails_below=0.5)
    assert br.status == "failed" and br.low < 0.5 <= br.high
    assert br.high / br.low <= 1.05 * (1 + 1e-12)


def test_bisection_reports_out_of_range_failed_and_non_monotone():
    assert next_values({}, 0.1, 1.0, 0.1).pending == (0.1, 1.0)
    assert next_values({0.1: True, 1.0: True}, 0.1, 1.0, 0.1).status == "below_range"
    assert next_values({0.1: False, 1.0: False}, 0.1, 1.0, 0.1).status == "above_range"
    assert next_values({0.1: True, 1.0: None}, 0.1, 1.0, 0.1).status == "failed"
    assert next_values({0.1: None, 1.0: True}, 0.1, 1.0, 0.1).pending == (0.55,)
    assert next_values({0.1: False, 1.0: True, 0.55: None}, 0.1, 1.0, 0.1).status == "failed"
    assert next_values({0.1: False, 1.0: True, 0.3: True, 0.6: False}, 0.1, 1.0,
                       0.01).status == "non_monotone"


def test_a_case_that_failed_after_its_transition_has_transitioned():
    """The transition criterion: a completed case answers by its t_tr; a failed case whose
    β crossed 0 before the fault has transitioned (the 2562-node case at v = 0.725, Ca =
    0.0624 crossed at γ̇t 4.52 and fell below the 5° angle floor at 4.88); a failed case
    without a crossing gives no answer."""
    from vesifem.sweep.bisect import transitioned

    assert transitioned({"status": "completed", "t_tr": 4.5}) is True
    assert transitioned({"status": "completed", "t_tr": ""}) is False
    assert transitioned({"status": "completed", "t_tr": None}) is False
    assert transitioned({"status": "failed", "t_tr": "4.52"}) is True
    assert transitioned({"status": "failed", "t_tr": ""}) is None
    assert transitioned({"status": "failed", "t_tr": math.nan}) is None


# -- saddle-node fit -------------------------------------------------------------------------

def _synthetic(seed: int, noise: float, ca_c=0.5, A=2.0, t_inf=3.0, p=0.5):
    ca = np.array([0.52, 0.54, 0.57, 0.62, 0.7, 0.85, 1.1, 1.5, 2.0, 3.0])
    t = A * (ca - ca_c) ** (-p) + t_inf
    return ca, t * (1 + noise * np.random.default_rng(seed).standard_normal(ca.size))


def test_saddle_node_fit_recovers_the_threshold_and_its_interval_covers():
    """Exact data: Ca_c to the profile grid's resolution. Noisy data (2 % relative): the
    95 % profile interval covers the true Ca_c in at least 80 % of 40 samples (binomial:
    P(coverage < 80 % | 95 %) ≈ 1e-3) and the estimate is within 0.02."""
    ca, t = _synthetic(0, 0.0)
    f = fit_saddle_node(ca, t)
    assert abs(f.ca_c - 0.5) < 1e-3 and abs(f.amplitude - 2.0) < 1e-2
    assert abs(f.t_inf - 3.0) < 2e-2 and abs(f.exponent - 0.5) <= 0.01
    covered = 0
    for seed in range(40):
        ca, t = _synthetic(seed, 0.02)
        f = fit_saddle_node(ca[:9] if seed % 2 else ca, t[:9] if seed % 2 else t,
                            free_exponent=False)
        assert abs(f.ca_c - 0.5) < 0.02
        covered += bool(f.ca_c_low <= 0.5 <= f.ca_c_high)
    assert covered >= 32


def test_free_exponent_fit_finds_the_saddle_node_exponent():
    """The free-exponent fit of noisy saddle-node data lies in [0.4, 0.6] (the issue's
    target band) and its interval contains 1/2; data with p = 1 are told apart."""
    for seed in (1, 2, 3):
        f = fit_saddle_node(*_synthetic(seed, 0.01))
        assert 0.4 <= f.exponent <= 0.6
        assert f.exponent_low <= 0.5 <= f.exponent_high
    g = fit_saddle_node(*_synthetic(4, 0.01, p=1.0))
    assert g.exponent_low > 0.6


def test_fit_needs_four_points():
    from vesifem.sweep.analysis import AnalysisError

    with pytest.raises(AnalysisError, match=">= 4"):
        fit_saddle_node([1.0, 2.0, 3.0], [5.0, 4.0, 3.5])


# -- sweep files -----------------------------------------------------------------------------

def test_sweep_file_expands_points_and_axes(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[base.shape]\nlevel = 2\n[grid]\n"model.ca" = [0.5, 1.0]\n'
                 '[[grid.points]]\n"shape.reduced_volume" = 0.6\n"model.wall" = true\n'
                 '[[grid.points]]\n"shape.reduced_volume" = 0.7\n"model.wall" = false\n')
    s = SweepSpec.from_toml(p)
    assert len(s.points()) == 4
    assert s.points()[3] == {"shape.reduced_volume": 0.7, "model.wall": False,
                             "model.ca": 1.0}
    sc = s.scene(s.points()[3])
    assert sc.model.ca == 1.0 and sc.shape.reduced_volume == 0.7 and not sc.model.wall
    s2 = SweepSpec.from_toml(p, {"model.ca": 2.0, "shape.level": 3})  # --set: axis, base
    assert [pt["model.ca"] for pt in s2.points()] == [2.0, 2.0]
    assert s2.scene(s2.points()[0]).shape.level == 3
    with pytest.raises(SweepError, match="no \\[bisect\\]"):
        SweepSpec.from_toml(p, {"bisect.low": 0.1})
    s3 = SweepSpec.from_toml(p, {"shape.reduced_volume": [0.7]})  # --set: a point's key
    assert [pt["shape.reduced_volume"] for pt in s3.points()] == [0.7, 0.7]
    with pytest.raises(SweepError, match=r"no \[\[grid\.points\]\] has"):
        SweepSpec.from_toml(p, {"shape.reduced_volume": 0.65})
    q = SweepSpec.from_toml(QUICK, {"bisect.low": 0.1, "cluster.workers": 1})
    assert q.bisect.low == 0.1 and q.cluster.workers == 1


def test_shared_relaxation_keeps_the_structured_mesh():
    from vesifem.sweep.cases import relax_scene_dict

    spec = SweepSpec.from_toml(ROOT / "demos" / "sweeps" / "paper.toml")
    case = spec.scene_dict(spec.points()[0], 0.5)
    assert case["model"]["flip_angle"] > 0
    r = relax_scene_dict(case, {"dt": 0.02, "max_time": 1.0, "energy_rate": 1e-3,
                                "every": 0.1})
    assert r["model"]["flip_angle"] == 0.0 and r["model"]["ca"] == 0.0


@pytest.mark.parametrize("path", sorted((ROOT / "demos" / "sweeps").glob("*.toml")),
                         ids=lambda p: p.name)
def test_shipped_sweep_files_are_valid(path):
    spec = SweepSpec.from_toml(path)  # builds and validates every case's scene
    assert spec.points()


@pytest.mark.parametrize("text, message", [
    ('[grid]\n"model.cax" = [1.0]\n', "not a scene key"),
    ('[grid]\n"model.ca" = [-1.0]\n', "ca"),
    ('[bisect]\nkey = "model.ca"\nlow = 2.0\nhigh = 1.0\nwidth = 0.1\n', "low < high"),
    ('[bisect]\nkey = "model.ca"\nlow = 0.0\nhigh = 1.0\nwidth = 0.1\nlog = true\n', "low > 0"),
    ('[bisect]\nkey = "model.wall"\nlow = 0.0\nhigh = 1.0\nwidth = 0.1\n', "number-valued"),
    ('[bisect]\nkey = "model.ca"\nlow = 0.1\nhigh = 1.0\n', "needs ['width']"),
    ('[relax]\nenergy_rate = 0.0\n', "energy_rate"),
    ('[cluster]\nworkers = 0\n', "workers"),
    ('[gird]\n', "unknown sweep section"),
])
def test_bad_sweep_files_are_refused_with_one_line(tmp_path, text, message, capsys):
    from vesifem.cli.main import main

    p = tmp_path / "bad.toml"
    p.write_text("[base.shape]\nlevel = 2\n" + text)
    with pytest.raises(SweepError, match=message.replace("[", r"\[").replace("]", r"\]")):
        SweepSpec.from_toml(p)
    assert main(["sweep", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vesifem: invalid sweep:")
    assert not (tmp_path / "o").exists()


# -- the quick sweep on a LocalCluster --------------------------------------------------------

def _table(path: Path) -> list[dict]:
    from vesifem.io.tables import read_csv

    rows = read_csv(path)
    for r in rows:
        r.pop("seconds")
    return rows


@pytest.fixture(scope="module")
def quick_sweep(tmp_path_factory):
    from vesifem.sweep.driver import THREAD_VARIABLES, run_sweep

    out = tmp_path_factory.mktemp("quick")
    spec = SweepSpec.from_toml(QUICK)
    before = {v: os.environ.get(v) for v in THREAD_VARIABLES}
    run_sweep(spec, out, progress=False)
    # the workers' thread counts must not leak into this process (numba rereads them at
    # every compilation and refuses a change once its threads run)
    assert {v: os.environ.get(v) for v in THREAD_VARIABLES} == before
    return spec, out


def test_quick_sweep_brackets_its_threshold_with_shared_shapes(quick_sweep):
    from vesifem.io.tables import read_csv

    spec, out = quick_sweep
    rows = read_csv(out / "results.csv")
    assert rows and all(r["status"] == "completed" for r in rows)
    assert all(r["nodes"] == "162" for r in rows)
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert len(set(header)) == len(header)  # one column per quantity
    assert all(float(r["h0"]) == 1.1 and float(r["height"]) > 0.5 for r in rows)
    (br,) = read_csv(out / "brackets.csv")
    assert br["status"] == "converged"
    lo, hi = float(br["low"]), float(br["high"])
    assert hi / lo - 1 <= spec.bisect.width * (1 + 1e-9) or hi - lo <= spec.bisect.width
    # the bracket is consistent with every case: transitions above it, none below
    for r in rows:
        ca, moved = float(r["ca"]), r["t_tr"] != ""
        if ca >= hi:
            assert moved, r["case"]
        if ca <= lo:
            assert not moved, r["case"]
    shapes = list((out / "shapes").iterdir())
    assert len(shapes) == 1  # one relaxation for all Ca
    info = json.loads((shapes[0] / "shape.json").read_text())
    assert info["converged"] and all(float(r["energy_8pi"]) == info["energy_8pi"] for r in rows)
    # each case started from the shared shape, with the relaxed v
    for r in rows:
        assert abs(float(r["reduced_volume_final"]) - 0.70) < 2e-3
    # [stop] after_transition = 1: a case ends at the first output time 1 after t_tr
    every = 0.5
    for r in rows:
        if r["t_tr"] != "":
            end = min(float(r["horizon"]), float(r["t_tr"]) + 1.0)
            assert end - 1e-9 <= float(r["t_final"]) < end + every, r["case"]


def test_rerunning_a_finished_sweep_runs_nothing(quick_sweep):
    from vesifem.sweep.driver import run_sweep

    spec, out = quick_sweep
    before = (out / "results.csv").read_text()
    stamps = {p: p.stat().st_mtime_ns for p in (out / "cases").glob("*/summary.json")}
    # a sweep stored before a scene key existed (here: flip_angle) is the same sweep
    stored = json.loads((out / "sweep.json").read_text())
    del stored["base"]["model"]["flip_angle"]
    (out / "sweep.json").write_text(json.dumps(stored))
    run_sweep(spec, out, progress=False)
    assert (out / "results.csv").read_text() == before
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert "flip_angle" in json.loads((out / "sweep.json").read_text())["base"]["model"]
    # so is the sweep on another number of workers
    stored = json.loads((out / "sweep.json").read_text())
    stored["cluster"]["workers"] += 3
    (out / "sweep.json").write_text(json.dumps(stored))
    run_sweep(spec, out, progress=False)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    # a different value is another sweep
    stored["base"]["model"]["flip_angle"] = 25.0
    (out / "sweep.json").write_text(json.dumps(stored))
    with pytest.raises(SweepError, match="another sweep"):
        run_sweep(spec, out, progress=False)
    (out / "sweep.json").write_text(json.dumps(spec.to_dict(), sort_keys=True, default=list))


def test_a_restarted_sweep_reads_its_finished_cases_back_first(quick_sweep, tmp_path):
    """Finished cases are read back by the driver itself, before any case is submitted, so
    that a restarted sweep's table holds them from its start (not when a worker gets to
    them): the finished quick sweep (a bisection) needs no worker at all and gives the same
    table; with one case unfinished, that case is the one to run, the others are read."""
    from vesifem.io.tables import read_csv
    from vesifem.sweep.driver import SweepRun

    spec, out = quick_sweep
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    table = read_csv(copy / "results.csv")
    (copy / "results.csv").unlink()
    sr = SweepRun(spec, copy)
    assert [sr.ready(g) for g in sr.groups] == [([], len(table))]
    assert read_csv(copy / "results.csv") == table
    last = sorted((copy / "cases").iterdir())[-1]
    (last / "summary.json").unlink()
    sr = SweepRun(spec, copy)
    (to_run, n_read), = [sr.ready(g) for g in sr.groups]
    assert len(to_run) == 1 and sr.case_dir(sr.groups[0], to_run[0]) == last
    assert 1 <= n_read < len(table)


def test_interrupted_sweep_resumes_to_the_same_table(quick_sweep, tmp_path):
    """A case left mid-run (checkpoint, summary "interrupted") is resumed, not restarted,
    and ends with the same row as in the uninterrupted sweep (one case of it: Ca = 2, left
    after its transition at γ̇t ≈ 3.7 and before its after_transition stop at 5)."""
    from vesifem.dynamics.scene import Scene
    from vesifem.io.tables import read_csv
    from vesifem.sweep import cases
    from vesifem.sweep.driver import THREAD_VARIABLES, SweepRun, run_sweep

    full, done = quick_sweep
    spec = replace(full, bisect=None, grid=(*full.grid, ("model.ca", (2.0,))))
    out = tmp_path / "again"
    shutil.copytree(done / "shapes", out / "shapes")
    sr = SweepRun(spec, out)
    g = sr.groups[0]
    d = sr.case_dir(g, None)
    shape = json.loads(next((out / "shapes").glob("*/shape.json")).read_text())
    shape["file"] = str(next((out / "shapes").glob("*/final.vtu")))
    scene = Scene.from_dict(cases.with_shape(spec.scene_dict(g.point), shape),
                            name=d.name, base_dir=spec.base_dir)
    d.mkdir(parents=True)
    (d / "partial.toml").write_text(scene.to_toml())
    # the first 40 steps in a process with the workers' thread counts (bitwise resumable)
    env = dict(os.environ, **{v: "1" for v in THREAD_VARIABLES})
    code = ("import sys; from vesifem.dynamics.run import run; "
            "from vesifem.dynamics.scene import Scene; "
            "run(Scene.from_toml(sys.argv[1]), out=sys.argv[2], progress=False, max_steps=40)")
    subprocess.run([sys.executable, "-c", code, str(d / "partial.toml"), str(d)], env=env,
                   check=True)
    s = json.loads((d / "summary.json").read_text())
    s["status"] = "interrupted"
    (d / "summary.json").write_text(json.dumps(s))
    run_sweep(spec, out, progress=False)
    summ = json.loads((d / "summary.json").read_text())
    assert summ.get("resumed_from_step", 0) == 40
    assert summ["stopped_by"] == "after-transition"
    assert summ["wall_seconds_total"] > summ["wall_seconds"]  # both processes counted
    (row,) = _table(out / "results.csv")
    (ref,) = [r for r in _table(done / "results.csv") if float(r["ca"]) == 2.0]
    for r in (row, ref):
        for k in ("case", "group"):
            r.pop(k)
    assert row == ref
    assert read_csv(out / "results.csv")[0]["status"] == "completed"


def test_failed_case_is_recorded_and_not_retried(tmp_path):
    from vesifem.io.tables import read_csv
    from vesifem.sweep.driver import run_sweep

    p = tmp_path / "fail.toml"
    assert "[base.stop]\n" in QUICK.read_text()
    p.write_text(QUICK.read_text().replace("[base.stop]\n", "[base.stop]\nmax_velocity = 1e-6\n")
                 .replace('scene = "../scenes/wall_shear.toml"',
                          f'scene = "{ROOT / "demos" / "scenes" / "wall_shear.toml"}"'))
    spec = SweepSpec.from_toml(p)
    spec = replace(spec, bisect=None, grid=(("model.ca", (2.0,)), *spec.grid))
    out = tmp_path / "o"
    run_sweep(spec, out, progress=False)
    (row,) = read_csv(out / "results.csv")
    # the shared relaxation blew up first: the case is failed with that reason
    assert row["status"] == "failed" and "velocity" in row["reason"]
    assert "relaxation" in row["reason"]
    marks = [*out.glob("shapes/*/summary.json"), *out.glob("cases/*/sweep_failure.json")]
    assert len(marks) == 2
    stamps = {p: p.stat().st_mtime_ns for p in marks}
    run_sweep(spec, out, progress=False)
    assert {p: p.stat().st_mtime_ns for p in marks} == stamps  # not retried
    assert read_csv(out / "results.csv") == [row]


def test_analyze_writes_the_threshold_table_and_figures(quick_sweep, tmp_path):
    from vesifem.io.tables import read_csv

    _, out = quick_sweep
    written = analyze(out, tmp_path / "a")
    names = {p.name for p in written}
    assert {"ca_c.csv", "comparison.md", "ttr_vs_ca.png", "phase_diagram.png"} <= names
    lift = read_csv(tmp_path / "a" / "lift.csv") if "lift.csv" in names else []
    assert len(lift) == sum(r["wall"] == "true" for r in read_csv(out / "results.csv"))
    table = read_csv(tmp_path / "a" / "ca_c.csv")
    (bis,) = [t for t in table if t["method"].startswith("bisection")]
    (fit,) = [t for t in table if t["method"].startswith("fit")]
    # the fitted threshold lies below the smallest Ca that transitioned (the law diverges
    # there) and its interval is finite
    assert float(fit["ca_c"]) < float(bis["ca_c_high"])
    assert math.isfinite(float(fit["ca_c_low"]))


def test_analyze_pools_several_sweeps_group_by_group(quick_sweep, tmp_path):
    """Several directories: each sweep's grid point is fitted on its own (the same v on two
    meshes must not be mixed), so a copy of a sweep gives the same fit twice."""
    from vesifem.cli.main import main
    from vesifem.io.tables import read_csv

    _, out = quick_sweep
    other = tmp_path / "again"
    shutil.copytree(out, other)
    analyze(out, tmp_path / "one")
    analyze([out, other], tmp_path / "both")
    one = read_csv(tmp_path / "one" / "ca_c.csv")
    both = read_csv(tmp_path / "both" / "ca_c.csv")
    assert len(both) == 2 * len(one)
    assert {t["group"].split(":")[0] for t in both} == {out.name, "again"}
    for t in one:
        twins = [b for b in both if b["group"].split(":", 1)[1] == t["group"]
                 and b["method"] == t["method"]]
        assert len(twins) == 2 and all(b["ca_c"] == t["ca_c"] for b in twins)
    assert main(["analyze", str(out), str(other)]) == 2  # several need --out


def test_a_grid_over_ca_run_in_two_parts_is_fitted_as_one(tmp_path):
    """A [grid] axis over model.ca names each case's group after its Ca (``ca=0.52``): the
    fit pools those values, and ``--pool`` pools two directories of the same sweep run in
    parts, so the split table gives the fit of the whole one (synthetic t_tr, Ca_c = 0.5);
    without ``--pool`` each part is fitted on its own."""
    from vesifem.cli.main import main
    from vesifem.io.tables import read_csv, write_csv
    from vesifem.sweep.analysis import fit_group

    assert fit_group("ca=0.52") == ""
    assert fit_group("reduced_volume=0.63_ca=0.52_wall=true") == "reduced_volume=0.63_wall=true"
    assert fit_group("reduced_volume=0.63_wall=true") == "reduced_volume=0.63_wall=true"
    assert fit_group("mesh-2562:ca=0.52") == "mesh-2562:"
    ca, t = _synthetic(0, 0.0)
    rows = [dict(case=f"ca={c:g}", group=f"ca={c:g}", reduced_volume=0.635, wall="true",
                 ca=c, status="completed", t_tr=tt, beta=0.3, nodes=642, tol=1e-3,
                 horizon=40.0)
            for c, tt in zip(ca, t, strict=True)]
    for name, part in (("whole", rows), ("part1", rows[::2]), ("part2", rows[1::2])):
        (tmp_path / name).mkdir()
        write_csv(tmp_path / name / "results.csv", part)
    assert main(["analyze", str(tmp_path / "whole"), "--out", str(tmp_path / "w")]) == 0
    assert main(["analyze", str(tmp_path / "part1"), str(tmp_path / "part2"), "--pool",
                 "--out", str(tmp_path / "p")]) == 0
    (whole,) = read_csv(tmp_path / "w" / "ca_c.csv")
    (pooled,) = read_csv(tmp_path / "p" / "ca_c.csv")
    assert abs(float(whole["ca_c"]) - 0.5) < 1e-3 and pooled["ca_c"] == whole["ca_c"]
    assert main(["analyze", str(tmp_path / "part1"), str(tmp_path / "part2"),
                 "--out", str(tmp_path / "s")]) == 0
    assert len(read_csv(tmp_path / "s" / "ca_c.csv")) == 2


def test_a_case_that_failed_after_its_transition_keeps_its_point_in_the_fit(tmp_path):
    """Synthetic t_tr (Ca_c = 0.5): the table with two of its cases marked failed after
    their transition (t_tr kept) gives the fit of the whole table; failed without a t_tr
    they drop out of it."""
    from vesifem.cli.main import main
    from vesifem.io.tables import read_csv, write_csv

    ca, t = _synthetic(0, 0.0)
    rows = [dict(case=f"ca={c:g}", group=f"ca={c:g}", reduced_volume=0.635, wall="true",
                 ca=c, status="completed", reason="", t_tr=tt, beta=0.3, nodes=642,
                 tol=1e-3, horizon=40.0) for c, tt in zip(ca, t, strict=True)]
    failed = [dict(r, status="failed", reason="mesh: below the floor") if i in (0, 3) else r
              for i, r in enumerate(rows)]
    lost = [dict(r, t_tr="") if r["status"] == "failed" else r for r in failed]
    for name, table in (("all", rows), ("failed", failed), ("lost", lost)):
        (tmp_path / name).mkdir()
        write_csv(tmp_path / name / "results.csv", table)
        assert main(["analyze", str(tmp_path / name), "--out", str(tmp_path / f"{name}-a")]) == 0
    fits = {name: read_csv(tmp_path / f"{name}-a" / "fits.csv")[0]
            for name in ("all", "failed", "lost")}
    assert fits["failed"]["ca_c"] == fits["all"]["ca_c"]
    assert int(fits["failed"]["n"]) == len(rows) and int(fits["lost"]["n"]) == len(rows) - 2


def test_bisection_rounds_do_not_depend_on_the_order_results_arrive(tmp_path):
    """A restarted sweep gets its finished cases back in any order: the rounds of a parallel
    bisection must be the same whatever the order (a round starts when the last one ends)."""
    from vesifem.sweep.driver import SweepRun

    spec = SweepSpec.from_toml(QUICK, {"bisect.parallel": 2, "bisect.width": 0.05})
    chains = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        sr = SweepRun(spec, tmp_path / f"s{seed}")
        g = sr.groups[0]
        running: list = []

        def submit(sr=sr, g=g, running=running):
            for v in sr.take_next(g):
                g.submitted.add(v)
                running.append(v)

        submit()
        while running:
            v = running.pop(int(rng.integers(len(running))))
            g.results[v] = v > 0.3
            submit()
        chains.append(sorted(g.chain))
        br = sr.bracket(g)
        assert br.status == "converged" and br.low < 0.3 < br.high
    assert all(c == chains[0] for c in chains)


def test_sweep_on_an_existing_scheduler(quick_sweep, tmp_path):
    """--scheduler ADDRESS: the cases go to a cluster the user started (here a LocalCluster
    of one worker); the finished case is read back from the directory it is copied to."""
    from distributed import LocalCluster

    from vesifem.io.tables import read_csv
    from vesifem.sweep.driver import run_sweep

    full, done = quick_sweep
    spec = replace(full, bisect=None, grid=(*full.grid, ("model.ca", (4.0,))))
    out = tmp_path / "ext"
    shutil.copytree(done / "shapes", out / "shapes")
    (ref,) = [r for r in read_csv(done / "results.csv") if float(r["ca"]) == 4.0]
    shutil.copytree(done / "cases" / ref["case"], out / "cases" / "reduced_volume=0.7_ca=4")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster:
        rows = run_sweep(spec, out, scheduler=cluster.scheduler_address, progress=False)
    assert [r["status"] for r in rows] == ["completed"]
    assert rows[0]["t_tr"] == float(ref["t_tr"])


def test_lift_readings_recover_a_known_power_law():
    """lift.csv's readings on a synthetic migration h(t) whose lift velocity is the far-field
    law u = c h^-2 (Smart & Leighton 1991): the interpolated velocity at a height and the
    fitted decay exponent recover c/h² and -2 to the interpolation error of the rows."""
    from vesifem.sweep.analysis import decay_exponent, lift_at

    c = 0.1
    t = np.linspace(0.0, 200.0, 801)
    h = np.cbrt(1.1**3 + 3 * c * t)  # dh/dt = c / h²
    u = c / h**2
    assert lift_at(h, u, 1.3) == pytest.approx(c / 1.69, rel=1e-4)
    assert math.isnan(lift_at(h, u, 10.0))
    assert decay_exponent(h, u, 1.8) == pytest.approx(-2.0, abs=1e-9)
    assert math.isnan(decay_exponent(h[:3], u[:3], 1.0))


def test_collect_puts_every_analysed_threshold_beside_the_paper(tmp_path):
    """`vesifem collect` reads each ca_c.csv below a directory into one table with its
    source and the relative deviation from the paper's value where the paper has one
    (v = 0.635 near the wall: 0.52; v = 0.70: none); a directory without any is refused
    with one line and exit 2."""
    from vesifem.cli.main import main
    from vesifem.io.tables import read_csv, write_csv

    row = {"v": 0.635, "wall": True, "group": "g", "nodes": 642, "dt_or_tol": 0.001,
           "horizon": 40.0, "ca_c": 0.546, "ca_c_low": 0.52, "ca_c_high": 0.572,
           "method": "fit"}
    (tmp_path / "a").mkdir()
    (tmp_path / "b" / "tol").mkdir(parents=True)
    write_csv(tmp_path / "a" / "ca_c.csv", [row, dict(row, v=0.7, ca_c=0.15)])
    write_csv(tmp_path / "b" / "tol" / "ca_c.csv",
              [dict(row, nodes=2562, dt_or_tol=0.00025, ca_c=0.494)])
    assert main(["collect", str(tmp_path)]) == 0
    got = read_csv(tmp_path / "ca_c_all.csv")
    assert [(r["v"], r["nodes"], r["source"]) for r in got] == [
        ("0.635", "642", "a"), ("0.635", "2562", "b/tol"), ("0.7", "642", "a")]
    assert float(got[0]["paper"]) == 0.52
    assert float(got[0]["deviation"]) == pytest.approx(0.05)
    assert float(got[0]["deviation_low"]) == pytest.approx(0.0, abs=1e-12)
    assert float(got[1]["deviation"]) == pytest.approx(-0.05)
    assert math.isnan(float(got[2]["paper"])) and math.isnan(float(got[2]["deviation"]))
    assert main(["collect", str(tmp_path / "a" / "none")]) == 2
