# # Numerical stability: the largest stable time step of each integrator
#
# The bending force is a fourth derivative of the surface: an explicit step must resolve its
# fastest relaxation rate, which grows like κ/(η h³) with the mesh size h. This demo measures,
# by bisection, the largest stable step of each integrator (euler, rk2, trapezoidal,
# semi-implicit) against mesh resolution and capillary number, on the paper's set-up (relaxed
# oblate v = 0.635 at h0 = 1.1 above the wall, shear started abruptly).
#
# Stability criterion: ``steps`` steps from the start of the shear run without a fault (NaN,
# blow-up, inverted triangle, area or volume drift beyond 5 % despite the production drift
# corrections, a solver failure) and with the bending energy staying below 1.5 times its
# initial value. Without a prior estimate the bisection runs on log(dt) in simulation time
# between 1e-6 and 1 (1 is reported as "≥ 1": never unstable below it). With one - the same
# integrator and Ca one mesh level coarser, scaled by the h³ law for the explicit schemes
# (h halves per level, so 1/8) and unscaled for the semi-implicit one - the search first
# brackets the limit by doubling or halving from that estimate and then bisects the factor-2
# bracket (``iters`` halvings of log dt), which costs about half the trials: what makes the
# 2562-node row affordable on two cores.
#
# Then the extreme cases - Ca = 50, v = 0.59, h0 = 1.02 - each run to their end time with the
# invariants held or stop with a named fault; none may hang or return garbage.
#
# Run: `python demos/demo_stability.py [--levels 2 3] [--quick] [--out DIR]`.

# +
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from vesifem.dynamics.integrators import INTEGRATORS, integrator
from vesifem.dynamics.run import SimulationError, run
from vesifem.dynamics.scene import Scene
from vesifem.io.tables import read_csv, write_csv

# -


def base_scene(level, ca, integrator, dt_sim, steps, operator="fem-p1-lumped", v=0.635,
               h0=1.1, adaptive=False) -> Scene:
    scale = ca if ca > 0 else 1.0
    extra = {"adaptive": True, "tol": 1e-3, "dt_max": 0.25} if adaptive else {}
    return Scene.from_dict({
        "shape": {"kind": "oblate", "reduced_volume": v, "level": level},
        "model": {"operator": operator, "wall": True, "height": h0, "ca": ca,
                  "area_relaxation": 10.0, "volume_correction": True},
        "time": {"integrator": integrator, "dt": dt_sim * scale, "end": dt_sim * scale * steps,
                 **extra},
        "output": {"every": dt_sim * scale, "checkpoint_every": dt_sim * scale * steps,
                   "plots": False, "vtu": False},
        "stop": {"area_tol": 0.05, "volume_tol": 0.05}}, name="stability")


def is_stable(level, ca, integrator, dt_sim, steps) -> tuple[bool, str]:
    try:
        res = run(base_scene(level, ca, integrator, dt_sim, steps), progress=False)
    except SimulationError as exc:
        return False, exc.reason
    e = res.diagnostics["energy"]
    if not np.all(np.isfinite(e)) or e.max() > 1.5 * e[0]:
        return False, "energy"
    return True, ""


def largest_stable_dt(level, ca, integrator, steps, iters, guess=None):
    """Largest stable dt (simulation time) and the fault seen just above it.

    Args:
        guess: an estimate of the limit; None searches the whole range [1e-6, 1].
    """
    if guess is None:
        ok, _ = is_stable(level, ca, integrator, 1.0, steps)
        if ok:
            return 1.0, "never unstable up to dt = 1"
        lo, hi, why = np.log(1e-6), 0.0, ""
    else:
        dt = float(min(max(guess, 1e-6), 1.0))
        ok, why = is_stable(level, ca, integrator, dt, steps)
        if ok:  # double until unstable
            lo = hi = np.log(dt)
            while ok:
                if hi >= 0.0:
                    return 1.0, "never unstable up to dt = 1"
                lo, hi = hi, min(hi + np.log(2.0), 0.0)
                ok, why = is_stable(level, ca, integrator, float(np.exp(hi)), steps)
        else:  # halve until stable
            lo = hi = np.log(dt)
            while not ok:
                if lo <= np.log(1e-6):
                    return 1e-6, why
                hi, lo = lo, lo - np.log(2.0)
                ok, reason = is_stable(level, ca, integrator, float(np.exp(lo)), steps)
                if not ok:
                    why = reason
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        ok, reason = is_stable(level, ca, integrator, float(np.exp(mid)), steps)
        if ok:
            lo = mid
        else:
            hi, why = mid, reason
    return float(np.exp(lo)), why


def estimate(rows, level, ca, name):
    """Prior estimate from the row one level coarser (h³ law for explicit schemes), or None."""
    prev = [r for r in rows if (int(r["level"]), float(r["ca"]), r["integrator"])
            == (level - 1, ca, name)]
    if not prev:
        return None
    dt = float(prev[0]["dt_max"])
    return dt if integrator(name).uses_saddle_lu else dt / 8.0


def extreme_cases(quick: bool):
    cases = [("Ca = 50", dict(ca=50.0)), ("v = 0.59", dict(v=0.59, ca=2.0)),
             ("h0 = 1.02", dict(h0=1.02, ca=2.0)),
             ("Ca = 50 adaptive", dict(ca=50.0, adaptive=True)),
             ("h0 = 1.02 adaptive", dict(h0=1.02, ca=2.0, adaptive=True))]
    rows = []
    for name, kw in cases:
        ca = kw.get("ca", 2.0)
        dt = 0.02 / ca
        steps = 10 if quick else 60
        adaptive = kw.get("adaptive", False)
        s = base_scene(2 if quick else 3, ca, "semi-implicit-2" if adaptive else "semi-implicit",
                       dt, steps, v=kw.get("v", 0.635), h0=kw.get("h0", 1.1),
                       adaptive=adaptive)
        t0 = time.perf_counter()
        try:
            res = run(s, progress=False)
            d = res.diagnostics
            outcome = (f"ran to γ̇t = {d['t'][-1]:.2f}: max |area drift| "
                       f"{np.abs(d['area_drift']).max():.1e}, |volume drift| "
                       f"{np.abs(d['volume_drift']).max():.1e}, beta {d['beta'][-1]:+.3f}, "
                       f"h {d['height'][-1]:.3f}")
            ok = bool(np.all(np.isfinite(d["beta"])))
        except SimulationError as exc:
            outcome, ok = f"stopped with a named fault [{exc.reason}]: {exc}", True
        rows.append(dict(case=name, outcome=outcome, seconds=time.perf_counter() - t0, ok=ok))
        print(f"  {name:10s} {outcome}")
    return rows


def main(levels=(2, 3), cas=(0.0, 0.5, 2.0, 10.0, 50.0), out=Path("demos/output/stability"),
         quick=False, integrators=INTEGRATORS, prior=None, extremes=True):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if quick:
        levels, cas, integrators = (2,), (0.0, 2.0), ("euler", "semi-implicit")
    steps = 4 if quick else 12
    known = list(read_csv(prior)) if prior is not None else []
    rows = []
    print(f"{'level':>5s} {'nodes':>6s} {'Ca':>5s} {'integrator':>14s} {'dt_max (t)':>11s} "
          f"{'dt_max (γ̇t)':>12s}  first failure above")
    for level in levels:
        for ca in cas:
            for integ in integrators:
                t0 = time.perf_counter()
                guess = estimate(rows + known, level, ca, integ)
                iters = (3 if quick else 7) if guess is None else 3
                dtm, why = largest_stable_dt(level, ca, integ, steps, iters, guess)
                rows.append(dict(level=level, nodes=10 * 4**level + 2, ca=ca, integrator=integ,
                                 dt_max=dtm, dt_max_reported=dtm * (ca if ca > 0 else 1.0),
                                 failure=why, seconds=time.perf_counter() - t0))
                write_csv(out / "stability.csv", rows)  # incrementally: a long study loses nothing
                r = rows[-1]
                print(f"{level:5d} {r['nodes']:6d} {ca:5g} {integ:>14s} {dtm:11.3g} "
                      f"{r['dt_max_reported']:12.3g}  {why}", flush=True)
    write_csv(out / "stability.csv", rows)
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(levels), figsize=(5 * len(levels), 4), squeeze=False)
    for ax, level in zip(axs[0], levels):
        for integ in integrators:
            sel = [r for r in rows if r["level"] == level and r["integrator"] == integ]
            ax.semilogy([max(r["ca"], 0.1) for r in sel], [r["dt_max"] for r in sel], "o-",
                        label=integ)
        ax.set_xscale("log")
        ax.set_xlabel("Ca (0 plotted at 0.1)")
        ax.set_ylabel("largest stable dt (simulation time)")
        ax.set_title(f"{10 * 4**level + 2} nodes")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "stability.png", dpi=100)
    plt.close(fig)
    ext = []
    if extremes:
        print("\nextreme cases (semi-implicit; adaptive: semi-implicit-2, tol 1e-3):")
        ext = extreme_cases(quick)
        write_csv(out / "extreme_cases.csv", ext)
    # The demo's claims: where bending sets the step (Ca <= 2) the semi-implicit limit exceeds
    # euler's by at least 10x at every resolution (at Ca = 10-50 both are limited by the
    # explicitly treated shear advection, γ̇ dt of a few tenths - measured), and every extreme
    # case ended cleanly.
    if {"euler", "semi-implicit"} <= set(integrators):
        for level in levels:
            for ca in [c for c in cas if c <= 2.0]:
                e = next(r["dt_max"] for r in rows
                         if (r["level"], r["ca"], r["integrator"]) == (level, ca, "euler"))
                s = next(r["dt_max"] for r in rows
                         if (r["level"], r["ca"], r["integrator"])
                         == (level, ca, "semi-implicit"))
                assert s >= 10 * e, (level, ca, e, s)
    assert all(r["ok"] for r in ext)
    return rows, ext


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--levels", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--cas", type=float, nargs="+", default=[0.0, 0.5, 2.0, 10.0, 50.0])
    ap.add_argument("--integrators", nargs="+", default=list(INTEGRATORS),
                    choices=list(INTEGRATORS))
    ap.add_argument("--prior", type=Path, default=None,
                    help="stability.csv of a coarser study whose limits seed the search")
    ap.add_argument("--no-extremes", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("demos/output/stability"))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    main(tuple(a.levels), tuple(a.cas), out=a.out, quick=a.quick,
         integrators=tuple(a.integrators), prior=a.prior, extremes=not a.no_extremes)
