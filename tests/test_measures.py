"""Shape measures: convergence to exact ellipsoid values, signs, rotations and invariances."""

import numpy as np
import pytest
from conftest import fit_order, random_rotation

from vesifem.geometry import SurfaceMesh, ellipsoid_mesh, icosphere, map_to_ellipsoid, measures


def exact_ellipsoid(axes):
    """Exact area (numerical quadrature of the parametrisation), volume and equivalent axes."""
    a, b, c = axes
    t, w = np.polynomial.legendre.leggauss(200)
    th = 0.5 * np.pi * (t + 1)
    ph = np.pi * (t + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    W = np.outer(w, w) * 0.5 * np.pi * np.pi
    dA = np.sqrt((b * c * np.sin(T) ** 2 * np.cos(P)) ** 2
                 + (a * c * np.sin(T) ** 2 * np.sin(P)) ** 2
                 + (a * b * np.sin(T) * np.cos(T)) ** 2)
    area = float((W * dA).sum())
    vol = 4 * np.pi / 3 * a * b * c
    r0 = (a * b * c) ** (1 / 3)
    return area, vol, np.sort(np.array(axes) / (a * b * c / r0**3) ** (1 / 3))[::-1]


def test_measures_converge_second_order():
    axes = np.array([1.6, 1.1, 0.57])
    area, vol, L = exact_ellipsoid(axes)
    h, ea, ev, el, eb = [], [], [], [], []
    beta_exact = np.prod(L / (vol * 3 / (4 * np.pi)) ** (1 / 3) - 1)
    for level in (2, 3, 4, 5):
        m = map_to_ellipsoid(icosphere(level), axes)
        s = measures(m.points, m.triangles)
        e = m.topology.edges
        h.append(np.linalg.norm(m.points[e[:, 0]] - m.points[e[:, 1]], axis=1).max())
        ea.append(abs(s.area - area) / area)
        ev.append(abs(s.volume - vol) / vol)
        el.append(np.abs(s.axes - L).max())
        eb.append(abs(s.beta - beta_exact))
    for err in (ea, ev, el, eb):
        assert fit_order(h, err) > 1.8, (h, err)
    assert ea[-1] < 2e-3 and ev[-1] < 2e-3 and el[-1] < 2e-3


def test_order2_measures_more_accurate():
    axes = np.array([1.6, 1.1, 0.57])
    area, vol, _ = exact_ellipsoid(axes)
    for level in (2, 3):
        m1 = ellipsoid_mesh(level, axes)
        m2 = ellipsoid_mesh(level, axes, order=2)
        s1, s2 = measures(m1.points, m1.triangles), measures(m2.points, m2.triangles)
        assert abs(s2.volume - vol) < 0.05 * abs(s1.volume - vol)
        assert abs(s2.area - area) < 0.05 * abs(s1.area - area)


def test_beta_sign_and_reduced_volume():
    ob = map_to_ellipsoid(icosphere(3), [1.4, 1.4, 0.5])
    pr = map_to_ellipsoid(icosphere(3), [0.7, 0.7, 2.0])
    sp = icosphere(3)
    so, spr, ss = (measures(m.points, m.triangles) for m in (ob, pr, sp))
    assert so.beta < 0 < spr.beta
    assert abs(ss.beta) < 1e-9
    assert ss.reduced_volume == pytest.approx(1.0, abs=3e-3)
    assert np.prod(so.axes) == pytest.approx(so.r0**3, rel=1e-12)


@pytest.mark.parametrize("angle", [0.0, 0.3, -0.6, 1.2])
def test_inclination_of_rotated_ellipsoid(angle):
    axes = [1.8, 0.9, 0.7]
    m = map_to_ellipsoid(icosphere(4), axes)
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    r = measures(m.points @ R.T, m.triangles)
    assert r.theta == pytest.approx(angle, abs=1e-10)
    assert r.taylor_dxy == pytest.approx((1.8 - 0.9) / (1.8 + 0.9), abs=2e-3)


def test_oblate_on_wall_dxy_uses_long_and_short_axes():
    m = map_to_ellipsoid(icosphere(4), [1.5, 0.45, 1.5])
    m = m.with_points(m.points + [0.0, 1.1, 0.0])
    s = measures(m.points, m.triangles)
    assert s.height == pytest.approx(1.1, abs=1e-12)
    assert abs(s.theta) < 1e-8
    assert s.taylor_dxy == pytest.approx((1.5 - 0.45) / (1.5 + 0.45), abs=3e-3)


def test_invariances(rng):
    m = map_to_ellipsoid(icosphere(3), [1.3, 0.8, 0.6])
    R = random_rotation(rng)
    m = m.with_points(m.points @ R.T)
    base = measures(m.points, m.triangles)
    shifted = measures(m.points + [3.0, 0.0, -2.0], m.triangles)
    for f in ("area", "volume", "reduced_volume", "beta", "theta", "taylor_dxy", "height"):
        assert getattr(shifted, f) == pytest.approx(getattr(base, f), rel=1e-11, abs=1e-12)
    assert np.allclose(shifted.axes, base.axes, rtol=1e-11)
    # renumber nodes and triangles, rotate corners within triangles
    perm = rng.permutation(m.n_points)
    inv = np.argsort(perm)
    tri = inv[np.asarray(m.triangles)][rng.permutation(m.n_triangles)]
    tri = np.roll(tri, 1, axis=1)
    mm = SurfaceMesh(np.asarray(m.points)[perm], tri)
    ren = measures(mm.points, mm.triangles)
    for f in ("area", "volume", "beta", "theta", "taylor_dxy", "height"):
        assert getattr(ren, f) == pytest.approx(getattr(base, f), rel=1e-11, abs=1e-12)
    assert np.allclose(ren.centroid, base.centroid, atol=1e-12)


def test_flat_area_volume_in_closed_form_equal_the_quadrature(rng):
    """On flat triangles the area ½Σ|n| and volume Σ c·n/6 (no quadrature) equal the degree-3
    rule of surface_moments to rounding, and the gradients' scatter by bincount equals
    np.add.at."""
    from vesifem.geometry.measures import (
        area_volume,
        area_volume_with_gradients,
        scatter_add,
        surface_moments,
    )

    m = icosphere(2)
    P = np.asarray(m.points) * [1.3, 1.0, 0.7] + 0.02 * rng.standard_normal((m.n_points, 3))
    a, v, _, _, _ = surface_moments(P, m.triangles)
    assert area_volume(P, m.triangles) == pytest.approx((a, v), rel=1e-14)
    A, V, _, _ = area_volume_with_gradients(P, m.triangles)
    assert (A, V) == pytest.approx((a, v), rel=1e-14)
    idx = rng.integers(0, 50, size=400)
    vals = rng.standard_normal((400, 3))
    ref = np.zeros((50, 3))
    np.add.at(ref, idx, vals)
    assert np.allclose(scatter_add(idx, vals, 50), ref, rtol=1e-14, atol=1e-14)
    ref1 = np.zeros(50)
    np.add.at(ref1, idx, vals[:, 0])
    assert np.allclose(scatter_add(idx, vals[:, 0], 50), ref1, rtol=1e-14, atol=1e-14)
