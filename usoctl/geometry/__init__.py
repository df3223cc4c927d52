"""Geometry of curved cuts: bone surfaces and the cut path's local frame along its arc length.

Plain numpy (and scipy for the height map's spline): the plan builds it from a constraint set,
the curved fixtures, the motion program and the metrics query it.
"""

from .path import PathGeometryError, SurfacePath, build_path
from .surface import HeightMapSurface, PlaneSurface, Surface

__all__ = [
    "HeightMapSurface",
    "PathGeometryError",
    "PlaneSurface",
    "Surface",
    "SurfacePath",
    "build_path",
]
