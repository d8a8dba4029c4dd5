# # Bending operators: error against run time
#
# The membrane's bending force density f = -M⁻¹∂E/∂X is the stiff, fourth-derivative part of
# every vesicle simulation. This demo compares the four operators of vesifem on two mesh
# families of the same node counts (162, 642, 2562, 10242):
#
# * ``structured``: the icosahedron Loop-subdivided l times, mapped affinely onto the shape
#   (valence 6 except at 12 vertices); P2 meshes lift their edge nodes onto it;
# * ``gmsh``: gmsh's unstructured Frontal-Delaunay triangulation of the spheroid, the meshes
#   that `vesifem.geometry.gmsh_ellipsoid` makes (the DOLFINx operators only: Loop needs a
#   control mesh whose triangles have at most one irregular vertex);
# * ``gmsh-graded``: the same with the element size graded by the curvature (a fixed number
#   of elements per radius of curvature at the prolate's tips and the oblate's rim).
#
# The operators:
#
# * ``loop``: Loop subdivision elements (the paper's method);
# * ``fem-p1``: DOLFINx, flat P1 geometry, Dziuk's mixed curvature, consistent mass;
# * ``fem-p1-lumped``: the same with vertex quadrature (lumped mass);
# * ``fem-p2``: DOLFINx, isoparametric P2 geometry and curvature.
#
# On an oblate and a prolate spheroid (v = 0.635) the reference is the analytic Helfrich force
# κ[2ΔsH + 4H(H² - K)]n; on a triaxial ellipsoid (no closed form) the energy reference is the
# finest Loop surface and the force reference Loop on the same mesh. Errors: relative L2 and max
# of the nodal force, relative L2 of the velocity S(f_h - f) that the force error produces
# through the single layer (what the dynamics sees; `vesifem.analysis.bending.velocity_error`),
# and the energy. Time: median of repeated
# ``force`` calls (JIT and form compilation excluded; reported separately as ``first_call_s``).
#
# Run: `python demos/demo_bending_operators.py [--out DIR] [--quick]`.

# +
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vesifem.analysis.bending import MESH_FAMILIES, ellipsoid_meshes, loop_force_on, operator_errors
from vesifem.geometry import spheroid_for_reduced_volume
from vesifem.geometry.spheroid import spheroid_bending_force, spheroid_energy
from vesifem.io.tables import write_csv

OPERATORS = ("loop", "fem-p1", "fem-p1-lumped", "fem-p2")
FE_OPERATORS = OPERATORS[1:]
# -


def shapes():
    out = {}
    for kind in ("oblate", "prolate"):
        a, _, c = spheroid_for_reduced_volume(0.635, kind)
        out[kind] = (np.array([a, a, c]),
                     lambda P, a=a, c=c: spheroid_bending_force(P, a, c), spheroid_energy(a, c))
    out["triaxial"] = (np.array([1.3, 1.0, 0.7]) / (1.3 * 0.7) ** (1 / 3), None, None)
    return out


def main(out: Path = Path("demos/output/bending"), quick: bool = False):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    levels = (2, 3) if quick else (2, 3, 4, 5)
    # velocities at every level: from 3000 nodes on through the corrected point-sum single
    # layer (the backend a scene of that size gets; it agrees with the dense quadrature's
    # velocity errors to 1 % at 2562 nodes)
    vel_levels = set(levels)
    rows = []
    for shape, (axes, fex, eex) in shapes().items():
        if fex is None and eex is None:
            # reference energy: the finest Loop surface (one level above the table)
            eex = _energy_of("loop", axes, levels[-1] + 1)
        rows += _structured_rows(shape, axes, fex, eex, levels, vel_levels, quick)
        if fex is not None:  # the gmsh family needs the analytic reference
            rows += _gmsh_rows(shape, axes, fex, eex, levels, vel_levels, quick)
    # ## The table
    cols = ["shape", "mesh", "operator", "nodes", "force_s", "first_call_s", "energy_err",
            "force_l2", "force_max", "velocity_l2"]
    print(" ".join(f"{c:>13s}" for c in cols))
    for r in rows:
        print(" ".join(f"{r[c]:>13.3g}" if isinstance(r[c], float) else f"{r[c]!s:>13s}"
                       for c in cols))
    write_csv(out / "bending_operators.csv", rows)
    (out / "velocity_table.md").write_text(velocity_table(rows))
    # ## Fitted orders (slope of log error against log h, h ~ N^-1/2)
    print("\nfitted orders in h:")
    for shape, mesh, name in sorted({(r["shape"], r["mesh"], r["operator"]) for r in rows}):
        sel = [r for r in rows if (r["shape"], r["mesh"], r["operator"]) == (shape, mesh, name)]
        if sel:
            h = np.array([r["nodes"] for r in sel], float) ** -0.5
            msg = []
            for key in ("energy_err", "force_l2", "velocity_l2"):
                e = np.array([r[key] for r in sel], float)
                ok = np.isfinite(e) & (e > 0)
                if ok.sum() >= 2:
                    msg.append(f"{key} {np.polyfit(np.log(h[ok]), np.log(e[ok]), 1)[0]:5.2f}")
            print(f"  {shape:9s} {mesh:10s} {name:14s} " + "  ".join(msg))
    # ## Work-precision diagram
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 3, figsize=(13, 7.5))
    for j, shape in enumerate(("oblate", "prolate", "triaxial")):
        for i, key in enumerate(("velocity_l2" if shape != "triaxial" else "energy_err",
                                 "energy_err" if shape != "triaxial" else "force_l2")):
            ax = axs[i, j]
            for mesh, style in (("structured", "o-"), ("gmsh", "s--"), ("gmsh-graded", "^:")):
                for name in OPERATORS:
                    sel = [r for r in rows if r["shape"] == shape and r["operator"] == name
                           and r["mesh"] == mesh and np.isfinite(r[key])]
                    if sel:
                        ax.loglog([r["force_s"] for r in sel], [r[key] for r in sel], style,
                                  label=f"{name} ({mesh})")
            ax.set_title(f"{shape}: {key}")
            ax.set_xlabel("force evaluation [s] (median)")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "work_precision.png", dpi=100)
    plt.close(fig)
    print(f"\nwrote {out / 'bending_operators.csv'} and {out / 'work_precision.png'}")
    # ## The recommendation
    # The production operator is the DOLFINx operator whose worst velocity error at the
    # production size, 2562 nodes (level 4, the campaign's mesh-converged runs; level 3 in
    # the quick mode), over both spheroids and every mesh family, is smallest.
    fin = min(4, max(vel_levels))
    worst = {name: max(r["velocity_l2"] for r in rows
                       if r["operator"] == name and r["level"] == fin and r["shape"] != "triaxial")
             for name in FE_OPERATORS}
    best = min(worst, key=worst.get)
    print(f"\nrecommended DOLFINx operator (worst velocity error at level {fin}): {best} "
          f"({worst[best]:.3g}); " + ", ".join(f"{k} {v:.3g}" for k, v in worst.items()))
    # The demo's claims, on both spheroids at the finest level of the structured family: Loop
    # gives the smallest velocity error, and fem-p2 the smallest energy error of the DOLFINx
    # operators.
    for shape in ("oblate", "prolate"):
        e = {r["operator"]: r["energy_err"] for r in rows
             if r["shape"] == shape and r["level"] == levels[-1] and r["operator"] != "loop"
             and r["mesh"] == "structured"}
        assert min(e, key=e.get) == "fem-p2", e
        v = {r["operator"]: r["velocity_l2"] for r in rows
             if r["shape"] == shape and r["level"] == fin and r["mesh"] == "structured"}
        assert min(v, key=v.get) == "loop", v
    return rows


def velocity_table(rows) -> str:
    """Markdown: the velocity error of every operator and mesh family per level, each with the
    median seconds of one force evaluation, oblate / prolate."""
    levels = sorted({r["level"] for r in rows})
    out = ["| operator | mesh | " + " | ".join(
        f"level {lv} (≈ {10 * 4**lv + 2} nodes)" for lv in levels) + " |",
        "|---|---|" + "---|" * len(levels)]
    for mesh in ("structured", "gmsh", "gmsh-graded"):
        for name in OPERATORS:
            cells = []
            for lv in levels:
                sel = {r["shape"]: r for r in rows if r["mesh"] == mesh
                       and r["operator"] == name and r["level"] == lv}
                if "oblate" not in sel or "prolate" not in sel:
                    break
                o, p = sel["oblate"], sel["prolate"]
                cells.append(f"{o['velocity_l2']:.2g} / {p['velocity_l2']:.2g} "
                             f"({o['force_s']:.2g} / {p['force_s']:.2g} s)")
            if len(cells) == len(levels):
                out.append(f"| {name} | {mesh} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def _row(shape, mesh, r):
    return dict(shape=shape, mesh=mesh, operator=r.operator, level=r.level, nodes=r.n_nodes,
                force_s=r.seconds, first_call_s=r.jit_seconds, energy_err=r.energy,
                force_l2=r.force_l2, force_max=r.force_max, velocity_l2=r.velocity_l2)


def _structured_rows(shape, axes, fex, eex, levels, vel_levels, quick):
    """Every operator on the structured family; on the triaxial ellipsoid (no analytic force)
    the DOLFINx forces are compared with Loop's on the same control meshes."""
    rows, loop_forces = [], {}
    for name in OPERATORS:  # Loop first: it is the triaxial force reference
        for level in levels:
            r = operator_errors(name, axes, (level,), fex, eex,
                                velocity=(fex is not None and level in vel_levels),
                                repeat=3 if quick else 5)[0]
            row = _row(shape, "structured", r)
            if name == "loop":
                loop_forces[level] = r.force
            elif fex is None:  # triaxial: nodal difference from Loop on the same mesh
                ref = loop_force_on(ellipsoid_meshes(axes, level - (name == "fem-p2"),
                                                     2 if name == "fem-p2" else 1),
                                    loop_forces[level])
                d = np.linalg.norm(r.force - ref, axis=1)
                nrm = np.linalg.norm(ref, axis=1)
                row["force_l2"] = float(np.sqrt((d**2).mean() / (nrm**2).mean()))
                row["force_max"] = float(d.max() / nrm.max())
            rows.append(row)
    return rows


def _gmsh_rows(shape, axes, fex, eex, levels, vel_levels, quick):
    """The DOLFINx operators on the two gmsh families (same node counts)."""
    return [_row(shape, mesh, operator_errors(name, axes, (level,), fex, eex,
                                              velocity=level in vel_levels,
                                              repeat=3 if quick else 5,
                                              family=MESH_FAMILIES[mesh])[0])
            for mesh in ("gmsh", "gmsh-graded") for name in FE_OPERATORS for level in levels]


def _energy_of(name, axes, level):
    from vesifem.operators import make_operator

    m = ellipsoid_meshes(axes, level)
    op = make_operator(name, m)
    return op.energy(op.fit_control_points(np.asarray(m.points)))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("demos/output/bending"))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    main(a.out, a.quick)
