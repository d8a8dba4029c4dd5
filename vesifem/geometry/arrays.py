"""The one array form that the numba kernels take."""

from __future__ import annotations

import numpy as np


def kernel_input(a, dtype: type = np.float64) -> np.ndarray:
    """``a`` as a read-only C-contiguous array of ``dtype`` (a view where it already is one).

    numba compiles one specialisation of a kernel per argument types, and a read-only array
    and an F-ordered one are types of their own. The meshes' and states' arrays are
    read-only, arrays made on the way are not (a sparse solve returns F order), so the
    kernels' inputs all pass through here: each kernel then compiles once (a single-layer
    kernel takes minutes to compile on a cold cache, a Loop element kernel about 10 s).
    """
    v: np.ndarray = np.ascontiguousarray(a, dtype=dtype).view()
    v.flags.writeable = False
    return v
