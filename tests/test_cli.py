"""The command line: exit codes and outputs."""

import subprocess
import sys

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]

SMALL = """
name = "cli"
[shape]
kind = "oblate"
reduced_volume = 0.75
level = 2
[model]
operator = "fem-p1-lumped"
wall = {wall}
height = {height}
ca = 1.0
[time]
integrator = "semi-implicit"
dt = 0.02
end = 0.06
[output]
every = 0.02
checkpoint_every = 0.04
plots = false
"""


def cli(*args):
    return subprocess.run([sys.executable, "-m", "vesifem.cli.main", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)


def test_run_plot_and_resume(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text(SMALL.format(wall="true", height=1.5))
    out = tmp_path / "out"
    r = cli("run", str(scene), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "completed" in r.stdout and (out / "diagnostics.csv").exists()
    r = cli("plot", str(out))
    assert r.returncode == 0 and (out / "beta.png").exists()
    r = cli("plot", str(out), "--snapshots", "0,0.04")
    assert r.returncode == 0, r.stderr
    assert (out / "snapshots.png").read_bytes()[:4] == b"\x89PNG"
    r = cli("plot", str(out), "--snapshots", "0,x")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    r = cli("run", "--resume", str(out), "--quiet")  # already at the end: nothing to do
    assert r.returncode == 0, r.stderr


def test_exit_codes_for_bad_scene_and_fault(tmp_path):
    """2: bad input, 1: a fault mid-run (here the gap to the wall: min_gap above the start's
    gap is refused up front, so a fault needs an approach; see test_reliability)."""
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.format(wall="true", height=1.5).replace("0.75", "1.5"))
    r = cli("run", str(bad), "--out", str(tmp_path / "o1"), "--quiet")
    assert r.returncode == 2 and "reduced_volume" in r.stderr
    low = tmp_path / "low.toml"
    low.write_text(SMALL.format(wall="true", height=1.5) + "[stop]\nmax_velocity = 1e-6\n")
    r = cli("run", str(low), "--out", str(tmp_path / "o2"), "--quiet")
    assert r.returncode == 1 and "[blow-up]" in r.stderr
