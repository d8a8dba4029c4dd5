"""Green's functions of Stokes flow, as small numba functions with one shared signature.

``green(x, y, out)`` fills ``out`` (3, 3) with G_ij(x, y): the velocity at the target x is
u_i(x) = (1/8πη) G_ij(x, y) F_j for a point force F at the source y (the 1/8πη is applied once,
by the single-layer operator). ``distance(x, y)`` returns the distance from x to the nearest
singularity of G(x, ·) near y; it decides when quadrature must be refined.

Oseen tensor (free space):  G_ij = S_ij(r) = δ_ij/|r| + r_i r_j/|r|³,  r = x - y.

Blake (1971) tensor for a no-slip wall at y = 0 (wall normal e_y, index W = 1; fluid in y > 0),
written as in Pozrikidis (1992, "Boundary integral and singularity methods", §2.5) with the
source y, its mirror image y* = y - 2 h e_y, h = y_W the source's height, r = x - y and
R = x - y*:

    G_ij = S_ij(r) - S_ij(R) + 2h² PD_ij(R) - 2h SD_ij(R)

  - S(r): the Stokeslet;
  - -S(R): the image Stokeslet;
  - PD_ij(R) = ±(δ_ij/|R|³ - 3 R_i R_j/|R|⁵): the image source dipole;
  - SD_ij(R) = ±[R_W (δ_ij/|R|³ - 3 R_i R_j/|R|⁵) + (δ_jW R_i - δ_iW R_j)/|R|³]: the image
    Stokes doublet;

with the sign + for force components parallel to the wall (j ≠ W) and - for the normal one
(j = W). G vanishes for x on the wall (tested), is symmetric under G_ij(x, y) = G_ji(y, x)
(reciprocity, tested) and tends to the Oseen tensor as h -> ∞.

``green_block(kind, x, P, k0, k1, g, o)`` evaluates the same tensors, times a weight, at many
sources at once (structure of arrays), for the far-field rule of the quadrature loop and for
the point sums: its inner loops compile to AVX2 instructions (4 doubles per instruction; the
rates, measured against the scalar function, are in the README and
benchmarks/output/bench_backends_throughput.csv).
"""

from __future__ import annotations

import llvmlite.binding as llvm
import numba as nb
import numpy as np

from vesifem.conventions import WALL_AXIS

if WALL_AXIS != 1:  # the kernels below are written out for the wall normal along y
    raise ImportError("vesifem.bem.green assumes WALL_AXIS == 1")

# The block kernels read 4 arrays and write 9. LLVM's loop vectoriser proves them disjoint by
# runtime pointer checks and gives up when that needs more than its default of 8 checks: the
# loops then stay scalar (checked with inspect_asm: no vsqrtpd/vdivpd). The threshold is read
# when a function is compiled (numba caches the machine code, so a cached kernel keeps it).
# LLVM accepts an option once per process; this module is imported once.
llvm.set_option("vesifem", "-runtime-memory-check-threshold=256")


@nb.njit(cache=True, inline="always")
def _stokeslet_add(r0, r1, r2, sign, out):
    ir = 1.0 / np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    ir3 = sign * ir * ir * ir
    ir = sign * ir
    a01 = r0 * r1 * ir3
    a02 = r0 * r2 * ir3
    a12 = r1 * r2 * ir3
    out[0, 0] += ir + r0 * r0 * ir3
    out[1, 1] += ir + r1 * r1 * ir3
    out[2, 2] += ir + r2 * r2 * ir3
    out[0, 1] += a01
    out[1, 0] += a01
    out[0, 2] += a02
    out[2, 0] += a02
    out[1, 2] += a12
    out[2, 1] += a12


@nb.njit(cache=True)
def oseen(x, y, out):
    """Oseen tensor G_ij(x, y) = δ_ij/|r| + r_i r_j/|r|³ (r = x - y)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = 0.0
    _stokeslet_add(x[0] - y[0], x[1] - y[1], x[2] - y[2], 1.0, out)


@nb.njit(cache=True)
def blake(x, y, out):
    """Blake's tensor for the no-slip wall y = 0 (see the module docstring).

    Written out for W = 1 (the wall normal is y): with R = (x0 - y0, x1 + h, x2 - y2),
    h = y1, Q_ij = δ_ij/|R|³ - 3 R_i R_j/|R|⁵ and s_j = -1 for j = 1, +1 otherwise,
    G_ij = S_ij(r) - S_ij(R) + s_j [2h² Q_ij - 2h (R_1 Q_ij + δ_j1 R_i/|R|³ - δ_i1 R_j/|R|³)].
    """
    for i in range(3):
        for j in range(3):
            out[i, j] = 0.0
    _stokeslet_add(x[0] - y[0], x[1] - y[1], x[2] - y[2], 1.0, out)
    _blake_image_add(x, y, out)


@nb.njit(cache=True)
def blake_image(x, y, out):
    """The image part of Blake's tensor (all but the direct Stokeslet S(x - y)): regular
    for x = y above the wall."""
    for i in range(3):
        for j in range(3):
            out[i, j] = 0.0
    _blake_image_add(x, y, out)


@nb.njit(cache=True, inline="always")
def _blake_image_add(x, y, out):
    h = y[1]
    R0 = x[0] - y[0]
    R1 = x[1] + h
    R2 = x[2] - y[2]
    _stokeslet_add(R0, R1, R2, -1.0, out)
    ir = 1.0 / np.sqrt(R0 * R0 + R1 * R1 + R2 * R2)
    ir3 = ir * ir * ir
    ir5 = 3.0 * ir3 * ir * ir
    # c = 2h² - 2h R1 multiplies Q_ij; the doublet's antisymmetric part adds
    # -2h (δ_j1 R_i - δ_i1 R_j)/|R|³, here d = 2h/|R|³
    c = 2.0 * h * h - 2.0 * h * R1
    d = 2.0 * h * ir3
    Q00 = ir3 - R0 * R0 * ir5
    Q11 = ir3 - R1 * R1 * ir5
    Q22 = ir3 - R2 * R2 * ir5
    Q01 = -R0 * R1 * ir5
    Q02 = -R0 * R2 * ir5
    Q12 = -R1 * R2 * ir5
    # column j = 0, 2 (parallel: s = +1); column j = 1 (normal: s = -1)
    out[0, 0] += c * Q00
    out[1, 0] += c * Q01 + d * R0      # i = 1 (W), j = 0: -2h(-R_j)/|R|³ = +2h R0/|R|³
    out[2, 0] += c * Q02
    out[0, 2] += c * Q02
    out[1, 2] += c * Q12 + d * R2
    out[2, 2] += c * Q22
    out[0, 1] -= c * Q01 - d * R0      # j = 1 (W), i = 0: -2h(R_i)/|R|³, times s = -1
    out[1, 1] -= c * Q11
    out[2, 1] -= c * Q12 - d * R2


@nb.njit(cache=True)
def oseen_distance(x, y):
    """Distance to the singularity of the Oseen tensor: |x - y|."""
    return np.sqrt((x[0] - y[0]) ** 2 + (x[1] - y[1]) ** 2 + (x[2] - y[2]) ** 2)


#: Kernel ids understood by :func:`green_eval` (the quadrature loop takes the id; see
#: vesifem.bem.quadrature for why the kernel is passed by id rather than as a function).
OSEEN, BLAKE = 0, 1
KERNELS = {"oseen": (OSEEN, oseen), "blake": (BLAKE, blake)}


@nb.njit(cache=True, inline="always")
def green_eval(kind, x, y, out):
    """G(x, y) of kernel ``kind`` (OSEEN or BLAKE)."""
    if kind == BLAKE:
        blake(x, y, out)
    else:
        oseen(x, y, out)


@nb.njit(cache=True, fastmath=True, boundscheck=False, error_model="numpy")
def _blake_block(x0, x1, x2, px, py, pz, w, g0, g1, g2, g3, g4, g5, g6, g7, g8):
    """g_c[j] = w_j G_c(x, p_j) for Blake's tensor, c = 3 i + k (the terms of
    :func:`blake`, with R = (r0, x1 + h, r2), h = p_j1 and 2h² - 2h R1 = -2h x1)."""
    for j in range(w.size):
        h = py[j]
        wj = w[j]
        r0, r1, r2 = x0 - px[j], x1 - h, x2 - pz[j]
        ir = 1.0 / np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        ir3 = ir * ir * ir
        R1 = x1 + h
        iR = 1.0 / np.sqrt(r0 * r0 + R1 * R1 + r2 * r2)
        iR3 = iR * iR * iR
        iR5 = 3.0 * iR3 * iR * iR
        c = -2.0 * h * x1
        d = 2.0 * h * iR3
        s01 = r0 * r1 * ir3 - r0 * R1 * iR3
        s02 = r0 * r2 * (ir3 - iR3)
        s12 = r1 * r2 * ir3 - R1 * r2 * iR3
        q01 = -c * r0 * R1 * iR5
        q02 = -c * r0 * r2 * iR5
        q12 = -c * R1 * r2 * iR5
        g0[j] = wj * (ir + r0 * r0 * ir3 - iR - r0 * r0 * iR3 + c * (iR3 - r0 * r0 * iR5))
        g4[j] = wj * (ir + r1 * r1 * ir3 - iR - R1 * R1 * iR3 - c * (iR3 - R1 * R1 * iR5))
        g8[j] = wj * (ir + r2 * r2 * ir3 - iR - r2 * r2 * iR3 + c * (iR3 - r2 * r2 * iR5))
        g1[j] = wj * (s01 - q01 + d * r0)
        g3[j] = wj * (s01 + q01 + d * r0)
        g2[j] = wj * (s02 + q02)
        g6[j] = wj * (s02 + q02)
        g5[j] = wj * (s12 + q12 + d * r2)
        g7[j] = wj * (s12 - q12 + d * r2)


@nb.njit(cache=True, fastmath=True, boundscheck=False, error_model="numpy")
def _oseen_block(x0, x1, x2, px, py, pz, w, g0, g1, g2, g3, g4, g5, g6, g7, g8):
    """g_c[j] = w_j G_c(x, p_j) for the Oseen tensor."""
    for j in range(w.size):
        wj = w[j]
        r0, r1, r2 = x0 - px[j], x1 - py[j], x2 - pz[j]
        ir = 1.0 / np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        ir3 = wj * ir * ir * ir
        ir = wj * ir
        g0[j] = ir + r0 * r0 * ir3
        g4[j] = ir + r1 * r1 * ir3
        g8[j] = ir + r2 * r2 * ir3
        a = r0 * r1 * ir3
        g1[j] = a
        g3[j] = a
        a = r0 * r2 * ir3
        g2[j] = a
        g6[j] = a
        a = r1 * r2 * ir3
        g5[j] = a
        g7[j] = a


@nb.njit(cache=True, boundscheck=False)
def green_block(kind, x, P, k0, k1, g, o):
    """Weighted kernel values at the sources k0 <= k < k1, structure of arrays.

    Args:
        kind: OSEEN or BLAKE.
        x: (3,) the target.
        P: (4, K) sources: rows 0-2 the points p_k, row 3 the weights w_k.
        k0, k1: the range of sources.
        g: (9, >= o + k1 - k0) output: g[3 i + j, o + k - k0] = w_k G_ij(x, p_k).
        o: the first column of g written.
    """
    n = k1 - k0
    if kind == BLAKE:
        _blake_block(x[0], x[1], x[2], P[0, k0:k1], P[1, k0:k1], P[2, k0:k1], P[3, k0:k1],
                     g[0, o:o + n], g[1, o:o + n], g[2, o:o + n], g[3, o:o + n],
                     g[4, o:o + n], g[5, o:o + n], g[6, o:o + n], g[7, o:o + n],
                     g[8, o:o + n])
    else:
        _oseen_block(x[0], x[1], x[2], P[0, k0:k1], P[1, k0:k1], P[2, k0:k1], P[3, k0:k1],
                     g[0, o:o + n], g[1, o:o + n], g[2, o:o + n], g[3, o:o + n],
                     g[4, o:o + n], g[5, o:o + n], g[6, o:o + n], g[7, o:o + n],
                     g[8, o:o + n])


def evaluate(green, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(3, 3) G(x, y) from Python (for tests and scripts)."""
    out = np.zeros((3, 3))
    green(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64), out)
    return out
