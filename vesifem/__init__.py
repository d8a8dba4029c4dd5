"""vesifem: 3D lipid vesicles in Stokes flow near a wall.

A closed triangulated membrane with Helfrich bending energy and local area incompressibility,
moving with the single-layer boundary-integral velocity of equal inner and outer viscosity (Oseen
tensor in free space, Blake tensor above a no-slip wall at y = 0), in a shear flow v∞ = γ̇ y e_x.

Sub-packages (the layout is the architecture):

* :mod:`vesifem.geometry` - the :class:`~vesifem.geometry.SurfaceMesh` value object, icospheres,
  gmsh ellipsoids, analytic spheroids and the shape measures of the paper;
* :mod:`vesifem.loop` - the Loop-subdivision finite elements (the paper's method, the reference);
* :mod:`vesifem.fem` - DOLFINx weak forms on the manifold mesh and the version shim;
* :mod:`vesifem.bem` - numba single-layer kernels and quadrature;
* :mod:`vesifem.dynamics` - the tension solve, integrators and scenes;
* :mod:`vesifem.io`, :mod:`vesifem.cli` - outputs, checkpoints and the command line.

Conventions (units, signs and factors) are stated once, in :mod:`vesifem.conventions`.
Heavy sub-packages (DOLFINx, numba kernels) are imported lazily.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from typing import Any

try:  # the installed package's metadata (pyproject.toml), not a second copy of the number
    __version__ = importlib.metadata.version("vesifem")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a bare source tree
    __version__ = "0+unknown"

_LAZY = {
    "make_operator": "vesifem.operators",
    "available_operators": "vesifem.operators",
    "Scene": "vesifem.dynamics.scene",
    "run": "vesifem.dynamics.run",
    "Result": "vesifem.dynamics.run",
    "VesicleState": "vesifem.dynamics.state",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'vesifem' has no attribute {name!r}")
