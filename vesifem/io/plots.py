"""PNG plots of a run's diagnostics (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_diagnostics(diag: dict, out, time_label: str = "t") -> list[Path]:
    """β(t), h(t), θ(t), D_xy(t) and energy(t) as PNG files in ``out``; returns the paths."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    t = np.asarray(diag["t"])
    written = []
    for key, label in (("beta", "β"), ("height", "h / R0"), ("theta", "θ [rad]"),
                       ("taylor_dxy", "D_xy"), ("energy", "E / κ")):
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        ax.plot(t, diag[key], "-", lw=1.5)
        if key == "beta":
            ax.axhline(0.0, color="0.6", lw=0.8)
        ax.set_xlabel(time_label)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out / f"{key}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)
    return written


#: the three planes of the paper's snapshots: (name, normal axis, horizontal, vertical axis)
SECTION_PLANES = (("Z-Y", 0, 2, 1), ("X-Z", 1, 0, 2), ("X-Y", 2, 0, 1))


def frames_at(run_dir, times: list[float]) -> list[tuple[float, Path]]:
    """(frame time, frame path) of the run's VTU frame nearest to each requested time
    (reported units), from ``vesicle.vtu.series``.

    Raises:
        FileNotFoundError: the run wrote no frames (``[output] vtu = false``).
    """
    import json

    run_dir = Path(run_dir)
    series = run_dir / "vesicle.vtu.series"
    if not series.is_file():
        raise FileNotFoundError(f"{run_dir} has no frames (vesicle.vtu.series): the run needs "
                                "[output] vtu = true")
    files = json.loads(series.read_text())["files"]
    ft = np.array([f["time"] for f in files], float)
    return [(float(ft[i]), run_dir / files[i]["name"])
            for i in (int(np.argmin(np.abs(ft - t))) for t in times)]


def plot_snapshots(run_dir, times: list[float], out=None, time_label: str = "t") -> Path:
    """Cross-sections of the shape through its centroid in the Z–Y, X–Z and X–Y planes (rows)
    at the frames nearest to ``times`` (columns), as in the paper's Figs. 2 and 5; the wall
    y = 0 is drawn where it is in view. Returns the PNG path (``out`` or RUN/snapshots.png)."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from vesifem.geometry import measures
    from vesifem.geometry.sections import plane_section
    from vesifem.io import read_mesh

    run_dir = Path(run_dir)
    picked = frames_at(run_dir, times)
    fig, axes = plt.subplots(3, len(picked), figsize=(2.2 * len(picked), 6.6), squeeze=False)
    names = "XYZ"
    shapes = [read_mesh(path)[0] for _, path in picked]
    # one scale for every panel: the largest distance of a node from its centroid
    half = 1.1 * max(float(np.linalg.norm(np.asarray(m.points) - measures(
        np.asarray(m.points), np.asarray(m.corners)).centroid, axis=1).max()) for m in shapes)
    for col, ((t, _), mesh) in enumerate(zip(picked, shapes, strict=True)):
        P, tri = np.asarray(mesh.points), np.asarray(mesh.corners)
        c = measures(P, tri).centroid
        for row, (name, axis, h, v) in enumerate(SECTION_PLANES):
            ax = axes[row, col]
            normal = np.eye(3)[axis]
            seg = plane_section(P, tri, c, normal)[:, :, [h, v]]
            ax.add_collection(LineCollection(list(seg), colors="k", linewidths=1.0))
            ax.set_xlim(c[h] - half, c[h] + half)
            ax.set_ylim(c[v] - half, c[v] + half)
            if v == 1:
                ax.axhline(0.0, color="0.5", lw=2)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            if row == 0:
                ax.set_title(f"{time_label} = {t:g}", fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{name}: {names[v]}", fontsize=8)
            ax.set_xlabel(names[h], fontsize=7)
    fig.tight_layout()
    path = Path(out) if out is not None else run_dir / "snapshots.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
