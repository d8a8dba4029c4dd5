"""Mesh and point-data I/O through meshio (.vtu, .xdmf and every format meshio knows)."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import meshio
import numpy as np

from vesifem.geometry.mesh import MeshError, SurfaceMesh

_CELL_TYPE = {3: "triangle", 6: "triangle6"}  # meshio's triangle6 node order is gmsh's


def to_meshio(mesh: SurfaceMesh, point_data: dict[str, np.ndarray] | None = None,
              field_data: dict | None = None) -> meshio.Mesh:
    pd = {k: np.asarray(v, dtype=np.float64) for k, v in (point_data or {}).items()}
    for k, v in pd.items():
        if v.shape[0] != mesh.n_points:
            raise ValueError(f"point data {k!r} has {v.shape[0]} rows, the mesh {mesh.n_points}")
    return meshio.Mesh(np.asarray(mesh.points), [(_CELL_TYPE[mesh.triangles.shape[1]],
                                                   np.asarray(mesh.triangles))],
                       point_data=pd, field_data=field_data or {})


def write_mesh(path, mesh: SurfaceMesh, point_data: dict[str, np.ndarray] | None = None) -> Path:
    """Write a mesh (and optional point data, arrays with one row per node) with meshio.

    The format follows the suffix (.vtu, .xdmf, .msh, ...). The file is written to a
    temporary name first and renamed, so a reader never sees a half-written file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    m = to_meshio(mesh, point_data)
    kwargs: dict[str, object] = {}
    if path.suffix == ".xdmf":
        kwargs["data_format"] = "XML"  # self-contained: no separate .h5 file to keep in sync
    elif path.suffix == ".vtu":
        kwargs["binary"] = True
    meshio.write(tmp, m, **kwargs)
    tmp.replace(path)
    return path


def _meshio_read(path: Path) -> meshio.Mesh:
    """meshio.read, with its failures as MeshError: for a file it cannot parse, meshio prints
    to stdout/stderr and calls sys.exit(1) (5.x); both are captured here."""
    if not path.is_file():
        raise MeshError(f"{path}: no such file")
    text = io.StringIO()
    try:
        with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
            return meshio.read(path)
    except SystemExit:
        raise MeshError(f"{path}: cannot read it as a mesh") from None
    except Exception as exc:  # meshio raises ReadError, ValueError, KeyError, ... by format
        raise MeshError(f"{path}: cannot read it as a mesh ({type(exc).__name__}: {exc})") \
            from None


def read_mesh(path) -> tuple[SurfaceMesh, dict[str, np.ndarray]]:
    """Read a surface mesh and its point data; the triangles are validated by SurfaceMesh.

    Raises:
        MeshError: no such file, not a mesh, not exactly one block of 3- or 6-node triangles,
            or triangles that do not make a valid closed surface.
    """
    m = _meshio_read(Path(path))
    blocks = [c for c in m.cells if c.type in ("triangle", "triangle6")]
    if len(blocks) != 1:
        raise MeshError(f"{path}: expected one block of triangles, found "
                        f"{[c.type for c in m.cells]}")
    tri = np.asarray(blocks[0].data, dtype=np.int64)
    used = np.unique(tri)
    pts = np.asarray(m.points, dtype=np.float64)
    if pts.shape[1] == 2:
        pts = np.hstack([pts, np.zeros((pts.shape[0], 1))])
    pd = {k: np.asarray(v) for k, v in m.point_data.items()}
    if used.size != pts.shape[0]:  # drop nodes not used by the triangles (e.g. gmsh leftovers)
        remap = -np.ones(pts.shape[0], dtype=np.int64)
        remap[used] = np.arange(used.size)
        tri, pts = remap[tri], pts[used]
        pd = {k: v[used] for k, v in pd.items()}
    return SurfaceMesh(pts, tri), pd
