"""Command line: ``vesifem run SCENE.toml [--out DIR] [--end T]``, ``vesifem run --resume DIR
[--end T]``, ``vesifem plot DIR``, ``vesifem demo``, ``vesifem sweep SWEEP.toml --out DIR
[--scheduler ADDRESS]``, ``vesifem analyze DIR``, ``vesifem collect DIR``.

Exit codes: 0 completed; 1 a fault stopped the run (its reason in summary.json, the last
checkpoint kept; also SIGINT/SIGTERM, status "interrupted"); 2 bad input, refused with one
line before any heavy work.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

DEFAULT_DEMO = Path(__file__).resolve().parents[2] / "demos" / "scenes" / "demo.toml"


def _load_scene(args):
    """(scene, out, resume) from the command line; SceneError for anything wrong."""
    from vesifem.dynamics.run import check_resume
    from vesifem.dynamics.scene import Scene, SceneError

    if args.resume:
        out = Path(args.resume)
        if not (out / "scene.toml").is_file():
            raise SceneError(f"{out} is not a run directory (no scene.toml)")
        given = Scene.from_toml(args.scene) if args.scene is not None else None
        scene = check_resume(given, out)
        if args.end is not None:
            scene = scene.with_end(args.end)
        return scene, out, True
    if args.scene is None:
        raise SceneError("a SCENE.toml (or --resume DIR) is required")
    scene = Scene.from_toml(args.scene)
    if args.end is not None:
        scene = scene.with_end(args.end)
    return scene, (Path(args.out) if args.out else Path("runs") / scene.name), False


def _run(args) -> int:
    """Exit 0: completed; 1: a fault stopped the run (outputs and checkpoint kept); 2: bad
    input (scene, mesh file, memory), refused before any heavy work."""
    from vesifem.dynamics.run import SimulationError, run
    from vesifem.dynamics.scene import SceneError
    from vesifem.geometry.mesh import MeshError

    try:
        scene, out, resume = _load_scene(args)
        res = run(scene, out=out, resume=resume, progress=not args.quiet)
    except SceneError as exc:
        print(f"vesifem: invalid scene: {exc}", file=sys.stderr)
        return 2
    except MeshError as exc:
        print(f"vesifem: invalid mesh: {exc}", file=sys.stderr)
        return 2
    except SimulationError as exc:
        print(f"vesifem: the run stopped: {exc} [{exc.reason}]; outputs and the last "
              f"checkpoint are in {out}", file=sys.stderr)
        return 1
    s = res.summary
    tt = s.get("transition_time")
    print(f"vesifem: {scene.name} completed: {s['steps']} steps to {s['time_unit']} = "
          f"{s['t_final']:.4g} in {s['wall_seconds']:.1f} s; outputs in {out}")
    d = res.diagnostics
    if len(d.get("t", [])):
        print(f"  final: beta = {d['beta'][-1]:+.4f}, h = {d['height'][-1]:.4f}, "
              f"theta = {d['theta'][-1]:+.4f}, D_xy = {d['taylor_dxy'][-1]:.4f}, "
              f"area drift = {d['area_drift'][-1]:+.2e}, volume drift = "
              f"{d['volume_drift'][-1]:+.2e}")
    print(f"  transition time (beta crosses 0): {tt if tt is None else f'{tt:.4g}'}")
    return 0


def _plot(args) -> int:
    from vesifem.dynamics.run import read_diagnostics
    from vesifem.dynamics.scene import Scene
    from vesifem.io.plots import plot_diagnostics, plot_snapshots

    out = Path(args.dir)
    if not (out / "diagnostics.csv").is_file():
        print(f"vesifem: {out} is not a run directory (no diagnostics.csv)", file=sys.stderr)
        return 2
    times = None
    if args.snapshots is not None:
        try:
            times = [float(x) for x in args.snapshots.split(",") if x.strip()]
        except ValueError:
            print(f"vesifem: --snapshots wants comma-separated times, got {args.snapshots!r}",
                  file=sys.stderr)
            return 2
        if not times:
            print("vesifem: --snapshots needs at least one time", file=sys.stderr)
            return 2
    diag = read_diagnostics(out / "diagnostics.csv")
    label = Scene.from_toml(out / "scene.toml").time_label if (out / "scene.toml").exists() \
        else "t"
    if times is not None:
        try:
            print(plot_snapshots(out, times, time_label=label))
        except FileNotFoundError as exc:
            print(f"vesifem: {exc}", file=sys.stderr)
            return 2
        return 0
    for p in plot_diagnostics(diag, out, label):
        print(p)
    return 0


def _sweep(args) -> int:
    """Exit 0: every case finished (completed or recorded as failed); 2: bad sweep file."""
    import distributed  # noqa: F401  (configures its loggers on import: quiet them after)

    from vesifem.sweep.driver import run_sweep
    from vesifem.sweep.spec import SweepError, SweepSpec

    if not args.verbose:
        logging.getLogger("distributed").setLevel(logging.WARNING)

    try:
        spec = SweepSpec.from_toml(args.sweep, _assignments(args.set or []))
        if args.workers is not None:
            if args.workers < 1:
                raise SweepError(f"--workers must be >= 1, got {args.workers}")
            from dataclasses import replace

            spec = replace(spec, cluster=replace(spec.cluster, workers=args.workers))
        out = Path(args.out)
        rows = run_sweep(spec, out, scheduler=args.scheduler, progress=not args.quiet)
    except SweepError as exc:
        print(f"vesifem: invalid sweep: {exc}", file=sys.stderr)
        return 2
    failed = sum(r["status"] != "completed" for r in rows)
    print(f"vesifem: sweep {spec.name}: {len(rows)} cases, {failed} failed; table in "
          f"{out / 'results.csv'}")
    return 0


def _assignments(items: list[str]) -> dict:
    """{"section.key": value} from KEY=VALUE strings (values read as TOML, else as text)."""
    import tomllib

    from vesifem.sweep.spec import SweepError

    out = {}
    for item in items:
        key, eq, text = item.partition("=")
        if not eq:
            raise SweepError(f"--set {item!r}: expected section.key=value")
        try:
            out[key.strip()] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = text
    return out


def _analyze(args) -> int:
    from vesifem.sweep.analysis import AnalysisError, analyze

    try:
        written = analyze([Path(d) for d in args.dir], Path(args.out) if args.out else None,
                          pool=args.pool)
    except AnalysisError as exc:
        print(f"vesifem: cannot analyze {' '.join(args.dir)}: {exc}", file=sys.stderr)
        return 2
    for p in written:
        print(p)
    return 0


def _collect(args) -> int:
    from vesifem.sweep.analysis import AnalysisError, collect

    try:
        print(collect(Path(args.dir), Path(args.out) if args.out else None))
    except AnalysisError as exc:
        print(f"vesifem: cannot collect {args.dir}: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="vesifem", description="3D vesicles in Stokes flow")
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a scene")
    r.add_argument("scene", nargs="?", help="scene TOML file")
    r.add_argument("--out", help="output directory (default runs/<scene name>)")
    r.add_argument("--resume", help="continue the run in this directory from its checkpoint")
    r.add_argument("--end", type=float, help="end time (reported units); with --resume, "
                   "extends a finished run")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    p = sub.add_parser("plot", help="(re)make the PNG plots of a run directory")
    p.add_argument("dir")
    p.add_argument("--snapshots", help="comma-separated times: cross-sections of the shape "
                   "in the Z-Y, X-Z and X-Y planes at those times (snapshots.png)")
    d = sub.add_parser("demo", help="run the default demo scene (demos/scenes/demo.toml)")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--quiet", action="store_true")
    sw = sub.add_parser("sweep", help="run a family of scenes on Dask (resumable)")
    sw.add_argument("sweep", help="sweep TOML file")
    sw.add_argument("--out", required=True, help="sweep directory (re-run to continue)")
    sw.add_argument("--scheduler", help="address of an existing Dask scheduler (default: a "
                    "LocalCluster as [cluster] says)")
    sw.add_argument("--workers", type=int, help="LocalCluster worker processes (overrides "
                    "[cluster] workers)")
    sw.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                    help="change a key of the base scene, replace a grid axis, keep the "
                    "[[grid.points]] with the given values, or set a [bisect]/[relax]/"
                    "[cluster] key (repeatable), e.g. shape.level=2, "
                    "shape.reduced_volume=[0.63,0.648]")
    sw.add_argument("--quiet", action="store_true")
    an = sub.add_parser("analyze", help="fits, tables and figures of sweep directories")
    an.add_argument("dir", nargs="+", help="sweep directory; several are pooled, each "
                    "grid point fitted on its own")
    an.add_argument("--out", help="where to write (default DIR/analysis; required for "
                    "several)")
    an.add_argument("--pool", action="store_true", help="fit the same grid point of several "
                    "directories together (one sweep run in parts)")
    co = sub.add_parser("collect", help="every analysed threshold (ca_c.csv) below a "
                        "directory in one table, beside the paper's values")
    co.add_argument("dir", help="directory of analyses (e.g. results/paper)")
    co.add_argument("--out", help="table to write (default DIR/ca_c_all.csv)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("ffcx", "UFL", "root", "numba", "distributed"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    if args.cmd == "run":
        return _run(args)
    if args.cmd == "plot":
        return _plot(args)
    if args.cmd == "sweep":
        return _sweep(args)
    if args.cmd == "analyze":
        return _analyze(args)
    if args.cmd == "collect":
        return _collect(args)
    args.scene, args.resume, args.end = str(DEFAULT_DEMO), None, None
    return _run(args)


if __name__ == "__main__":
    sys.exit(main())
