"""Boundary elements for the single-layer quadrature: one evaluator signature for all types.

An element type is a numba function

    evaluator(e, u, v, data, x_out, N_out) -> J

that, for element ``e`` at reference point (u, v), writes the surface point ``x_out`` (3,), the
values ``N_out`` (nmax,) of the density basis functions of the element's dofs ``data[1][e]``,
and returns the area element J = |x_u × x_v| (dS = J du dv on the reference triangle). ``data``
is one tuple for every type,

    (X, dofs, n_dofs, irregular, abar, limit_row, achild, tables),

X (N, 3) the node or control points, dofs (E, nmax) the element's dof (= node) indices, n_dofs
(E,) their number; the last five are the Loop recursion tables (dummies for Lagrange
elements). Provided:

* :func:`eval_lagrange` - flat 3-node (P1) or curved 6-node (P2) isoparametric triangles in
  gmsh node order, density interpolated with the same Lagrange basis;
* :func:`eval_loop` - Loop limit-surface elements, density = Σ N_a f_a over the patch
  (any element known by quadrature points, weights and basis values on the reference triangle
  fits this form).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from vesifem.geometry.arrays import kernel_input
from vesifem.loop.patches import eval_element


@nb.njit(cache=True)
def eval_lagrange(e, u, v, data, x_out, N_out):
    # scalar shape-function derivatives, no temporary arrays: this runs once per quadrature
    # point of every singular and adaptive rule, where an allocation costs more than the rest
    X = data[0]
    dofs = data[1]
    n = data[2][e]
    l0 = 1.0 - u - v
    acc = x_out  # x accumulates in x_out; the tangents in scalars below
    x_out[0] = x_out[1] = x_out[2] = 0.0
    xu0 = xu1 = xu2 = xv0 = xv1 = xv2 = 0.0
    for a in range(n):
        if n == 3:
            if a == 0:
                Na, du, dv = l0, -1.0, -1.0
            elif a == 1:
                Na, du, dv = u, 1.0, 0.0
            else:
                Na, du, dv = v, 0.0, 1.0
        else:
            if a == 0:
                Na, du, dv = l0 * (2 * l0 - 1), 1 - 4 * l0, 1 - 4 * l0
            elif a == 1:
                Na, du, dv = u * (2 * u - 1), 4 * u - 1, 0.0
            elif a == 2:
                Na, du, dv = v * (2 * v - 1), 0.0, 4 * v - 1
            elif a == 3:
                Na, du, dv = 4 * l0 * u, 4 * (l0 - u), -4 * u
            elif a == 4:
                Na, du, dv = 4 * u * v, 4 * v, 4 * u
            else:
                Na, du, dv = 4 * v * l0, -4 * v, 4 * (l0 - v)
        N_out[a] = Na
        p = dofs[e, a]
        X0, X1, X2 = X[p, 0], X[p, 1], X[p, 2]
        acc[0] += Na * X0
        acc[1] += Na * X1
        acc[2] += Na * X2
        xu0 += du * X0
        xu1 += du * X1
        xu2 += du * X2
        xv0 += dv * X0
        xv1 += dv * X1
        xv2 += dv * X2
    c0 = xu1 * xv2 - xu2 * xv1
    c1 = xu2 * xv0 - xu0 * xv2
    c2 = xu0 * xv1 - xu1 * xv0
    return np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)


@nb.njit(cache=True)
def eval_loop(e, u, v, data, x_out, N_out):
    X = data[0]
    dofs = data[1]
    n = data[2][e]
    nmax = dofs.shape[1]
    B = np.empty((6, nmax))
    if u + v <= 0.0:  # exactly at the extraordinary corner: nudge into the element
        u = 1e-14
        v = 1e-14
    eval_element(e, u, v, data[2], data[3], data[4], data[5], data[6], data[7], B)
    xu0 = xu1 = xu2 = xv0 = xv1 = xv2 = 0.0
    x_out[0] = x_out[1] = x_out[2] = 0.0
    for a in range(n):
        p = dofs[e, a]
        N_out[a] = B[0, a]
        x_out[0] += B[0, a] * X[p, 0]
        x_out[1] += B[0, a] * X[p, 1]
        x_out[2] += B[0, a] * X[p, 2]
        xu0 += B[1, a] * X[p, 0]
        xu1 += B[1, a] * X[p, 1]
        xu2 += B[1, a] * X[p, 2]
        xv0 += B[2, a] * X[p, 0]
        xv1 += B[2, a] * X[p, 1]
        xv2 += B[2, a] * X[p, 2]
    c0 = xu1 * xv2 - xu2 * xv1
    c1 = xu2 * xv0 - xu0 * xv2
    c2 = xu0 * xv1 - xu1 * xv0
    return np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)


def lagrange_data(points: np.ndarray, triangles: np.ndarray):
    """The element-data tuple of a P1 (T, 3) or P2 (T, 6) mesh (read-only arrays)."""
    tri = kernel_input(triangles, np.int64)
    E = tri.shape[0]
    return tuple(kernel_input(a, a.dtype.type) for a in (
        np.asarray(points, dtype=np.float64), tri,
        np.full(E, tri.shape[1], dtype=np.int64), -np.ones(E, dtype=np.int64),
        np.zeros((1, 1, 1)), np.zeros((1, 1)), np.zeros((1, 1, 1, 1)),
        np.zeros((6, 12, 15))))


def loop_data(points: np.ndarray, elements):
    """The element-data tuple of Loop elements (:class:`vesifem.loop.patches.LoopElements`)
    with control points ``points`` (read-only arrays)."""
    el = elements
    return tuple(kernel_input(a, np.asarray(a).dtype.type) for a in (
        np.asarray(points, dtype=np.float64), el.patch, el.patch_size, el.irregular, el.abar,
        el.limit_row, el.achild, el.tables))


#: Element type ids understood by :func:`element_eval`.
LAGRANGE, LOOP = 0, 1


@nb.njit(cache=True, inline="always")
def element_eval(kind, e, u, v, data, x_out, N_out):
    """The evaluator of element type ``kind`` (LAGRANGE or LOOP)."""
    if kind == LOOP:
        return eval_loop(e, u, v, data, x_out, N_out)
    return eval_lagrange(e, u, v, data, x_out, N_out)
