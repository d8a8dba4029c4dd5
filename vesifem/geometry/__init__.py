"""Surface geometry: the mesh value object, generators, analytic spheroids, shape measures."""

from vesifem.geometry.gmsh_mesh import gmsh_ellipsoid
from vesifem.geometry.measures import ShapeMeasures, area_volume, measures
from vesifem.geometry.mesh import MeshError, SurfaceMesh, Topology
from vesifem.geometry.shapes import (
    edge_table,
    ellipsoid_max_curvature,
    ellipsoid_mesh,
    icosphere,
    map_to_ellipsoid,
    project_to_ellipsoid,
    refine_midpoint,
    scale_to_ellipsoid,
    split_triangles,
    to_order2,
)
from vesifem.geometry.spheroid import (
    reduced_volume,
    spheroid_area,
    spheroid_bending_force,
    spheroid_curvatures,
    spheroid_energy,
    spheroid_for_reduced_volume,
)

__all__ = [
    "MeshError",
    "ShapeMeasures",
    "SurfaceMesh",
    "Topology",
    "area_volume",
    "edge_table",
    "ellipsoid_max_curvature",
    "ellipsoid_mesh",
    "gmsh_ellipsoid",
    "icosphere",
    "map_to_ellipsoid",
    "measures",
    "project_to_ellipsoid",
    "reduced_volume",
    "refine_midpoint",
    "scale_to_ellipsoid",
    "spheroid_area",
    "spheroid_bending_force",
    "spheroid_curvatures",
    "spheroid_energy",
    "spheroid_for_reduced_volume",
    "split_triangles",
    "to_order2",
]
