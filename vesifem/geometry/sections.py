"""Plane sections of a triangulated surface (the cross-sections of the paper's Figs. 2 and 5)."""

from __future__ import annotations

import numpy as np


def plane_section(points: np.ndarray, triangles: np.ndarray, origin: np.ndarray,
                  normal: np.ndarray) -> np.ndarray:
    """Segments where the plane through ``origin`` with ``normal`` cuts the flat triangles.

    Args:
        points: (N, 3) vertex positions.
        triangles: (T, 3) vertex indices (the corners of a P2 mesh).
        origin: (3,) a point of the plane.
        normal: (3,) its normal (any length).

    Returns:
        (S, 2, 3) segment end points, one segment per triangle whose corners lie strictly on
        both sides (a vertex exactly on the plane counts as above it, so that no segment is
        counted twice and none degenerates).
    """
    P = np.asarray(points, float)
    tri = np.asarray(triangles)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    d = (P - np.asarray(origin, float)) @ n
    side = d[tri] >= 0.0  # (T, 3)
    cut = side.any(axis=1) & ~side.all(axis=1)
    tri, side = tri[cut], side[cut]
    segs = np.empty((tri.shape[0], 2, 3))
    for k, (t, s) in enumerate(zip(tri, side, strict=True)):
        ends = []
        for a, b in ((0, 1), (1, 2), (2, 0)):
            if s[a] != s[b]:
                i, j = t[a], t[b]
                w = d[i] / (d[i] - d[j])
                ends.append(P[i] + w * (P[j] - P[i]))
        segs[k] = ends
    return segs
