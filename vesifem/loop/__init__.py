"""Loop-subdivision finite elements: the paper's discretisation and vesifem's reference."""

from vesifem.loop.patches import tangent_aspect
from vesifem.loop.subdivision import (
    limit_matrix,
    loop_beta,
    subdivide,
    subdivision_matrix,
    subdivision_sphere,
)

__all__ = ["limit_matrix", "loop_beta", "subdivide", "subdivision_matrix", "subdivision_sphere",
           "tangent_aspect"]
