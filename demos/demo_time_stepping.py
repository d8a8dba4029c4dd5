# # Time stepping: order, adaptivity, and error against run time
#
# The observable is the paper's transition time t_tr (β(t_tr) = 0) of a relaxed oblate vesicle
# (v = 0.635) released at h0 = 1.1 above the wall in a shear flow of Ca = 2, and β at γ̇t = 3.
# This demo
#
# 1. runs the scene with the second-order ``semi-implicit-2`` at three fixed steps and fits
#    the temporal order of t_tr and β(3); the dt → 0 reference is the Richardson
#    extrapolation of its two finest runs (order 2),
# 2. runs the first-order ``semi-implicit`` at three steps (its order, against the same
#    reference),
# 3. runs the adaptive ``semi-implicit-2`` at several tolerances (accepted and rejected steps),
# 4. runs the explicit schemes (euler, rk2, trapezoidal) just below their stability limits
#    (demo_stability) where that is affordable,
#
# and writes the work-precision table (error of t_tr and β(3) against wall-clock seconds) as
# CSV and PNG. Every run is one row of ``time_stepping.csv``, appended as soon as it ends: an
# interrupted study re-run with the same arguments skips the rows it has.
#
# Run: `python demos/demo_time_stepping.py [--level 3] [--out DIR] [--quick]`.

# +
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from vesifem.dynamics.run import run
from vesifem.dynamics.scene import Scene
from vesifem.io.tables import read_csv, write_csv

# -

END = 7.0  # γ̇t: past the transition (t_tr ≈ 4.8)
T_BETA = 3.0

# Explicit steps below the measured stability limits (demo_stability, Ca = 2, γ̇dt; limits
# measured over 12 steps: rk2 at 0.9 x its limit drifted out of area_tol at γ̇t = 6.3, so
# half), at 162 nodes only: at 642 nodes (limits 0.00111, 0.00131, 0.000188) they would take
# about 1 h (euler), 1.5 h (rk2) and 30 h (trapezoidal) on two cores to γ̇t = 7, and the
# trapezoidal rule about 15 min even at 162 nodes (add it with --explicit-trapezoidal).
EXPLICIT = {2: {"euler": 0.0149 * 0.9, "rk2": 0.0229 * 0.5}}
TRAPEZOIDAL = {2: 0.00328 * 0.9}


def wall_shear(level: int, integrator: str, dt: float, adaptive: bool = False,
               tol: float = 1e-3, end: float = END) -> Scene:
    return Scene.from_dict({
        "shape": {"kind": "oblate", "reduced_volume": 0.635, "level": level,
                  "relax_time": 0.5, "relax_dt": 0.02},
        # the drift corrections inside the solve (area relaxation, volume constraint), not
        # as projections after each step: a projection of an O(1)-rate spatial drift is a
        # splitting, first order in dt (measured: t_tr order 0.9 with projections, 2.6
        # with the volume constraint, semi-implicit-2 at 162 nodes)
        "model": {"operator": "fem-p1-lumped", "wall": True, "height": 1.1, "ca": 2.0,
                  "area_relaxation": 10.0, "volume_constraint": True, "regularize": 2.0},
        "time": {"integrator": integrator, "dt": dt, "end": end, "adaptive": adaptive,
                 "tol": tol if adaptive else 1e-3, "dt_max": 0.25},
        "output": {"every": 0.25, "checkpoint_every": end, "plots": False, "vtu": False}},
        name=f"ts_{integrator}_{'tol' if adaptive else 'dt'}{tol if adaptive else dt}")


def one_run(level, integrator, dt, adaptive=False, tol=1e-3, end=END) -> dict:
    t0 = time.perf_counter()
    res = run(wall_shear(level, integrator, dt, adaptive, tol, end), progress=False)
    secs = time.perf_counter() - t0
    d = res.diagnostics
    ts = res.summary["time_stepping"]
    return dict(level=level, nodes=10 * 4**level + 2, integrator=integrator,
                adaptive=int(adaptive), dt=dt, tol=tol if adaptive else np.nan, seconds=secs,
                accepted=ts["accepted"], rejected=ts["rejected"],
                t_tr=res.summary["transition_time"],
                beta_at=float(np.interp(T_BETA, d["t"], d["beta"])))


def key(r) -> tuple:
    return (int(r["level"]), r["integrator"], int(r["adaptive"]), float(r["dt"]),
            float(r["tol"]) if r["adaptive"] else -1.0)


def plan(level: int, quick: bool, trapezoidal: bool = False) -> list[tuple]:
    """(integrator, dt, adaptive, tol) of every run of the study."""
    si2 = (0.2, 0.1, 0.05)
    si = (0.2, 0.1, 0.05) if quick else (0.1, 0.05, 0.025)
    tols = (1e-2, 3e-3) if quick else (1e-2, 3e-3, 1e-3, 3e-4)
    runs = [("semi-implicit-2", dt, False, np.nan) for dt in si2]
    runs += [("semi-implicit", dt, False, np.nan) for dt in si]
    runs += [("semi-implicit-2", 0.05, True, tol) for tol in tols]
    if not quick:
        runs += [(name, dt, False, np.nan) for name, dt in EXPLICIT.get(level, {}).items()]
    if trapezoidal and level in TRAPEZOIDAL:
        runs.append(("trapezoidal", TRAPEZOIDAL[level], False, np.nan))
    return runs


def fit_order(h, err) -> float:
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


def main(level=3, out=Path("demos/output/time_stepping"), quick=False, only=None,
         trapezoidal=False):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if quick:
        level = 2
    csv_path = out / "time_stepping.csv"
    rows = read_csv(csv_path) if csv_path.exists() else []
    rows = [{k: (float(v) if k not in ("integrator",) and v not in ("", "None") else
                 (None if v in ("", "None") else v)) for k, v in r.items()} for r in rows]
    done = {key(r) for r in rows}
    end = 6.0 if quick else END
    for integrator, dt, adaptive, tol in plan(level, quick, trapezoidal):
        if only and integrator not in only:
            continue
        k = (level, integrator, int(adaptive), float(dt), float(tol) if adaptive else -1.0)
        if k in done:
            continue
        r = one_run(level, integrator, dt, adaptive, tol, end)
        label = f"tol {tol:g}" if adaptive else f"dt {dt:g}"
        print(f"{integrator:16s} {label:12s} t_tr = {r['t_tr']}, "
              f"beta({T_BETA:g}) = {r['beta_at']:+.6f}, "
              f"{r['accepted']} steps (+{r['rejected']} rejected), {r['seconds']:.0f} s",
              flush=True)
        rows.append(r)
        write_csv(csv_path, rows)
    rows = [r for r in rows if int(r["level"]) == level]

    # the reference: Richardson extrapolation (order 2) of the two finest fixed SI-2 runs
    fixed2 = sorted([r for r in rows if r["integrator"] == "semi-implicit-2"
                     and not r["adaptive"]], key=lambda r: -r["dt"])
    a, b = fixed2[-2], fixed2[-1]
    ratio = a["dt"] / b["dt"]
    ref_t = b["t_tr"] + (b["t_tr"] - a["t_tr"]) / (ratio**2 - 1)
    ref_b = b["beta_at"] + (b["beta_at"] - a["beta_at"]) / (ratio**2 - 1)
    for r in rows:
        r["t_tr_error"] = abs(r["t_tr"] - ref_t) / ref_t if r["t_tr"] is not None else np.nan
        r["beta_error"] = abs(r["beta_at"] - ref_b)
    orders = {}
    for name in ("semi-implicit-2", "semi-implicit"):
        sel = sorted([r for r in rows if r["integrator"] == name and not r["adaptive"]],
                     key=lambda r: -r["dt"])
        h = [r["dt"] for r in sel]
        # order from successive differences: independent of the reference
        dtt = [abs(sel[i]["t_tr"] - sel[i + 1]["t_tr"]) for i in range(len(sel) - 1)]
        dbb = [abs(sel[i]["beta_at"] - sel[i + 1]["beta_at"]) for i in range(len(sel) - 1)]
        if len(dtt) >= 2:
            orders[name] = (fit_order(h[:-1], dtt), fit_order(h[:-1], dbb))
    print(f"\nreference (Richardson of semi-implicit-2 at γ̇dt {a['dt']:g}, {b['dt']:g}): "
          f"t_tr = {ref_t:.5f}, beta({T_BETA:g}) = {ref_b:+.6f}")
    for name, (ot, ob) in orders.items():
        print(f"fitted temporal order of {name}: t_tr {ot:.2f}, beta({T_BETA:g}) {ob:.2f}")
    print(f"\n{'integrator':16s} {'step/tol':>10s} {'steps':>6s} {'rej':>4s} {'seconds':>8s} "
          f"{'t_tr':>8s} {'rel err':>9s} {'|Δβ(3)|':>9s}")
    for r in sorted(rows, key=lambda r: r["seconds"]):
        st = f"tol {r['tol']:g}" if r["adaptive"] else f"{r['dt']:g}"
        print(f"{r['integrator']:16s} {st:>10s} {int(r['accepted']):6d} {int(r['rejected']):4d} "
              f"{r['seconds']:8.1f} {r['t_tr']:8.4f} {r['t_tr_error']:9.2e} "
              f"{r['beta_error']:9.2e}")
    write_csv(out / "work_precision.csv", rows)
    plot(rows, out, level)

    # The demo's claims, asserted: t_tr converges at second order with semi-implicit-2 (first
    # with semi-implicit), from the successive differences, and the adaptive scheme converges
    # with its tolerance. (β(3) is reported, not asserted: its differences, of order 1e-3,
    # carry the first-order splitting of the tangential mesh smoothing; measured 1.4-1.6.)
    assert orders["semi-implicit-2"][0] >= 1.8, orders
    assert 0.7 <= orders["semi-implicit"][0] <= 1.4, orders
    adapt = sorted([r for r in rows if r["adaptive"]], key=lambda r: -r["tol"])
    assert adapt[-1]["t_tr_error"] < adapt[0]["t_tr_error"], adapt
    return rows, orders, ref_t


def plot(rows, out: Path, level: int) -> None:
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["integrator"], int(r["adaptive"])), []).append(r)
    for (name, adaptive), sel in sorted(groups.items()):
        sel = sorted(sel, key=lambda r: r["seconds"])
        label = f"{name}{' adaptive' if adaptive else ''}"
        for ax, col in zip(axes, ("t_tr_error", "beta_error")):
            ax.loglog([r["seconds"] for r in sel], [max(r[col], 1e-9) for r in sel], "o-",
                      label=label)
    axes[0].set_ylabel("relative error of t_tr")
    axes[1].set_ylabel(f"|β({T_BETA:g}) - reference|")
    for ax in axes:
        ax.set_xlabel("wall time [s] (2 cores)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].axhline(5e-3, color="k", lw=0.8, ls=":")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"v = 0.635, Ca = 2, h0 = 1.1, {10 * 4**level + 2} nodes, fem-p1-lumped")
    fig.tight_layout()
    fig.savefig(out / "work_precision.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--level", type=int, default=3)
    ap.add_argument("--only", nargs="+", help="run only these integrators (the rest: skipped)")
    ap.add_argument("--out", type=Path, default=Path("demos/output/time_stepping"))
    ap.add_argument("--explicit-trapezoidal", action="store_true")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    main(a.level, a.out, a.quick, a.only, a.explicit_trapezoidal)
