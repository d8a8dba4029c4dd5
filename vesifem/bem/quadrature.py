"""The one single-layer quadrature loop, with pluggable Green's function and element type.

For every target x_i and element e it computes ∫_e G(x_i, y) N_a(y) dS(y) for the element's
density basis functions N_a, choosing the rule by r = d / D_e, d = distance(x_i, c_e) the
distance to the element's centre (``distance`` of the Green's function) and D_e the element's
diameter:

* singular (x_i is a node of e): the reference triangle is split at the target's reference
  point into one to three sub-triangles with the target as a vertex, each mapped from the unit
  square by the Duffy transformation ξ = ξ_t + s[(P_k - ξ_t) + t(P_k+1 - P_k)], whose Jacobian
  s·|det| cancels the 1/r singularity; n_duffy × n_duffy Gauss-Legendre points;
* near (r < near_ratio): adaptive subdivision of the reference triangle into four, recursively,
  until every leaf is farther than near_ratio times its own size from the singularity (or the
  depth reaches max_depth); the leaf rule on each leaf;
* intermediate (near_ratio <= r < far_ratio): the precomputed ``mid`` rule;
* far (r >= far_ratio): the precomputed ``far`` rule. 85 % of the kernel evaluations (2562
  nodes) are these, so the loop evaluates them per chunk of ``FAR_CHUNK`` elements with the
  structure-of-arrays :func:`vesifem.bem.green.green_block` (SIMD) and then adds each far
  element's block; the other rules go element by element.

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
from vesifem.bem.green import green_block, green_eval, oseen_distance

#: elements per block of far-field kernel evaluations (9 x 3 x 128 doubles of scratch
#: per thread: 28 kB, in the L1/L2 caches)
FAR_CHUNK = 128


@nb.njit(cache=True, inline="always")
def _add(G, w, N, n, loc):
    """loc[a] += w N_a G: the element's local (nmax, 3, 3) block."""
    for a in range(n):
        c = w * N[a]
        for k in range(3):
            for m in range(3):
                loc[a, k, m] += c * G[k, m]


@nb.njit(cache=True, inline="always")
def _flush(loc, dofs_e, n, matrix_mode, density, scale, rows, u):
    """Add ``scale`` times an element's block to the target's rows (3, 3N) of the matrix, or
    apply it to the density and add to the target's velocity u (3,); reset the block."""
    if matrix_mode:
        for a in range(n):
            col = 3 * dofs_e[a]
            for k in range(3):
                for m in range(3):
                    rows[k, col + m] += scale * loc[a, k, m]
                    loc[a, k, m] = 0.0
    else:
        for a in range(n):
            p = dofs_e[a]
            f0, f1, f2 = density[p, 0], density[p, 1], density[p, 2]
            for k in range(3):
                u[k] += scale * (loc[a, k, 0] * f0 + loc[a, k, 1] * f1 + loc[a, k, 2] * f2)
                loc[a, k, 0] = 0.0
                loc[a, k, 1] = 0.0
                loc[a, k, 2] = 0.0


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
                   leaf_w, far_ratio, near_ratio, max_depth, loc, G, y, b, stack, depth,
                   counts_i):
    """Add ∫_e G(x, y) N_a(y) dS(y) to ``loc`` (nmax, 3, 3) for a target x that is not on
    element e, by the far, intermediate or adaptive rule (module docstring)."""
    far_pos, far_wj, far_N = far_rule
    mid_pos, mid_wj, mid_N = mid_rule
    nl = leaf_pts.shape[0]
    n = data[2][e]
    r = oseen_distance(x, centre[e]) / diam[e]
    if r >= far_ratio:
        counts_i[0] += far_wj.shape[1]
        for q in range(far_wj.shape[1]):
            green_eval(green, x, far_pos[e, q], G)
            _add(G, far_wj[e, q], far_N[e, q], n, loc)
    elif r >= near_ratio:
        counts_i[1] += mid_wj.shape[1]
        for q in range(mid_wj.shape[1]):
            green_eval(green, x, mid_pos[e, q], G)
            _add(G, mid_wj[e, q], mid_N[e, q], n, loc)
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
                    green_eval(green, x, y, G)
                    _add(G, leaf_w[q] * area2 * J, b, n, loc)


@nb.njit(cache=True, inline="always")
def _singular_block(green, element, data, x, e, ut, vt, gl_x, gl_w, loc, G, y, b, counts_i):
    """Add ∫_e G(x, y) N_a(y) dS(y) to ``loc`` for a target x on element e at reference point
    (ut, vt): Duffy transformation of the one to three sub-triangles with x as a vertex."""
    n = data[2][e]
    ng = gl_x.shape[0]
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
        counts_i[3] += ng * ng
        for ia in range(ng):
            sa = gl_x[ia]
            for ib in range(ng):
                tb = gl_x[ib]
                u = ut + sa * ((p0 - ut) + tb * (q0 - p0))
                v = vt + sa * ((p1 - vt) + tb * (q1 - p1))
                J = element_eval(element, e, u, v, data, y, b)
                green_eval(green, x, y, G)
                _add(G, gl_w[ia] * gl_w[ib] * sa * det * J, b, n, loc)


@nb.njit(cache=True)
def _far_sources(far_rule, data, matrix_mode, density):
    """The far rule's points as rows P (4, E nq): x, y, z and w J of point k = e nq + q; and,
    to apply the operator, the density at each point fpt (E nq, 3) (empty in matrix mode)."""
    far_pos, far_wj, far_N = far_rule
    dofs, ndofs = data[1], data[2]
    E, nq = far_wj.shape
    P = np.empty((4, E * nq))
    fpt = np.zeros((E * nq if not matrix_mode else 0, 3))
    for e in range(E):
        for q in range(nq):
            k = e * nq + q
            for m in range(3):
                P[m, k] = far_pos[e, q, m]
            P[3, k] = far_wj[e, q]
            if not matrix_mode:
                for a in range(ndofs[e]):
                    for m in range(3):
                        fpt[k, m] += far_N[e, q, a] * density[dofs[e, a], m]
    return P, fpt


@nb.njit(cache=True, boundscheck=False)
def _far_rows(e, k0, nq, n, dofs, far_N, g, scale, rows):
    """Add far element e's block, scale Σ_q N_a(p_q) w_q G(x, p_q), from the weighted kernel
    values g[:, k0 + q] of its nq points to the target's rows (3, 3N)."""
    r0, r1, r2 = rows[0], rows[1], rows[2]
    for a in range(n):
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0
        for q in range(nq):
            c = far_N[e, q, a]
            k = k0 + q
            s0 += c * g[0, k]
            s1 += c * g[1, k]
            s2 += c * g[2, k]
            s3 += c * g[3, k]
            s4 += c * g[4, k]
            s5 += c * g[5, k]
            s6 += c * g[6, k]
            s7 += c * g[7, k]
            s8 += c * g[8, k]
        col = 3 * dofs[e, a]
        r0[col] += scale * s0
        r0[col + 1] += scale * s1
        r0[col + 2] += scale * s2
        r1[col] += scale * s3
        r1[col + 1] += scale * s4
        r1[col + 2] += scale * s5
        r2[col] += scale * s6
        r2[col + 1] += scale * s7
        r2[col + 2] += scale * s8


@nb.njit(cache=True, boundscheck=False)
def _far_velocity(k0, kp, nq, g, fpt, scale, u):
    """u (3,) += scale Σ_q w_q G(x, p_q) f(p_q) over a far element's nq points (kernel
    values g[:, k0 + q], densities fpt[kp + q])."""
    u0 = u1 = u2 = 0.0
    for q in range(nq):
        k, j = k0 + q, kp + q
        f0, f1, f2 = fpt[j, 0], fpt[j, 1], fpt[j, 2]
        u0 += g[0, k] * f0 + g[1, k] * f1 + g[2, k] * f2
        u1 += g[3, k] * f0 + g[4, k] * f1 + g[5, k] * f2
        u2 += g[6, k] * f0 + g[7, k] * f1 + g[8, k] * f2
    u[0] += scale * u0
    u[1] += scale * u1
    u[2] += scale * u2


@nb.njit(cache=True, parallel=True)
def single_layer_kernel(green, element, data, targets, sing_ptr, sing_elem, sing_uv,
                        centre, diam, far_rule, mid_rule, leaf_pts, leaf_w, gl_x, gl_w,
                        far_ratio, near_ratio, max_depth, matrix_mode, density, scale, out,
                        counts):
    """Accumulate ``scale`` times the single layer ∫G N dS over all elements into ``out``.

    Args:
        green: kernel id (:mod:`vesifem.bem.green`).
        element, data: element type id and its data (:mod:`vesifem.bem.elements`).
        targets: (M, 3) collocation points.
        sing_ptr, sing_elem, sing_uv: CSR list of the elements each target lies on and the
            target's reference coordinates there.
        centre, diam: (E, 3) element centres and (E,) diameters.
        far_rule, mid_rule: tabulated rules (pos, wJ, N) from :func:`tabulate`.
        leaf_pts, leaf_w: reference rule of the adaptive leaves.
        gl_x, gl_w: Gauss-Legendre rule on [0, 1] of the Duffy transformation.
        matrix_mode: True -> out (3M, 3N_dofs) dense matrix; False -> out (M, 3) velocities of
            ``density`` (N_dofs, 3).
        counts: (M, 4) int64, incremented by the number of kernel evaluations per target in
            the far, intermediate, adaptive and singular rules.
    """
    dofs = data[1]
    ndofs = data[2]
    E, nmax = dofs.shape
    M = targets.shape[0]
    far_N = far_rule[2]
    nq = far_N.shape[1]
    P, fpt = _far_sources(far_rule, data, matrix_mode, density)
    far2 = far_ratio * far_ratio
    ncol = out.shape[1] if matrix_mode else 0
    for i in nb.prange(M):
        x = targets[i]
        G = np.empty((3, 3))
        y = np.empty(3)
        b = np.zeros(nmax)
        loc = np.zeros((nmax, 3, 3))
        g = np.empty((9, FAR_CHUNK * nq))
        # the target's three matrix rows, accumulated in a buffer that stays in cache, then
        # copied (the rows of ``out`` are written once)
        rows = np.zeros((3, ncol))
        u = np.zeros(3)
        skip = np.zeros(E, dtype=np.bool_)
        for s in range(sing_ptr[i], sing_ptr[i + 1]):
            skip[sing_elem[s]] = True
        # stack for the adaptive subdivision: corners (3, 2) and depth per entry
        stack = np.empty((4 * max_depth + 8, 3, 2))
        depth = np.empty(4 * max_depth + 8, dtype=np.int64)
        n_far = 0
        for e0 in range(0, E, FAR_CHUNK):
            e1 = min(E, e0 + FAR_CHUNK)
            green_block(green, x, P, e0 * nq, e1 * nq, g, 0)
            for e in range(e0, e1):
                if skip[e]:
                    continue
                d0, d1, d2 = x[0] - centre[e, 0], x[1] - centre[e, 1], x[2] - centre[e, 2]
                if d0 * d0 + d1 * d1 + d2 * d2 < far2 * diam[e] * diam[e]:
                    _regular_block(green, element, data, x, e, centre, diam, far_rule,
                                   mid_rule, leaf_pts, leaf_w, far_ratio, near_ratio,
                                   max_depth, loc, G, y, b, stack, depth, counts[i])
                    _flush(loc, dofs[e], ndofs[e], matrix_mode, density, scale, rows, u)
                    continue
                n_far += 1
                if matrix_mode:
                    _far_rows(e, (e - e0) * nq, nq, ndofs[e], dofs, far_N, g, scale, rows)
                else:
                    _far_velocity((e - e0) * nq, e * nq, nq, g, fpt, scale, u)
        counts[i, 0] += n_far * nq
        for s in range(sing_ptr[i], sing_ptr[i + 1]):
            e = sing_elem[s]
            _singular_block(green, element, data, x, e, sing_uv[s, 0], sing_uv[s, 1], gl_x,
                            gl_w, loc, G, y, b, counts[i])
            _flush(loc, dofs[e], ndofs[e], matrix_mode, density, scale, rows, u)
        if matrix_mode:
            for k in range(3):
                out[3 * i + k, :] += rows[k]
        else:
            for k in range(3):
                out[i, k] += u[k]


@nb.njit(cache=True, parallel=True)
def pair_blocks_kernel(green, element, data, targets, pair_ptr, pair_elem, sing_ptr,
                       sing_elem, sing_uv, centre, diam, far_rule, mid_rule, leaf_pts, leaf_w,
                       gl_x, gl_w, far_ratio, near_ratio, max_depth, scale, out, counts):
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
        G = np.empty((3, 3))
        y = np.empty(3)
        b = np.zeros(nmax)
        stack = np.empty((4 * max_depth + 8, 3, 2))
        depth = np.empty(4 * max_depth + 8, dtype=np.int64)
        loc = np.zeros((nmax, 3, 3))
        for p in range(pair_ptr[i], pair_ptr[i + 1]):
            e = pair_elem[p]
            singular = -1
            for s in range(sing_ptr[i], sing_ptr[i + 1]):
                if sing_elem[s] == e:
                    singular = s
            if singular >= 0:
                _singular_block(green, element, data, x, e, sing_uv[singular, 0],
                                sing_uv[singular, 1], gl_x, gl_w, loc, G, y, b, counts[i])
            else:
                _regular_block(green, element, data, x, e, centre, diam, far_rule, mid_rule,
                               leaf_pts, leaf_w, far_ratio, near_ratio, max_depth, loc, G, y,
                               b, stack, depth, counts[i])
            for a in range(nmax):
                for k in range(3):
                    for m in range(3):
                        out[p, a, k, m] = scale * loc[a, k, m]
                        loc[a, k, m] = 0.0
