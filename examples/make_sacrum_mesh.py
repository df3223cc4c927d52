"""Make constraints/sacrum_patch.stl, the triangle-mesh twin of constraints/sacrum_patch.csv.

The height map's grid samples (1 mm apart, row j at y = -65 + j mm, column i at x = 500 + i
mm) become the mesh's vertices, each grid cell two triangles (split along its rising
diagonal); the mesh keeps the band x in [520, 580] mm (the S-curve and 20 mm to each side, the
band the plan's checks query) to keep the shipped file small. Binary STL, base frame, [mm].

    python examples/make_sacrum_mesh.py [OUT.stl] [--x-range 520 580]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
GRID_ORIGIN_MM = (500.0, -65.0)
GRID_SPACING_MM = (1.0, 1.0)


def grid_mesh(heights: np.ndarray, x: np.ndarray, y: np.ndarray) -> trimesh.Trimesh:
    """The triangulated grid: vertex (j, i) at (x[i], y[j], heights[j, i]) [mm]."""
    ny, nx = heights.shape
    xx, yy = np.meshgrid(x, y)
    vertices = np.column_stack([xx.ravel(), yy.ravel(), heights.ravel()])
    index = np.arange(ny * nx).reshape(ny, nx)
    a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
    c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()
    # Counter-clockwise seen from above: the facet normals point up, out of the bone.
    faces = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return trimesh.Trimesh(vertices, faces, process=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "out", nargs="?", type=Path, default=ROOT / "constraints" / "sacrum_patch.stl"
    )
    parser.add_argument("--x-range", nargs=2, type=float, default=(520.0, 580.0), metavar="MM")
    args = parser.parse_args(argv)
    heights = np.loadtxt(ROOT / "constraints" / "sacrum_patch.csv", delimiter=",", ndmin=2)
    x = GRID_ORIGIN_MM[0] + GRID_SPACING_MM[0] * np.arange(heights.shape[1])
    y = GRID_ORIGIN_MM[1] + GRID_SPACING_MM[1] * np.arange(heights.shape[0])
    keep = (x >= args.x_range[0]) & (x <= args.x_range[1])
    mesh = grid_mesh(heights[:, keep], x[keep], y)
    mesh.export(args.out, file_type="stl")
    print(f"{args.out}: {len(mesh.faces)} triangles, {args.out.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
