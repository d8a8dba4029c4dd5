"""The one single-layer quadrature loop, with pluggable Green's function and element type.

For every target x_i and element e it computes ∫_e G(x_i, y) N_a(y) dS(y) for the element's
density basis functions N_a, choosing the rule by r = d / D_e, d = distance(x_i, c_e) the
distance to the element's centre (``distance`` of the Green's function) and D_e the element's
diameter:

* singular (x_i is a node of e): the reference triangle is split at the target's reference
  point into one to three sub-triangles with the target as a vertex, each mapped from the unit
  square by the Duffy transformation ξ = ξ_t + s[(P_k - ξ_t) + t(P_k+1 - P_k)], whose Jacobian
  s·|det| cancels the 1/r singularity; n_duffy × n_duffy Gauss-Legendre points, except on
  flat 3-node triangles, where the free-space integrand is linear in s: n_duffy angular
  points times 1 radial point in free space (exact) and, at the wall, ``n_duffy_flat_radial``
  where the target's image is at least :data:`FLAT_RADIAL_IMAGE_RATIO` diameters away;
* near (r < near_ratio): adaptive subdivision of the reference triangle into four, recursively,
  until every leaf is farther than near_ratio times its own size from the singularity (or the
  depth reaches max_depth); the leaf rule on each leaf;
* intermediate (near_ratio <= r < far_ratio): the precomputed ``mid`` rule;
* far (r >= far_ratio): the precomputed ``far`` rule, evaluated as point sources shared
  between elements (:func:`far_sources`): where an element type has a degree-2 rule whose
  points neighbours share (flat P1 triangles: the edge midpoints, one source per edge, 3N in
  all), the kernel is evaluated once per shared point, otherwise once per element point
  (6N for basix's interior 3-point rule). The far field is 80-90 % of the kernel
  evaluations, so the loop evaluates it with the structure-of-arrays
  :func:`vesifem.bem.green.green_block` (SIMD) at all sources, leaves out the sources'
  shares of the target's near elements, and gathers each dof's columns from its sources
  (one write per column). The other rules go element by element, over the elements within
  ``far_ratio`` diameters (listed per target first), but do not evaluate the kernel
  themselves: each puts its points (position, weight w J, basis values, the element's slot)
  into a batch of :data:`BATCH` points, which the same block kernel evaluates when it is full,
  and each point's w J N_a G(x, p) is added to its element's block; the blocks then go to
  the matrix rows (or the velocity) once per element (README, "The other rules batched":
  with the scalar kernel per point the intermediate rule cost ≈ 140 ns a point, batched
  ≈ 45–60).

The same loop assembles the dense matrix (``density`` None) or applies the operator to a density
without storing it.

The Green's function and the element type are plugged in by id (``green`` = OSEEN or BLAKE of
:mod:`vesifem.bem.green`, ``element`` = LAGRANGE or LOOP of :mod:`vesifem.bem.elements`): every
kernel has the signature ``green(x, y, out)`` and every element type the evaluator signature,
and one loop serves all of them. They are passed as ids, not as function objects, because
numba cannot cache a function that takes other jitted functions as arguments across processes
(measured: 9 s of recompilation in every new process, per kernel), while the id-dispatched loop
is compiled once and loaded from numba's cache afterwards.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from vesifem.bem.elements import element_eval
from vesifem.bem.green import OSEEN, green_block, oseen_distance
from vesifem.conventions import WALL_AXIS

#: sources per block of far-field kernel evaluations (the applied operator keeps one block,
#: 9 x 384 doubles of scratch per thread: 28 kB, in the L1/L2 caches; the matrix keeps all)
FAR_CHUNK = 384


#: points per batch of the other rules (intermediate, adaptive, singular): each rule puts its
#: points (position, weight, basis values) into a per-target batch, evaluated by the block
#: kernel when full and at the end; the batch (4 + nmax + 2 values a point, 9 kernel values)
#: stays in the L1/L2 caches
BATCH = 256


@nb.njit(cache=True, inline="always")
def _new_batch(nmax):
    """An empty batch: points (4, BATCH) (rows x, y, z and the weight, the layout of
    ``green_block``), basis values (BATCH, nmax), slot and basis count per point, the count
    of points (1,), kernel values (9, BATCH)."""
    return (np.empty((4, BATCH)), np.empty((BATCH, nmax)), np.empty(BATCH, dtype=np.int64),
            np.empty(BATCH, dtype=np.int64), np.zeros(1, dtype=np.int64),
            np.empty((9, BATCH)))


@nb.njit(cache=True, boundscheck=False)
def _evaluate_batch(green, x, batch, acc):
    """acc[slot, a] += w N_a G(x, p) for every point of the batch (acc (slots, nmax, 3, 3)),
    by the block kernel; empties the batch."""
    pts, basis, slot, nb_, count, g = batch
    k = count[0]
    green_block(green, x, pts, 0, k, g, 0)
    for j in range(k):
        s = slot[j]
        for a in range(nb_[j]):
            c = basis[j, a]
            acc[s, a, 0, 0] += c * g[0, j]
            acc[s, a, 0, 1] += c * g[1, j]
            acc[s, a, 0, 2] += c * g[2, j]
            acc[s, a, 1, 0] += c * g[3, j]
            acc[s, a, 1, 1] += c * g[4, j]
            acc[s, a, 1, 2] += c * g[5, j]
            acc[s, a, 2, 0] += c * g[6, j]
            acc[s, a, 2, 1] += c * g[7, j]
            acc[s, a, 2, 2] += c * g[8, j]
    count[0] = 0


@nb.njit(cache=True, inline="always")
def _push(green, x, batch, acc, s, y, w, N, n):
    """Add the point y (3,) with weight w and basis values N[:n] to the batch, for slot s of
    ``acc``; evaluate the batch when it is full."""
    pts, basis, slot, nb_, count, _ = batch
    k = count[0]
    pts[0, k], pts[1, k], pts[2, k], pts[3, k] = y[0], y[1], y[2], w
    for a in range(n):
        basis[k, a] = N[a]
    slot[k] = s
    nb_[k] = n
    count[0] = k + 1
    if k + 1 == BATCH:
        _evaluate_batch(green, x, batch, acc)


@nb.njit(cache=True, inline="always")
def _push_rule(green, x, batch, acc, s, rule, e, n, counts_i, which):
    """Add the points of a tabulated rule (pos (E, q, 3), wJ (E, q), N (E, q, nmax)) on
    element e to the batch, for slot s of ``acc`` (the rule's count: counts_i[which])."""
    pos, wj, N = rule
    pts, basis, slot, nb_, count, _ = batch
    nq = wj.shape[1]
    counts_i[which] += nq
    for q in range(nq):
        k = count[0]
        pts[0, k] = pos[e, q, 0]
        pts[1, k] = pos[e, q, 1]
        pts[2, k] = pos[e, q, 2]
        pts[3, k] = wj[e, q]
        for a in range(n):
            basis[k, a] = N[e, q, a]
        slot[k] = s
        nb_[k] = n
        count[0] = k + 1
        if k + 1 == BATCH:
            _evaluate_batch(green, x, batch, acc)


@nb.njit(cache=True, inline="always")
def _flush(loc, dofs_e, n, matrix_mode, density, scale, rows, u):
    """Add ``scale`` times an element's block loc (nmax, 3, 3) to the target's rows (3, 3N) of
    the matrix, or apply it to the density and add to the target's velocity u (3,)."""
    if matrix_mode:
        for a in range(n):
            col = 3 * dofs_e[a]
            for k in range(3):
                for m in range(3):
                    rows[k, col + m] += scale * loc[a, k, m]
    else:
        for a in range(n):
            p = dofs_e[a]
            f0, f1, f2 = density[p, 0], density[p, 1], density[p, 2]
            for k in range(3):
                u[k] += scale * (loc[a, k, 0] * f0 + loc[a, k, 1] * f1 + loc[a, k, 2] * f2)


@nb.njit(cache=True, parallel=True)
def tabulate(element, data, pts, wts):
    """Positions (E, q, 3), weights w·J (E, q) and basis values (E, q, nmax) of a rule."""
    dofs = data[1]
    E, nmax = dofs.shape
    q = pts.shape[0]
    pos = np.zeros((E, q, 3))
    wj = np.zeros((E, q))
    N = np.zeros((E, q, nmax))
    for e in nb.prange(E):
        x = np.empty(3)
        b = np.zeros(nmax)
        for k in range(q):
            J = element_eval(element, e, pts[k, 0], pts[k, 1], data, x, b)
            pos[e, k] = x
            wj[e, k] = wts[k] * J
            N[e, k] = b
    return pos, wj, N


@nb.njit(cache=True, inline="always")
def _regular_block(green, element, data, x, e, centre, diam, far_rule, mid_rule, leaf_pts,
                   leaf_w, far_ratio, near_ratio, max_depth, batch, acc, slot, y, b, stack,
                   depth, counts_i):
    """Put the points of ∫_e G(x, y) N_a(y) dS(y) for a target x that is not on element e,
    by the far, intermediate or adaptive rule (module docstring), into the batch for
    ``acc[slot]`` (nmax, 3, 3)."""
    nl = leaf_pts.shape[0]
    n = data[2][e]
    r = oseen_distance(x, centre[e]) / diam[e]
    if r >= far_ratio:
        _push_rule(green, x, batch, acc, slot, far_rule, e, n, counts_i, 0)
    elif r >= near_ratio:
        _push_rule(green, x, batch, acc, slot, mid_rule, e, n, counts_i, 1)
    else:
        stack[0, 0, 0], stack[0, 0, 1] = 0.0, 0.0
        stack[0, 1, 0], stack[0, 1, 1] = 1.0, 0.0
        stack[0, 2, 0], stack[0, 2, 1] = 0.0, 1.0
        depth[0] = 0
        top = 1
        while top > 0:
            top -= 1
            a0, a1 = stack[top, 0, 0], stack[top, 0, 1]
            b0, b1 = stack[top, 1, 0], stack[top, 1, 1]
            c0, c1 = stack[top, 2, 0], stack[top, 2, 1]
            dep = depth[top]
            area2 = abs((b0 - a0) * (c1 - a1) - (c0 - a0) * (b1 - a1))  # 2 × ref. area
            size = diam[e] * np.sqrt(area2)
            element_eval(element, e, (a0 + b0 + c0) / 3.0, (a1 + b1 + c1) / 3.0, data, y, b)
            if dep < max_depth and oseen_distance(x, y) < near_ratio * size:
                m0, m1 = 0.5 * (a0 + b0), 0.5 * (a1 + b1)  # mid (a, b)
                n0, n1 = 0.5 * (b0 + c0), 0.5 * (b1 + c1)  # mid (b, c)
                o0, o1 = 0.5 * (c0 + a0), 0.5 * (c1 + a1)  # mid (c, a)
                for (p0, p1, q0, q1, t0, t1) in (
                        (a0, a1, m0, m1, o0, o1), (m0, m1, b0, b1, n0, n1),
                        (o0, o1, n0, n1, c0, c1), (m0, m1, n0, n1, o0, o1)):
                    stack[top, 0, 0], stack[top, 0, 1] = p0, p1
                    stack[top, 1, 0], stack[top, 1, 1] = q0, q1
                    stack[top, 2, 0], stack[top, 2, 1] = t0, t1
                    depth[top] = dep + 1
                    top += 1
            else:
                counts_i[2] += nl
                for q in range(nl):
                    s_, t_ = leaf_pts[q, 0], leaf_pts[q, 1]
                    u = a0 + s_ * (b0 - a0) + t_ * (c0 - a0)
                    v = a1 + s_ * (b1 - a1) + t_ * (c1 - a1)
                    J = element_eval(element, e, u, v, data, y, b)
                    _push(green, x, batch, acc, slot, y, leaf_w[q] * area2 * J, b, n)


#: at the wall, flat triangles take the reduced radial rule of the singular integral where
#: the target's image (2y away, y its height above the wall) is at least this many element
#: diameters away: the image part along a ray of length h is then analytic in a Bernstein
#: ellipse of parameter ρ ≳ 4·ratio, and an n-point Gauss rule errs by about ρ^(-2n)
#: (1e-7 relative for 3 points)
FLAT_RADIAL_IMAGE_RATIO = 4.0


@nb.njit(cache=True, inline="always")
def _singular_block(green, element, data, x, e, ut, vt, diam_e, duffy, batch, acc, slot, y,
                    b, counts_i):
    """Put the points of ∫_e G(x, y) N_a(y) dS(y) for a target x on element e at reference
    point (ut, vt), of diameter ``diam_e`` (its longest edge), into the batch for
    ``acc[slot]``: Duffy transformation of the one to three sub-triangles with x as a vertex.
    ``duffy`` = (x, w, x_wall, w_wall, x_free, w_free): Gauss-Legendre rules on [0, 1], the
    first of both directions, the others radial rules of
    flat 3-node triangles, at the wall where the target's image is at least
    :data:`FLAT_RADIAL_IMAGE_RATIO` diameters away and in free space
    (:meth:`vesifem.bem.single_layer.SingleLayer.duffy_rules`)."""
    n = data[2][e]
    gl_x, gl_w = duffy[0], duffy[1]
    rad_x, rad_w = gl_x, gl_w
    if n == 3:
        if green == OSEEN:
            rad_x, rad_w = duffy[4], duffy[5]
        elif 2.0 * x[WALL_AXIS] >= FLAT_RADIAL_IMAGE_RATIO * diam_e:
            rad_x, rad_w = duffy[2], duffy[3]
    ng = gl_x.shape[0]
    nr = rad_x.shape[0]
    for k in range(3):
        # reference triangle edges (P_k, P_k+1)
        if k == 0:
            p0, p1, q0, q1 = 0.0, 0.0, 1.0, 0.0
        elif k == 1:
            p0, p1, q0, q1 = 1.0, 0.0, 0.0, 1.0
        else:
            p0, p1, q0, q1 = 0.0, 1.0, 0.0, 0.0
        det = abs((p0 - ut) * (q1 - p1) - (p1 - vt) * (q0 - p0))
        if det < 1e-14:
            continue  # the target lies on this edge: no sub-triangle
        counts_i[3] += nr * ng
        for ia in range(nr):
            sa = rad_x[ia]
            for ib in range(ng):
                tb = gl_x[ib]
                u = ut + sa * ((p0 - ut) + tb * (q0 - p0))
                v = vt + sa * ((p1 - vt) + tb * (q1 - p1))
                J = element_eval(element, e, u, v, data, y, b)
                _push(green, x, batch, acc, slot, y, rad_w[ia] * gl_w[ib] * sa * det * J, b, n)


def far_sources(far_rule, dofs: np.ndarray, ndofs: np.ndarray, elem_src: np.ndarray,
                n_src: int) -> tuple:
    """The far rule as point sources shared between elements, and its maps to the dofs.

    Point q of element e is source ``elem_src[e, q]``; elements that share a point (the
    edge midpoints of neighbouring flat triangles) share its source, so that the loop
    evaluates the kernel there once. Source s adds Σ w G(x, p_s) to the dofs of its entries:
    ``merged`` sums the entries of all its elements per dof (used where all of them are far
    from the target), ``by_element`` keeps them per element (used where some are not).

    Args:
        far_rule: (pos (E, nq, 3), wJ (E, nq), N (E, nq, nmax)) from :func:`tabulate`.
        dofs, ndofs: (E, nmax), (E,) the element dofs.
        elem_src: (E, nq) source of each rule point.
        n_src: number of sources S.

    Returns:
        (P, m_ptr, m_dof, m_w, x_ptr, x_elem, x_dof, x_w, d_ptr, d_src, d_w): P (4, S) the
        source positions (rows x, y, z) and a unit weight row (the layout of
        ``green_block``); the merged map (CSR by source: dof, weight), the per-element map
        (CSR by source: element, dof, weight) and the merged map by dof (CSR by dof: source,
        weight). Weights are N_a(p_q) w_q J_q; zero ones are dropped.
    """
    pos, wj, N = far_rule
    E, nq = wj.shape
    nmax = dofs.shape[1]
    P = np.ones((4, n_src))
    P[:3, elem_src.ravel()] = pos.reshape(-1, 3).T
    w = (wj[:, :, None] * N).ravel()  # (E, nq, nmax)
    src = np.broadcast_to(elem_src[:, :, None], (E, nq, nmax)).ravel()
    elem = np.broadcast_to(np.arange(E)[:, None, None], (E, nq, nmax)).ravel()
    dof = np.broadcast_to(dofs[:, None, :], (E, nq, nmax)).ravel()
    valid = np.broadcast_to((np.arange(nmax)[None, :] < ndofs[:, None])[:, None, :],
                            (E, nq, nmax)).ravel() & (w != 0.0)
    src, elem, dof, w = src[valid], elem[valid], dof[valid], w[valid]
    order = np.argsort(src, kind="stable")

    def ptr(keys: np.ndarray, n: int) -> np.ndarray:  # CSR offsets of sorted keys < n
        return np.concatenate([[0], np.cumsum(np.bincount(keys, minlength=n))])

    x = (ptr(src, n_src), elem[order], dof[order], w[order])
    n_dof = int(dofs.max()) + 1
    key, inv = np.unique(src * n_dof + dof, return_inverse=True)
    mw = np.bincount(inv, weights=w, minlength=key.size)
    ms, md = key // n_dof, key % n_dof
    m = (ptr(ms, n_src), md, mw)
    by_dof = np.argsort(md, kind="stable")
    d = (ptr(md, n_dof), ms[by_dof], mw[by_dof])
    return tuple(np.ascontiguousarray(a) for a in (P, *m, *x, *d))


@nb.njit(cache=True)
def _source_densities(far, density):
    """The density at the far sources, per merged entry fm (S, 3) and per element entry
    fx (nnz, 3): Σ w f_dof (matrix-free mode)."""
    P, m_ptr, m_dof, m_w, x_ptr, _, x_dof, x_w = far[:8]
    S = P.shape[1]
    fm = np.zeros((S, 3))
    fx = np.empty((x_w.size, 3))
    for s in range(S):
        for k in range(m_ptr[s], m_ptr[s + 1]):
            for c in range(3):
                fm[s, c] += m_w[k] * density[m_dof[k], c]
        for k in range(x_ptr[s], x_ptr[s + 1]):
            for c in range(3):
                fx[k, c] = x_w[k] * density[x_dof[k], c]
    return fm, fx


@nb.njit(cache=True, inline="always")
def _source_rows(g, j, w, dof, rows):
    """rows (3, 3N) += w G(x, p_s) in the columns of ``dof`` (kernel values g[:, j])."""
    col = 3 * dof
    for k in range(3):
        for m in range(3):
            rows[k, col + m] += w * g[3 * k + m, j]


@nb.njit(cache=True, inline="always")
def _source_velocity(g, j, f, k, scale, u):
    """u (3,) += scale G(x, p_s) f[k] (kernel values g[:, j])."""
    f0, f1, f2 = f[k, 0], f[k, 1], f[k, 2]
    u[0] += scale * (g[0, j] * f0 + g[1, j] * f1 + g[2, j] * f2)
    u[1] += scale * (g[3, j] * f0 + g[4, j] * f1 + g[5, j] * f2)
    u[2] += scale * (g[6, j] * f0 + g[7, j] * f1 + g[8, j] * f2)


@nb.njit(cache=True, boundscheck=False)
def _far_rows(green, x, far, near, near_src, scale, g, rows):
    """The far rule of every element not ``near`` the target x, added to the target's rows
    (3, 3N): the block kernel at all S sources (g (9, S)); a source of a near element
    (``near_src``) adds the entries of its other, far elements and is then zeroed; each
    dof's columns then get the sum over its merged entries (a gather: one write per column
    instead of one per element and point). Returns the number of kernel evaluations."""
    P, x_ptr, x_elem, x_dof, x_w, d_ptr, d_src, d_w = (far[0], far[4], far[5], far[6], far[7],
                                                        far[8], far[9], far[10])
    S = P.shape[1]
    for s0 in range(0, S, FAR_CHUNK):
        green_block(green, x, P, s0, min(S, s0 + FAR_CHUNK), g, s0)
    for s in range(S):
        if near_src[s]:
            for k in range(x_ptr[s], x_ptr[s + 1]):
                if not near[x_elem[k]]:
                    _source_rows(g, s, scale * x_w[k], x_dof[k], rows)
            for c in range(9):
                g[c, s] = 0.0
    for a in range(d_ptr.size - 1):
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0
        for k in range(d_ptr[a], d_ptr[a + 1]):
            j = d_src[k]
            w = d_w[k]
            s0 += w * g[0, j]
            s1 += w * g[1, j]
            s2 += w * g[2, j]
            s3 += w * g[3, j]
            s4 += w * g[4, j]
            s5 += w * g[5, j]
            s6 += w * g[6, j]
            s7 += w * g[7, j]
            s8 += w * g[8, j]
        col = 3 * a
        rows[0, col] += scale * s0
        rows[0, col + 1] += scale * s1
        rows[0, col + 2] += scale * s2
        rows[1, col] += scale * s3
        rows[1, col + 1] += scale * s4
        rows[1, col + 2] += scale * s5
        rows[2, col] += scale * s6
        rows[2, col + 1] += scale * s7
        rows[2, col + 2] += scale * s8
    return S


@nb.njit(cache=True, boundscheck=False)
def _far_velocity(green, x, far, near, near_src, fm, fx, scale, g, u):
    """u (3,) += the far rule of every element not ``near`` the target x, from the shared
    sources: per chunk the block kernel, then each source's merged density, or, for a source
    of a near element (``near_src``), the entries of its other, far elements. Returns the
    number of kernel evaluations."""
    P, x_ptr, x_elem = far[0], far[4], far[5]
    S = P.shape[1]
    chunk = g.shape[1]
    for s0 in range(0, S, chunk):
        s1 = min(S, s0 + chunk)
        green_block(green, x, P, s0, s1, g, 0)
        for s in range(s0, s1):
            j = s - s0
            if near_src[s]:
                for k in range(x_ptr[s], x_ptr[s + 1]):
                    if not near[x_elem[k]]:
                        _source_velocity(g, j, fx, k, scale, u)
            else:
                _source_velocity(g, j, fm, s, scale, u)
    return S


@nb.njit(cache=True, parallel=True)
def single_layer_kernel(green, element, data, targets, sing_ptr, sing_elem, sing_uv,
                        centre, diam, far_rule, far, elem_src, mid_rule, leaf_pts, leaf_w,
                        duffy, far_ratio, near_ratio, max_depth, matrix_mode, density,
                        scale, out, out32, counts):
    """``scale`` times the single layer ∫G N dS over all elements: the matrix, written into
    ``out`` or ``out32``, or the velocities, added to ``out``.

    Args:
        green: kernel id (:mod:`vesifem.bem.green`).
        element, data: element type id and its data (:mod:`vesifem.bem.elements`).
        targets: (M, 3) collocation points.
        sing_ptr, sing_elem, sing_uv: CSR list of the elements each target lies on and the
            target's reference coordinates there.
        centre, diam: (E, 3) element centres and (E,) diameters.
        far_rule, mid_rule: tabulated rules (pos, wJ, N) from :func:`tabulate`.
        far, elem_src: the far rule's shared sources (:func:`far_sources`) and the (E, nq)
            source of each of its points.
        leaf_pts, leaf_w: reference rule of the adaptive leaves.
        duffy: the Duffy transformation's Gauss-Legendre rules on [0, 1], (x, w, x_wall,
            w_wall, x_free, w_free) as in :func:`_singular_block`.
        matrix_mode: True -> the dense matrix (3M, 3N_dofs) in ``out32`` where that has
            rows, else in ``out``; False -> out (M, 3) velocities of ``density`` (N_dofs, 3).
            (Two outputs of fixed types, one of them empty, rather than one of either type:
            each argument type is another compilation of this kernel, minutes on a cold
            cache.)
        counts: (M, 4) int64, incremented by the number of kernel evaluations per target in
            the far, intermediate, adaptive and singular rules.
    """
    dofs = data[1]
    ndofs = data[2]
    E, nmax = dofs.shape
    M = targets.shape[0]
    nq = elem_src.shape[1]
    S = far[0].shape[1]
    fm, fx = _source_densities(far, density) if not matrix_mode else \
        (np.zeros((0, 3)), np.zeros((0, 3)))
    far2 = far_ratio * far_ratio
    single = out32.shape[0] > 0
    ncol = (out32.shape[1] if single else out.shape[1]) if matrix_mode else 0
    for i in nb.prange(M):
        x = targets[i]
        y = np.empty(3)
        b = np.zeros(nmax)
        # kernel values: at every source (matrix mode), or per chunk of sources
        g = np.empty((9, S if matrix_mode else FAR_CHUNK))
        # the target's three matrix rows, accumulated in a buffer that stays in cache, then
        # copied (the rows of ``out`` are written once)
        rows = np.zeros((3, ncol))
        u = np.zeros(3)
        # the elements not integrated by the far rule: singular (x on e) and near (within
        # far_ratio diameters), and the sources of their far-rule points
        near = np.zeros(E, dtype=np.bool_)
        near_src = np.zeros(S, dtype=np.bool_)
        regular = np.empty(E, dtype=np.int64)
        n_regular = 0
        for s in range(sing_ptr[i], sing_ptr[i + 1]):
            near[sing_elem[s]] = True
        for e in range(E):
            d0, d1, d2 = x[0] - centre[e, 0], x[1] - centre[e, 1], x[2] - centre[e, 2]
            if not near[e] and d0 * d0 + d1 * d1 + d2 * d2 < far2 * diam[e] * diam[e]:
                near[e] = True
                regular[n_regular] = e
                n_regular += 1
            if near[e]:
                for q in range(nq):
                    near_src[elem_src[e, q]] = True
        # stack for the adaptive subdivision: corners (3, 2) and depth per entry
        stack = np.empty((4 * max_depth + 8, 3, 2))
        depth = np.empty(4 * max_depth + 8, dtype=np.int64)
        if matrix_mode:
            counts[i, 0] += _far_rows(green, x, far, near, near_src, scale, g, rows)
        else:
            counts[i, 0] += _far_velocity(green, x, far, near, near_src, fm, fx, scale, g, u)
        # the other rules' points, batched: slot r < n_regular is element regular[r], slot
        # n_regular + k the k-th element the target lies on
        n_sing = sing_ptr[i + 1] - sing_ptr[i]
        acc = np.zeros((n_regular + n_sing, nmax, 3, 3))
        batch = _new_batch(nmax)
        for r in range(n_regular):
            _regular_block(green, element, data, x, regular[r], centre, diam, far_rule,
                           mid_rule, leaf_pts, leaf_w, far_ratio, near_ratio, max_depth,
                           batch, acc, r, y, b, stack, depth, counts[i])
        for k in range(n_sing):
            s = sing_ptr[i] + k
            e = sing_elem[s]
            _singular_block(green, element, data, x, e, sing_uv[s, 0], sing_uv[s, 1],
                            diam[e], duffy, batch, acc, n_regular + k, y, b, counts[i])
        _evaluate_batch(green, x, batch, acc)
        for r in range(n_regular):
            e = regular[r]
            _flush(acc[r], dofs[e], ndofs[e], matrix_mode, density, scale, rows, u)
        for k in range(n_sing):
            e = sing_elem[sing_ptr[i] + k]
            _flush(acc[n_regular + k], dofs[e], ndofs[e], matrix_mode, density, scale, rows,
                   u)
        if matrix_mode and single:
            for k in range(3):
                out32[3 * i + k, :] = rows[k]
        elif matrix_mode:
            for k in range(3):
                out[3 * i + k, :] = rows[k]
        else:
            for k in range(3):
                out[i, k] += u[k]


@nb.njit(cache=True, parallel=True)
def pair_blocks_kernel(green, element, data, targets, pair_ptr, pair_elem, sing_ptr,
                       sing_elem, sing_uv, centre, diam, far_rule, mid_rule, leaf_pts, leaf_w,
                       duffy, far_ratio, near_ratio, max_depth, scale, out, counts):
    """The element blocks ``scale`` ∫_e G(x_i, y) N_a(y) dS(y) of listed (target, element)
    pairs, by the same rules as :func:`single_layer_kernel`.

    Args:
        pair_ptr, pair_elem: CSR list of the elements e paired with each target i.
        out: (P, nmax, 3, 3) the blocks, one per pair (overwritten).
        (the rest as in :func:`single_layer_kernel`)
    """
    nmax = data[1].shape[1]
    M = targets.shape[0]
    for i in nb.prange(M):
        x = targets[i]
        y = np.empty(3)
        b = np.zeros(nmax)
        stack = np.empty((4 * max_depth + 8, 3, 2))
        depth = np.empty(4 * max_depth + 8, dtype=np.int64)
        p0 = pair_ptr[i]
        acc = np.zeros((pair_ptr[i + 1] - p0, nmax, 3, 3))  # slot p - p0: pair p
        batch = _new_batch(nmax)
        for p in range(p0, pair_ptr[i + 1]):
            e = pair_elem[p]
            singular = -1
            for s in range(sing_ptr[i], sing_ptr[i + 1]):
                if sing_elem[s] == e:
                    singular = s
            if singular >= 0:
                _singular_block(green, element, data, x, e, sing_uv[singular, 0],
                                sing_uv[singular, 1], diam[e], duffy, batch, acc, p - p0, y,
                                b, counts[i])
            else:
                _regular_block(green, element, data, x, e, centre, diam, far_rule, mid_rule,
                               leaf_pts, leaf_w, far_ratio, near_ratio, max_depth, batch, acc,
                               p - p0, y, b, stack, depth, counts[i])
        _evaluate_batch(green, x, batch, acc)
        for p in range(p0, pair_ptr[i + 1]):
            for a in range(nmax):
                for k in range(3):
                    for m in range(3):
                        out[p, a, k, m] = scale * acc[p - p0, a, k, m]
