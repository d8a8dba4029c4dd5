"""Shape measures of the paper as pure functions of (points, triangles).

Everything is computed from surface integrals by the divergence theorem (the enclosed region is
a homogeneous body):

    V = (1/3)∫ x·n dS,  ∫_V x_i dV = (1/4)∫ x_i (x·n) dS,  ∫_V x_i x_j dV = (1/5)∫ x_i x_j (x·n) dS,

with basix quadrature on each (flat or 6-node curved) triangle that is exact for these
integrands on flat triangles (degree 3) and on the quadratic geometry (degree 8).

The inertia-equivalent ellipsoid: a homogeneous ellipsoid with semi-axes l_i along its principal
directions has second moments (about its centroid) V l_i²/5, so l_i = √(5 λ_i / V) with λ_i the
eigenvalues of the centred second-moment tensor. As in the paper the axes are rescaled so that
L1 L2 L3 = R0³ (R0 = (3V/4π)^(1/3)); β = Π(L_i/R0 - 1) is > 0 for prolate and < 0 for oblate
shapes.

The shear-plane measures use the x-y block of the centred second-moment tensor: its eigenvalues
give the two axes La >= Lb of the shape's projection onto the shear plane (the principal axes
that lie in, or closest to, the x-y plane; exactly those when one principal axis is along z, as
for every shape symmetric under z -> -z), D_xy = (La - Lb)/(La + Lb), and its major eigenvector
gives the inclination θ in (-π/2, π/2] measured from the flow direction x toward y. For a flat
oblate lying on the wall (short axis along y) La is its long axis and Lb its short one, and
θ = 0 (the long axis is degenerate in 3D, but not in the shear plane).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vesifem.conventions import WALL_AXIS
from vesifem.geometry.reference import lagrange_basis, triangle_quadrature


@dataclass(frozen=True)
class ShapeMeasures:
    """Shape measures of a closed surface (lengths in the mesh's units).

    Attributes:
        area: surface area S.
        volume: enclosed volume V.
        reduced_volume: v = V / (4π/3 (S/4π)^(3/2)).
        centroid: (3,) centroid of the enclosed volume.
        axes: (3,) L1 >= L2 >= L3 of the inertia-equivalent ellipsoid, L1 L2 L3 = R0³.
        beta: Π(L_i/R0 - 1).
        theta: inclination (radians) of the long axis in the x-y plane, from x toward y.
        taylor_dxy: (La - Lb)/(La + Lb) in the shear plane.
        height: centroid height above the wall y = 0 (the centroid's y).
        r0: R0 = (3V/4π)^(1/3).
        principal_axes: (3, 3) unit principal directions, column i belongs to axes[i].
        second_moment: (3, 3) ∫_V (x - c)(x - c)ᵀ dV.
    """

    area: float
    volume: float
    reduced_volume: float
    centroid: np.ndarray
    axes: np.ndarray
    beta: float
    theta: float
    taylor_dxy: float
    height: float
    r0: float
    principal_axes: np.ndarray
    second_moment: np.ndarray


def _element_geometry(points: np.ndarray, triangles: np.ndarray, degree: int):
    """Quadrature points x (T, q, 3) and area vectors w·(x_r × x_s) (T, q, 3)."""
    order = 1 if triangles.shape[1] == 3 else 2
    qp, qw = triangle_quadrature(degree)
    N, dN = lagrange_basis(order, qp)
    X = points[triangles]  # (T, n, 3)
    x = np.einsum("qn,tnk->tqk", N, X)
    xr = np.einsum("qn,tnk->tqk", dN[:, 0], X)
    xs = np.einsum("qn,tnk->tqk", dN[:, 1], X)
    return x, np.cross(xr, xs) * qw[None, :, None]


def surface_moments(points: np.ndarray, triangles: np.ndarray):
    """Area, volume, first and second volume moments about ``points.mean(0)``.

    Returns:
        (area, volume, m1 (3,), m2 (3, 3), origin (3,)); m1 and m2 are about ``origin``.
    """
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    origin = pts.mean(axis=0)
    p = pts - origin
    degree = 3 if tri.shape[1] == 3 else 8
    x, nda = _element_geometry(p, tri, degree)
    area = float(np.linalg.norm(nda, axis=2).sum())
    xn = np.einsum("tqk,tqk->tq", x, nda)
    volume = float(xn.sum() / 3.0)
    m1 = np.einsum("tqi,tq->i", x, xn) / 4.0
    m2 = np.einsum("tqi,tqj,tq->ij", x, x, xn) / 5.0
    return area, volume, m1, m2, origin


def _flat_normals(P: np.ndarray, flat: np.ndarray):
    """Corners p0, p1, p2 (T, 3) of the flat triangles, about the points' mean, and
    n = (p1 - p0) × (p2 - p0) (T, 3): twice the area vector."""
    Q = P - P.mean(axis=0)
    p0, p1, p2 = Q[flat[:, 0]], Q[flat[:, 1]], Q[flat[:, 2]]
    return p0, p1, p2, np.cross(p1 - p0, p2 - p0)


def _flat_area_volume(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray,
                      n: np.ndarray) -> tuple[float, float]:
    """Area ½Σ|n| and volume Σ c·n/6 of flat triangles, c = (p0 + p1 + p2)/3 (x·n̂ is
    constant on a flat triangle, so (1/3)∫x·n dS = c·n/6: what the degree-3 rule of
    :func:`surface_moments` gives, without the quadrature); per-triangle terms summed
    pairwise (numpy's sum), as that rule's."""
    return (0.5 * float(np.sqrt(np.einsum("tk,tk->t", n, n)).sum()),
            float(np.einsum("tk,tk->t", p0 + p1 + p2, n).sum()) / 18.0)


def area_volume(points: np.ndarray, triangles: np.ndarray) -> tuple[float, float]:
    """Surface area and enclosed volume (flat or 6-node triangles)."""
    tri = np.asarray(triangles, dtype=np.int64)
    if tri.shape[1] == 3:
        return _flat_area_volume(*_flat_normals(np.asarray(points, dtype=np.float64), tri))
    a, v, _, _, _ = surface_moments(points, tri)
    return a, v


def flat_triangles(triangles: np.ndarray) -> np.ndarray:
    """(T', 3) flat triangles through the nodes: the triangles themselves (3-node), or each
    6-node triangle split at its edge nodes into four."""
    tri = np.asarray(triangles)
    if tri.shape[1] == 3:
        return tri
    return np.concatenate([tri[:, [0, 3, 5]], tri[:, [3, 1, 4]], tri[:, [5, 4, 2]],
                           tri[:, [3, 4, 5]]])


def scatter_add(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """out[index[k]] += values[k]: (n,) for values (K,), (n, m) for values (K, m), by
    ``np.bincount`` per column (several times faster than ``np.add.at``, which cost 15 % of
    the demo run in the area and volume gradients)."""
    index = np.asarray(index, dtype=np.int64).ravel()
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        return np.bincount(index, weights=values, minlength=n)
    return np.stack([np.bincount(index, weights=values[:, c], minlength=n)
                     for c in range(values.shape[1])], axis=1)


def _scatter(flat: np.ndarray, parts, n_points: int) -> np.ndarray:
    """(n_points, 3) Σ over triangles and corners k of parts[k] (T, 3) at node flat[:, k]."""
    return scatter_add(flat.T.ravel(), np.concatenate(parts), n_points)


def _flat_gradients(p0, p1, p2, n, flat: np.ndarray, n_points: int):
    """∂A/∂P and ∂V/∂P (n_points, 3) from the corners and n of :func:`_flat_normals`."""
    nh = n / np.linalg.norm(n, axis=1)[:, None]
    corners = ((p0, p1, p2), (p1, p2, p0), (p2, p0, p1))
    gA = _scatter(flat, [0.5 * np.cross(b - c, nh) for _, b, c in corners], n_points)
    gV = _scatter(flat, [np.cross(b, c) / 6.0 for _, b, c in corners], n_points)
    return gA, gV


def area_volume_gradients(P: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """∂A/∂P and ∂V/∂P (N, 3) of the flat triangulation ``flat`` (T, 3) through points P:
    ∂a/∂p0 = ½ (p1 - p2) × n̂ and ∂V/∂p0 = (p1 × p2)/6 per triangle, cyclically (about the
    points' mean: the gradient of a closed surface's volume does not depend on the origin)."""
    P = np.asarray(P, dtype=np.float64)
    flat = np.asarray(flat, dtype=np.int64)
    p0, p1, p2, n = _flat_normals(P, flat)
    return _flat_gradients(p0, p1, p2, n, flat, P.shape[0])


def area_volume_with_gradients(P: np.ndarray, triangles: np.ndarray):
    """(A, V, ∂A/∂P, ∂V/∂P): area and volume of the actual (flat or 6-node) triangles and the
    gradients of their :func:`flat_triangles` (exact for flat meshes)."""
    P = np.asarray(P, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    if tri.shape[1] == 3:  # one set of cross products for all four
        p0, p1, p2, n = _flat_normals(P, tri)
        return (*_flat_area_volume(p0, p1, p2, n),
                *_flat_gradients(p0, p1, p2, n, tri, P.shape[0]))
    A, V = area_volume(P, tri)
    return (A, V, *area_volume_gradients(P, flat_triangles(tri)))


def measures(points: np.ndarray, triangles: np.ndarray) -> ShapeMeasures:
    """All shape measures of the closed surface (points (N, 3), triangles (T, 3) or (T, 6)).

    See the module docstring for the definitions. Invariant under translations along x and z
    (``height`` changes with y, as it should) and under renumbering of nodes and triangles.
    """
    area, volume, m1, m2, origin = surface_moments(points, triangles)
    if not volume > 0:
        raise ValueError(f"enclosed volume {volume:.6g} <= 0: is the mesh inward oriented?")
    c_rel = m1 / volume
    second = m2 - volume * np.outer(c_rel, c_rel)
    second = 0.5 * (second + second.T)
    lam, vec = np.linalg.eigh(second)
    lam, vec = lam[::-1], vec[:, ::-1]
    ell = np.sqrt(np.maximum(5.0 * lam / volume, 0.0))
    r0 = (3.0 * volume / (4.0 * np.pi)) ** (1.0 / 3.0)
    scale = (r0**3 / np.prod(ell)) ** (1.0 / 3.0)
    L = ell * scale
    beta = float(np.prod(L / r0 - 1.0))
    # shear plane (x-y) block
    blk = second[:2, :2]
    mu, w = np.linalg.eigh(blk)
    la, lb = np.sqrt(np.maximum(5.0 * mu[::-1] / volume, 0.0))
    dxy = float((la - lb) / (la + lb))
    major = w[:, 1]
    theta = float(np.arctan2(major[1], major[0]))
    if theta <= -np.pi / 2:
        theta += np.pi
    elif theta > np.pi / 2:
        theta -= np.pi
    centroid = origin + c_rel
    v_red = volume / (4.0 * np.pi / 3.0 * (area / (4.0 * np.pi)) ** 1.5)
    return ShapeMeasures(
        area=area,
        volume=volume,
        reduced_volume=float(v_red),
        centroid=centroid,
        axes=L,
        beta=beta,
        theta=theta,
        taylor_dxy=dxy,
        height=float(centroid[WALL_AXIS]),
        r0=float(r0),
        principal_axes=vec,
        second_moment=second,
    )
