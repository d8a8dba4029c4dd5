"""Fits, tables and figures of a sweep directory (``vesifem analyze DIR``).

Saddle-node fits. Near the threshold of a saddle-node bifurcation the transition time
diverges as t_tr = A (Ca - Ca_c)^(-p) + t∞ with p = 1/2 (the paper, eq. of its Fig. 3a:
the normal form ẋ = r + x² takes a time ∝ 1/√r to pass the bottleneck). :func:`fit_saddle_node`
fits it to the transitioning cases of one (v, wall) group:

* p = 1/2 fixed: for a given Ca_c the model is linear in (A, t∞), so Ca_c is found by
  minimising the residual sum of squares RSS(Ca_c) of that linear fit (a profile), and its
  95 % interval is the profile-likelihood one, {Ca_c : RSS(Ca_c) <= RSS_min (1 + F/(n-3))},
  F the 95 % quantile of F(1, n-3) (exact for a linear model, the usual approximation here);
* p free: a 2D profile over (Ca_c, p), p's interval the same way with F(1, n-4).

The bisection's bracket (``brackets.csv``) is reported beside it: a case that has not
transitioned by the horizon counts as below, so the bracket's upper end is an upper bound of
Ca_c at that horizon, not an estimate of it. Which cases transitioned, here and in the
bisection, is :func:`vesifem.sweep.bisect.transitioned`: a case that failed after β crossed 0
keeps its transition time.
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import optimize, stats

from vesifem.io.tables import read_csv
from vesifem.sweep.bisect import transitioned

logger = logging.getLogger(__name__)

#: Ca_c from the paper's text (Degonville, Boedec & Leonetti, "Oblate to prolate transition
#: of a vesicle under flow", section "Oblate to prolate transition"): (v, wall) -> Ca_c, the
#: wall at h0 = 1.1 R0. v = 0.648 is 0.68 with the area-based length of Spann et al. 2014.
PAPER_CA_C = {(0.59, True): 0.88, (0.59, False): 1.05, (0.63, True): 0.515,
              (0.635, True): 0.52, (0.648, True): 0.44, (0.725, True): 0.07}


class AnalysisError(ValueError):
    """The directory holds no sweep results to analyze (the message says what is missing)."""


@dataclass(frozen=True)
class SaddleNodeFit:
    """t_tr = A (Ca - Ca_c)^(-p) + t∞ fitted to n points (95 % intervals)."""

    ca_c: float
    ca_c_low: float
    ca_c_high: float
    amplitude: float
    t_inf: float
    exponent: float
    exponent_low: float
    exponent_high: float
    n: int
    rms: float  # root-mean-square relative residual


def _linear_fit(x: np.ndarray, t: np.ndarray) -> tuple[float, float, float]:
    """(A, t∞, RSS) of t ≈ A x + t∞ in relative residuals, Σ((t - A x - t∞)/t)² (the
    discretisation error of a transition time is relative to it)."""
    w = 1.0 / t
    a, b, y = x * w, w, np.ones_like(t)  # rows (A x + t∞)/t ≈ 1
    saa, sab, sbb = a @ a, a @ b, b @ b
    say, sby = a @ y, b @ y
    det = saa * sbb - sab * sab
    A = (say * sbb - sby * sab) / det
    tinf = (saa * sby - sab * say) / det
    r = y - A * a - tinf * b
    return float(A), float(tinf), float(r @ r)


def _profile(ca: np.ndarray, t: np.ndarray, p: float, grid: np.ndarray) -> np.ndarray:
    return np.array([_linear_fit((ca - c) ** (-p), t)[2] for c in grid])


def _interval(grid: np.ndarray, rss: np.ndarray, n: int, k: int,
              rss_min: float) -> tuple[float, float]:
    """Ends of the profile-likelihood 95 % interval on ``grid`` (widened by one grid spacing
    on each side; NaN where it reaches the grid's end: not bounded by the data)."""
    level = rss_min * (1 + stats.f.ppf(0.95, 1, n - k) / (n - k))
    inside = np.flatnonzero(rss <= level)
    if inside.size == 0:  # the minimum falls between grid points
        inside = np.array([int(np.argmin(rss))])
    lo = grid[inside[0] - 1] if inside[0] > 0 else math.nan
    hi = grid[inside[-1] + 1] if inside[-1] < grid.size - 1 else math.nan
    return float(lo), float(hi)


def fit_saddle_node(ca, t_tr, ca_c_min: float = 0.0,
                    free_exponent: bool = True) -> SaddleNodeFit:
    """Fit the saddle-node law to transition times (see the module docstring).

    Args:
        ca: (n,) capillary numbers of transitioning cases (n >= 4; >= 5 for the exponent).
        t_tr: (n,) their transition times (reported units).
        ca_c_min: lower end of the search for Ca_c (Ca_c > 0 physically).
        free_exponent: also fit p (needs n >= 5; NaN otherwise or when off).

    Raises:
        AnalysisError: fewer than 4 points.
    """
    ca, t = np.asarray(ca, float), np.asarray(t_tr, float)
    n = ca.size
    if n < 4:
        raise AnalysisError(f"a saddle-node fit needs >= 4 transitioning cases, got {n}")
    top = ca.min() * (1 - 1e-6)
    lo_c = max(ca_c_min, 0.0)

    def rss_c(c: float, p: float = 0.5) -> float:
        return _linear_fit((ca - c) ** (-p), t)[2]

    def best_c(p: float) -> tuple[float, float]:
        """Ca_c minimising the RSS at exponent p: a grid, then a bounded polish."""
        g = np.linspace(lo_c, top, 401)
        r = np.array([rss_c(c, p) for c in g])
        i = int(np.argmin(r))
        a, b = g[max(i - 1, 0)], g[min(i + 1, g.size - 1)]
        m = optimize.minimize_scalar(lambda c: rss_c(c, p), bounds=(a, b), method="bounded",
                                     options={"xatol": 1e-10 * max(top, 1.0)})
        return (float(m.x), float(m.fun)) if m.fun <= r[i] else (float(g[i]), float(r[i]))

    c_best, r_best = best_c(0.5)
    grid = np.linspace(lo_c, top, 2001)
    lo, hi = _interval(grid, _profile(ca, t, 0.5, grid), n, 3, r_best)
    A, tinf, r = _linear_fit((ca - c_best) ** -0.5, t)
    p_est, p_lo, p_hi = math.nan, math.nan, math.nan
    if free_exponent and n >= 5:
        ps = np.linspace(0.1, 2.0, 96)
        prof = np.array([best_c(p)[1] for p in ps])
        j = int(np.argmin(prof))
        m = optimize.minimize_scalar(lambda p: best_c(p)[1],
                                     bounds=(ps[max(j - 1, 0)], ps[min(j + 1, ps.size - 1)]),
                                     method="bounded", options={"xatol": 1e-6})
        p_est = float(m.x)
        p_lo, p_hi = _interval(ps, prof, n, 4, min(float(m.fun), float(prof[j])))
    return SaddleNodeFit(c_best, lo, hi, A, tinf, p_est, p_lo, p_hi, n, math.sqrt(r / n))


# -- reading a sweep directory ---------------------------------------------------------------

def _num(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def load_results(sweep_dir: Path) -> tuple[list[dict], list[dict], dict]:
    """(results rows, bracket rows, the sweep as stored) of a sweep directory."""
    res = sweep_dir / "results.csv"
    if not res.is_file():
        raise AnalysisError(f"no results.csv in {sweep_dir} (not a sweep directory)")
    rows = read_csv(res)
    brackets = read_csv(sweep_dir / "brackets.csv") if (sweep_dir / "brackets.csv").is_file() \
        else []
    spec = json.loads((sweep_dir / "sweep.json").read_text()) \
        if (sweep_dir / "sweep.json").is_file() else {}
    return rows, brackets, spec


def load_sweeps(sweep_dirs, pool: bool = False) -> tuple[list[dict], list[dict]]:
    """(results rows, bracket rows) of one or several sweep directories, pooled.

    Every results row gains ``sweep_dir`` (its directory, for the case files). With several
    directories each ``group`` is prefixed by its directory's name (``paper-m5:v=0.635``), so
    that the same grid point of two sweeps (another mesh, tolerance or horizon) is fitted on
    its own; with ``pool`` it is not, so that one sweep run in parts (e.g. the Ca values of
    a grid split over sessions with ``--set``) is fitted as one.

    Args:
        sweep_dirs: a directory, or a sequence of them.
        pool: fit the same grid point of different directories together.

    Raises:
        AnalysisError: a directory is not a sweep directory, or two have the same name.
    """
    dirs = [Path(sweep_dirs)] if isinstance(sweep_dirs, (str, Path)) else \
        [Path(d) for d in sweep_dirs]
    names = [d.resolve().name for d in dirs]
    if len(set(names)) != len(names):
        raise AnalysisError(f"two sweep directories have the same name: {names}")
    rows, brackets = [], []
    for d, name in zip(dirs, names, strict=True):
        rs, bs, _ = load_results(d)
        prefix = f"{name}:" if len(dirs) > 1 and not pool else ""
        rows += [dict(r, sweep_dir=str(d), group=prefix + r.get("group", "")) for r in rs]
        brackets += [dict(b, group=prefix + b.get("group", "")) for b in bs]
    return rows, brackets


#: the fitted variable: a grid axis over it (``"model.ca" = [...]``) names every case's group
#: ``..._ca=0.6_...`` (:func:`vesifem.sweep.spec.case_id`); the fits pool those values
FIT_FIELD = "ca"


def fit_group(label: str) -> str:
    """The grid point of a group label without its Ca component (``reduced_volume=0.63_ca=0.5``
    -> ``reduced_volume=0.63``; ``ca=0.5`` -> ``""``; ``dir:ca=0.5`` -> ``dir:``): the cases
    whose t_tr one fit uses."""
    prefix, sep, point = label.rpartition(":")  # a directory's prefix (load_sweeps) stays
    return prefix + sep + re.sub(rf"(^|_){FIT_FIELD}=[^_]*", "", point).strip("_")


def _key(row: dict) -> tuple[float, bool, str]:
    """(v, wall, the sweep's group: its grid point) of a results row."""
    return (round(_num(row.get("reduced_volume")), 6), row.get("wall", "true") == "true",
            fit_group(row.get("group", "")))


def _label(key: tuple, keys) -> str:
    """A legend label: v and wall/free, and the grid point where v and wall do not tell."""
    same = sum(k[:2] == key[:2] for k in keys) > 1
    return f"v = {key[0]:g}{'' if key[1] else ' (free)'}" + (f" [{key[2]}]" if same else "")


def threshold_table(rows: list[dict], brackets: list[dict]) -> tuple[list[dict], list[dict]]:
    """Per group (grid point): the Ca_c rows of ca_c.csv (fit and bisection) and the fit
    rows."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(_key(r), []).append(r)
    out, fits = [], []
    for key in sorted(groups):
        rs = groups[key]
        first = rs[0]
        common = dict(v=key[0], wall=key[1], group=key[2], nodes=first.get("nodes", ""),
                      dt_or_tol=first["tol"] if first.get("tol") else first.get("dt"),
                      horizon=first.get("horizon", ""))
        tr = [(float(r["ca"]), float(r["t_tr"])) for r in rs if transitioned(r)]
        if len(tr) >= 4:
            ca, t = map(np.array, zip(*sorted(tr), strict=True))
            f = fit_saddle_node(ca, t)
            out.append(dict(common, ca_c=f.ca_c, ca_c_low=f.ca_c_low, ca_c_high=f.ca_c_high,
                            method=f"fit t_tr = A/sqrt(Ca - Ca_c) + t_inf ({f.n} cases, "
                                   "95% profile interval)"))
            fits.append(dict(v=key[0], wall=key[1], group=key[2], **asdict(f)))
        for b in brackets:
            if fit_group(b.get("group", "")) == key[2]:
                out.append(dict(common, ca_c=math.nan, ca_c_low=_num(b["low"]),
                                ca_c_high=_num(b["high"]),
                                method=f"bisection ({b['status']}; no transition by the "
                                       "horizon = below)"))
    return out, fits


def volume_fits(rows: list[dict]) -> list[dict]:
    """Per (Ca, wall) with >= 4 transitioning reduced volumes: the fit
    t_tr = A/√(v - v_c) + t∞ (the paper's Fig. 3b, at Ca = 0.5 there)."""
    groups: dict[tuple, list[tuple[float, float]]] = {}
    for r in rows:
        if transitioned(r):
            groups.setdefault((_num(r["ca"]), r.get("wall", "true") == "true"), []).append(
                (_num(r["reduced_volume"]), _num(r["t_tr"])))
    out = []
    for (ca, wall), pts in sorted(groups.items()):
        pts = sorted(set(pts))
        if len({v for v, _ in pts}) < 4:
            continue
        v, t = map(np.array, zip(*pts, strict=True))
        f = fit_saddle_node(v, t, free_exponent=False)
        out.append(dict(ca=ca, wall=wall, v_c=f.ca_c, v_c_low=f.ca_c_low, v_c_high=f.ca_c_high,
                        amplitude=f.amplitude, t_inf=f.t_inf, n=f.n, rms=f.rms))
    return out


# -- figures ---------------------------------------------------------------------------------

def _plots(rows, table, fits, out: Path) -> list[Path]:
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fitd = {(f["v"], f["wall"], f["group"]): f for f in fits}
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(_key(r), []).append(r)

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for key in sorted(groups):
        pts = sorted((float(r["ca"]), float(r["t_tr"])) for r in groups[key]
                     if transitioned(r))
        if not pts:
            continue
        ca, t = map(np.array, zip(*pts, strict=True))
        line = ax.plot(ca, t, "o" if key[1] else "s", label=_label(key, groups))[0]
        f = fitd.get(key)
        if f is not None:
            c = f["ca_c"] + np.geomspace(1e-3, 1.0, 200) * (ca.max() - f["ca_c"])
            ax.plot(c, f["amplitude"] / np.sqrt(c - f["ca_c"]) + f["t_inf"],
                    "-" if key[1] else "--", color=line.get_color())
    ax.set_xscale("log")
    ax.set_xlabel("Ca")
    ax.set_ylabel(r"$\dot\gamma t_{tr}$")
    ax.legend(fontsize=7)
    ax.set_title("transition time (Fig. 3a)")
    written.append(out / "ttr_vs_ca.png")
    fig.savefig(written[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for wall, style in ((True, "-o"), (False, "--s")):
        fpts = sorted((t["v"], t["ca_c"], t["ca_c_low"], t["ca_c_high"]) for t in table
                      if t["wall"] == wall and t["method"].startswith("fit"))
        if fpts:
            v, c, lo, hi = (np.array(x, float) for x in zip(*fpts, strict=True))
            err = np.nan_to_num(np.array([c - lo, hi - c]), nan=0.0)
            ax.errorbar(v, c, yerr=err, fmt=style, ms=5, capsize=3, zorder=3,
                        label=f"Ca_c fit, 95 % ({'wall' if wall else 'free'})")
        for key, rs in groups.items():
            if key[1] != wall:
                continue
            for r in rs:
                prolate = transitioned(r)
                if prolate is None:
                    continue
                ax.plot(key[0] + (0 if wall else 0.002), float(r["ca"]),
                        "^" if prolate else "v", ms=4, alpha=0.6,
                        color="tab:red" if prolate else "tab:blue", mfc="none" if not wall
                        else None)
    pv = sorted(PAPER_CA_C.items())
    ax.plot([k[0] for k, _ in pv if k[1]], [c for k, c in pv if k[1]], "k*", ms=9,
            label="paper (wall)")
    ax.plot([k[0] for k, _ in pv if not k[1]], [c for k, c in pv if not k[1]], "kx", ms=9,
            label="paper (free)")
    ax.set_yscale("log")
    ax.set_xlabel("reduced volume v")
    ax.set_ylabel("Ca")
    ax.set_title("phase diagram (Fig. 4b): ▲ prolate by the horizon, ▼ stays oblate")
    ax.legend(fontsize=7)
    written.append(out / "phase_diagram.png")
    fig.savefig(written[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for key in sorted(groups):
        f = fitd.get(key)
        rs = [r for r in groups[key] if r["status"] == "completed"]
        if f is None or not rs:
            continue
        beta = np.array([_num(r["beta"]) for r in rs])
        ca = np.array([float(r["ca"]) for r in rs])
        o = np.argsort(ca)
        ax.plot(ca[o] / f["ca_c"], beta[o] / np.nanmax(beta), "o-" if key[1] else "s--",
                label=_label(key, groups))
    ax.set_xscale("log")
    ax.set_xlabel(r"Ca / Ca$_c$")
    ax.set_ylabel(r"$\beta / \beta_{max}$ at the horizon")
    ax.set_title("shape branches (Fig. 4a)")
    ax.legend(fontsize=7)
    written.append(out / "beta_vs_ca.png")
    fig.savefig(written[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    written += _volume_plot(rows, out, plt)
    written += _lift_plots(rows, out, plt)
    return written


def _volume_plot(rows, out: Path, plt) -> list[Path]:
    """t_tr against v at each Ca that has a volume fit (Fig. 3b)."""
    fits = volume_fits(rows)
    if not fits:
        return []
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for f in fits:
        pts = sorted((_num(r["reduced_volume"]), _num(r["t_tr"])) for r in rows
                     if transitioned(r) and _num(r["ca"]) == f["ca"]
                     and (r.get("wall", "true") == "true") == f["wall"])
        v, t = map(np.array, zip(*pts, strict=True))
        line = ax.plot(v, t, "o", label=f"Ca = {f['ca']:g}{'' if f['wall'] else ' (free)'}")[0]
        vv = f["v_c"] + np.geomspace(1e-3, 1.0, 200) * (v.max() - f["v_c"])
        ax.plot(vv, f["amplitude"] / np.sqrt(vv - f["v_c"]) + f["t_inf"], "-",
                color=line.get_color())
    ax.set_xlabel("reduced volume v")
    ax.set_ylabel(r"$\dot\gamma t_{tr}$")
    ax.set_title(r"transition time vs v, fits $A/\sqrt{v - v_c} + t_\infty$ (Fig. 3b)")
    ax.legend(fontsize=7)
    path = out / "ttr_vs_v.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return [path]


def _lift_plots(rows, out: Path, plt) -> list[Path]:
    """h(γ̇t) and the lift velocity dh/d(γ̇t) against h of every wall case (Fig. 5)."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    any_ = False
    for r, diag in _wall_cases(rows):
        any_ = True
        kind = r.get("kind", "")
        lab = f"v={_key(r)[0]:g} Ca={float(r['ca']):.3g}" + (f" {kind}" if kind else "")
        ls = "--" if kind == "oblate" else "-"  # the paper: oblate dashed, prolate solid
        line = a1.plot(diag["t"], diag["height"], ls, lw=0.8, label=lab)[0]
        a2.plot(diag["height"][1:], diag["lift_velocity"][1:], ls, lw=0.8,
                color=line.get_color())
    if not any_:
        plt.close(fig)
        return []
    a1.set_xlabel(r"$\dot\gamma t$")
    a1.set_ylabel("h / R0")
    a2.set_xlabel("h / R0")
    a2.set_ylabel(r"lift velocity $\dot h / (\dot\gamma R_0)$")
    a1.legend(fontsize=5, ncol=2)
    path = out / "lift.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return [path]


LIFT_HEIGHTS = (1.3, 2.0)  # h / R0 where lift.csv reads the lift velocity (Fig. 5)
FAR_HEIGHT = 1.8           # h / R0 above which lift.csv fits the decay exponent


def _wall_cases(rows):
    """(row, diagnostics) of every wall case with at least three output rows."""
    from vesifem.dynamics.outputs import read_diagnostics

    for r in sorted(rows, key=lambda r: (_key(r), r.get("kind", ""), float(r["ca"]))):
        d = Path(r["sweep_dir"]) / "cases" / r["case"] / "diagnostics.csv"
        if r.get("wall") != "true" or not d.is_file():
            continue
        diag = read_diagnostics(d)
        if diag["t"].size >= 3:
            yield r, diag


def lift_at(height: np.ndarray, velocity: np.ndarray, h: float) -> float:
    """The lift velocity where the height first reaches ``h`` (linear interpolation between
    output rows), NaN if it never does."""
    idx = np.flatnonzero(height >= h)
    if idx.size == 0 or idx[0] == 0:
        return float("nan")
    i = idx[0]
    w = (h - height[i - 1]) / (height[i] - height[i - 1])
    return float(velocity[i - 1] + w * (velocity[i] - velocity[i - 1]))


def decay_exponent(height: np.ndarray, velocity: np.ndarray, h_min: float) -> float:
    """p of the least-squares fit velocity ∝ h^p over the rows with h >= h_min (far field:
    p = -2, Smart & Leighton 1991; NaN with fewer than 4 such rows)."""
    keep = (height >= h_min) & (velocity > 0)
    if keep.sum() < 4:
        return float("nan")
    return float(np.polyfit(np.log(height[keep]), np.log(velocity[keep]), 1)[0])


def lift_table(rows: list[dict]) -> list[dict]:
    """One row per wall case: the lift velocity dh/d(γ̇t) (units γ̇R0) at the heights
    ``LIFT_HEIGHTS``, the decay exponent above ``FAR_HEIGHT`` and the last height."""
    out = []
    for r, diag in _wall_cases(rows):
        h, u = diag["height"][1:], diag["lift_velocity"][1:]
        row = {"v": _key(r)[0], "ca": float(r["ca"]), "kind": r.get("kind", ""),
               "group": r["group"], "t_tr": _num(r.get("t_tr"))}
        for H in LIFT_HEIGHTS:
            row[f"lift_at_h{H:g}"] = lift_at(h, u, H)
        row["decay_exponent"] = decay_exponent(h, u, FAR_HEIGHT)
        row["h_final"], row["t_final"] = float(h[-1]), float(diag["t"][-1])
        out.append(row)
    return out


def _write(path: Path, rows: list[dict]) -> Path:
    from vesifem.io.tables import write_csv

    if rows:
        write_csv(path, rows)
    return path


def comparison_markdown(table: list[dict]) -> str:
    """A Markdown table of Ca_c beside the paper's values."""
    lines = ["| v | wall | Ca_c (fit, 95 % interval) | bisection bracket | paper | nodes | "
             "tol or dt | horizon | grid point |", "|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(t["v"], t["wall"], t["group"]) for t in table})
    for k in keys:
        fit = next((t for t in table if (t["v"], t["wall"], t["group"]) == k
                    and t["method"].startswith("fit")), None)
        bis = next((t for t in table if (t["v"], t["wall"], t["group"]) == k
                    and t["method"].startswith("bisection")), None)
        f = "–" if fit is None else \
            f"{fit['ca_c']:.3f} [{fit['ca_c_low']:.3f}, {fit['ca_c_high']:.3f}]"
        b = "–" if bis is None else f"({bis['ca_c_low']:.3g}, {bis['ca_c_high']:.3g}]"
        p = PAPER_CA_C.get((round(k[0], 6), k[1]))
        first = fit if fit is not None else bis
        assert first is not None
        lines.append(f"| {k[0]:g} | {'yes' if k[1] else 'no'} | {f} | {b} | "
                     f"{'–' if p is None else p} | {first['nodes']} | {first['dt_or_tol']} | "
                     f"{first['horizon']} | {k[2]} |")
    return "\n".join(lines) + "\n"


def analyze(sweep_dirs, out: Path | None = None, pool: bool = False) -> list[Path]:
    """Write ca_c.csv, fits.csv, comparison.md and the figures of one sweep directory or of
    several pooled (:func:`load_sweeps`).

    Args:
        sweep_dirs: a sweep directory, or a sequence of them.
        out: where to write; default ``DIR/analysis`` for one directory (required for
            several).
        pool: fit the same grid point of several directories together.

    Raises:
        AnalysisError: nothing to analyze, or several directories and no ``out``.
    """
    dirs = [Path(sweep_dirs)] if isinstance(sweep_dirs, (str, Path)) else \
        [Path(d) for d in sweep_dirs]
    if len(dirs) > 1 and out is None:
        raise AnalysisError("several sweep directories need --out")
    rows, brackets = load_sweeps(dirs, pool)
    if "ca" not in (rows[0] if rows else {}):
        raise AnalysisError("the sweep varies no Ca (model.ca): nothing to fit")
    out = out or dirs[0] / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    table, fits = threshold_table(rows, brackets)
    written = [_write(out / "ca_c.csv", table), _write(out / "fits.csv", fits),
               _write(out / "ttr_vs_v.csv", volume_fits(rows)),
               _write(out / "lift.csv", lift_table(rows))]
    seconds = sum(_num(r.get("seconds")) for r in rows if math.isfinite(_num(r.get("seconds"))))
    done = sum(r["status"] == "completed" for r in rows)
    (out / "comparison.md").write_text(
        comparison_markdown(table) + f"\n{len(rows)} cases ({done} completed), "
        f"{seconds / 3600:.2f} worker-hours of run time (wall seconds of every case, all its "
        "processes, one thread per worker).\n")
    written.append(out / "comparison.md")
    written += _plots(rows, table, fits, out)
    return [p for p in written if p.exists()]


#: the columns of :func:`collect_thresholds`' table, in order
COLLECTED = ("v", "wall", "nodes", "dt_or_tol", "horizon", "method", "ca_c", "ca_c_low",
             "ca_c_high", "paper", "deviation", "deviation_low", "deviation_high", "source",
             "group")


def collect_thresholds(root: Path) -> list[dict]:
    """Every threshold that the analyses under ``root`` found, in one table.

    Reads each ``ca_c.csv`` below ``root`` (:func:`analyze`'s, one per analysed sweep or
    pooled set) and returns its rows with ``source`` (the table's directory relative to
    ``root``) and, where the paper gives a value for (v, wall) (:data:`PAPER_CA_C`), that
    value and the relative deviations of the estimate and of its interval's ends from it.
    Sorted by v, wall, nodes, tolerance and source, so that the mesh and step checks of one
    threshold stand together.

    Raises:
        AnalysisError: no ca_c.csv below ``root``.
    """
    root = Path(root)
    tables = sorted(root.rglob("ca_c.csv"))
    if not tables:
        raise AnalysisError(f"no ca_c.csv below {root} (analyze the sweeps first)")
    rows = []
    for path in tables:
        source = str(path.parent.relative_to(root)) or "."
        for r in read_csv(path):
            v, wall = _num(r["v"]), str(r["wall"]).strip().lower() == "true"
            paper = PAPER_CA_C.get((round(v, 6), wall), math.nan)
            rows.append({"v": v, "wall": wall, "nodes": int(_num(r["nodes"])),
                         "dt_or_tol": _num(r["dt_or_tol"]), "horizon": _num(r["horizon"]),
                         "method": r["method"], "ca_c": _num(r["ca_c"]),
                         "ca_c_low": _num(r["ca_c_low"]), "ca_c_high": _num(r["ca_c_high"]),
                         "paper": paper,
                         "deviation": _num(r["ca_c"]) / paper - 1.0,
                         "deviation_low": _num(r["ca_c_low"]) / paper - 1.0,
                         "deviation_high": _num(r["ca_c_high"]) / paper - 1.0,
                         "source": source, "group": r.get("group", "")})
    rows.sort(key=lambda r: (r["v"], r["wall"], r["nodes"], -r["dt_or_tol"], r["source"],
                             r["method"]))
    return rows


def collect(root: Path, out: Path | None = None) -> Path:
    """Write :func:`collect_thresholds`' table (default ``ROOT/ca_c_all.csv``)."""
    from vesifem.io.tables import write_csv

    rows = collect_thresholds(root)
    out = Path(out) if out is not None else Path(root) / "ca_c_all.csv"
    write_csv(out, [{k: r[k] for k in COLLECTED} for r in rows])
    return out
