"""Geometry of curved cuts: bone surfaces and the cut path's local frame along its arc length.

Plain numpy (scipy for the height map's spline, trimesh to read a mesh file): the plan builds
it from a constraint set, the curved fixtures, the motion program and the metrics query it.
"""

from .mesh import MeshFileError, MeshGeometryError, MeshSurface, read_mesh
from .path import PathGeometryError, SurfacePath, build_path
from .surface import HeightMapSurface, PlaneSurface, Surface

__all__ = [
    "HeightMapSurface",
    "MeshFileError",
    "MeshGeometryError",
    "MeshSurface",
    "PathGeometryError",
    "PlaneSurface",
    "Surface",
    "SurfacePath",
    "build_path",
    "read_mesh",
]
