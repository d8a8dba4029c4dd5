"""The symmetric slab storage of the point-sum kernel matrix (vesifem.bem.symmetric)."""

import numpy as np
import pytest

from vesifem.bem.green import BLAKE, OSEEN
from vesifem.bem.point_sum import kernel_matrix
from vesifem.bem.symmetric import SlabSymmetric, slab_layout, symmetric_entries
from vesifem.geometry import icosphere

U32 = 2.0**-24


def _points():
    """162 points of a spheroid above the wall (slabs of 8 nodes: 21 slabs, the last of two
    nodes, whose six rows are not a multiple of the product's four-row blocks)."""
    P = np.asarray(icosphere(2).points) * [1.3, 0.6, 1.3]
    P[:, 1] += 0.7
    return P


@pytest.mark.parametrize("green", [OSEEN, BLAKE])
@pytest.mark.parametrize("slab_nodes", [8, 128])
def test_the_slabs_represent_the_whole_kernel_matrix(green, slab_nodes, rng):
    """toarray() is the kernel matrix of every pair evaluated separately (its lower triangle
    the transposed upper one: reciprocity) to double rounding; matvec is the product with
    those entries in double precision (to double rounding of a sum of 3N products);
    matmat within the float32 bound of a sum of 3N products, (3N + 1) u |S| |W|."""
    P = _points()
    n = P.shape[0]
    full = np.empty((3 * n, 3 * n))
    kernel_matrix(green, P, P, np.ones(n), True, 0.1, full)
    S64 = SlabSymmetric(green, P, 0.1, np.float64, slab_nodes=slab_nodes)
    assert np.abs(S64.toarray() - full).max() <= 1e-15 * np.abs(full).max()
    S = SlabSymmetric(green, P, 0.1, np.float32, slab_nodes=slab_nodes)
    A = S.toarray().astype(np.float64)
    assert np.array_equal(A, A.T)
    x = rng.normal(size=3 * n)
    assert np.abs(S.matvec(x) - A @ x).max() <= 1e-14 * np.abs(A).max() * np.abs(x).sum()
    W = rng.normal(size=(3 * n, 5))
    bound = (3 * n + 1) * U32 * (np.abs(A) @ np.abs(W))
    assert np.all(np.abs(S.matmat(W) - A @ W) <= bound)


def test_a_reused_buffer_is_refilled_and_the_layout_counts_its_entries():
    P = _points()
    a = SlabSymmetric(OSEEN, P, 1.0, np.float32, slab_nodes=8)
    b = SlabSymmetric(OSEEN, P * 1.1, 1.0, np.float32, buffer=a.buffer, slab_nodes=8)
    assert b.buffer is a.buffer
    c = SlabSymmetric(OSEEN, P * 1.1, 1.0, np.float32, slab_nodes=8)
    assert np.array_equal(b.toarray(), c.toarray())
    offsets = slab_layout(P.shape[0], 8)
    rows = np.minimum(np.arange(0, 162, 8) + 8, 162) - np.arange(0, 162, 8)
    assert offsets[-1] == sum(3 * r * 3 * (162 - s) for r, s in zip(rows, range(0, 162, 8)))
    assert symmetric_entries(162, 8) == offsets[-1] == a.buffer.size
