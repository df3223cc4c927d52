r"""A cut for review on the CT: planned line, tip path, depth profile and kerf in image frame.

Everything is computed in the robot base frame (the plan frame: origin at the entry, x along
the line, z the outward normal, [mm]) and mapped to the image with the registration's inverse,
:math:`p_{LPS} = R^T (p_{base} - t)`. Written (LPS, as Slicer reads them):

- ``planned_line.mrk.json``: a Line markup, entry -> end;
- ``tip_path.mrk.json``: a Curve markup through the executed tip path, the samples within
  ``near_mm`` of the surface (the approach from afar is left out), thinned to one point per
  :data:`PATH_STEP_MM` of travel;
- ``depth_profile.mrk.json``: a Curve markup through the deepest point of each depth bin
  (:func:`usoctl.analysis.metrics.depth_profile`) at the bin's centre, on the cut plane;
- ``kerf.obj``: the kerf as a triangle mesh (Wavefront OBJ, mm, LPS, ``# SPACE=LPS`` in its
  header, which Slicer reads as the file's coordinate system): one box per depth bin that the
  blade's edge reached, the bin's length along the line, the kerf width (the blade's
  thickness) across it, from the surface down to the deepest tip of the bins within half the
  edge's width (the tip is the centre of the straight edge, so the edge cuts that far on either
  side of it).

:func:`plan_preview` is the same for a constraint set before the cut (``usoctl export`` of a
``.toml``, and the OpenIGTLink stream's plan): the planned line or path, the floor under it and
the kerf volume (the blade's thickness across the cut surface, from the surface down to the
target depth, along the path) as a closed triangle mesh.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..analysis.metrics import depth_profile, to_plan_frame
from ..errors import DataError
from ..model.tool import ToolSpec
from ..plan import MM_PER_M, Plan
from .markups import markup_object, write_markups_json
from .registration import ImageRegistration, apply

PATH_STEP_MM = 0.5
"""[mm] Travel between two points of the exported tip path."""
MAX_PATH_POINTS = 5000
"""Most points of the exported tip path (Slicer stays responsive with a few thousand)."""

#: Box corners in units (x in [0, 1], y in [-1/2, 1/2], z in [-1, 0]) and its 12 triangles.
_BOX = np.array(
    [[x, y, z] for x in (0.0, 1.0) for y in (-0.5, 0.5) for z in (-1.0, 0.0)], dtype=float
)
_BOX_FACES = (
    (0, 1, 3), (0, 3, 2),  # x = 0
    (4, 6, 7), (4, 7, 5),  # x = 1
    (0, 4, 5), (0, 5, 1),  # y = -1/2
    (2, 3, 7), (2, 7, 6),  # y = +1/2
    (0, 2, 6), (0, 6, 4),  # z = -1 (the floor)
    (1, 5, 7), (1, 7, 3),  # z = 0 (the surface)
)  # fmt: skip


@dataclass(frozen=True)
class ReviewGeometry:
    """The exported geometry, image frame (LPS [mm]).

    Attributes:
        line: (2, 3) entry and end.
        path: (M, 3) thinned tip path.
        profile: (K', 3) deepest point of each non-empty bin.
        profile_depth_mm: (K',) the depths of those points [mm].
        kerf_vertices: (8 B, 3) vertices of the kerf boxes.
        kerf_faces: (12 B, 3) 0-based vertex indices of the triangles.
    """

    line: np.ndarray
    path: np.ndarray
    profile: np.ndarray
    profile_depth_mm: np.ndarray
    kerf_vertices: np.ndarray
    kerf_faces: np.ndarray


def thin_path(P: np.ndarray, step_mm: float = PATH_STEP_MM) -> np.ndarray:
    """Points of ``P`` (N, 3) one ``step_mm`` of travel apart (first and last kept)."""
    if len(P) <= 2:
        return P.copy()
    keep = [0]
    last = P[0]
    for i in range(1, len(P) - 1):
        if float(np.linalg.norm(P[i] - last)) >= step_mm:
            keep.append(i)
            last = P[i]
    keep.append(len(P) - 1)
    return P[keep]


def review_geometry(
    plan_frame_mm: np.ndarray,
    length_mm: float,
    tip_base_mm: np.ndarray,
    registration: ImageRegistration,
    kerf_width_mm: float,
    edge_width_mm: float = 0.0,
    near_mm: float = 10.0,
    bin_mm: float = 1.0,
) -> ReviewGeometry:
    """The review geometry of a cut (module docstring).

    Args:
        plan_frame_mm: (4, 4) plan frame in the base, translation [mm].
        length_mm: Line length L [mm].
        tip_base_mm: (N, 3) tip positions in the base [mm] (rows with NaN are skipped).
        registration: The image registration.
        kerf_width_mm: Width of the kerf across the line (the blade's thickness) [mm].
        edge_width_mm: Width of the cutting edge along the line [mm] (0: the tip's bins only).
        near_mm: Tip samples higher than this above the surface are left out of the path [mm].
        bin_mm: Depth bin [mm].

    Raises:
        DataError: no tip sample near the surface.
    """
    to_image = registration.base_in_image()
    F = plan_frame_mm
    P = np.asarray(tip_base_mm, dtype=float).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    p_plan = to_plan_frame(P, F)
    near = p_plan[:, 2] <= near_mm
    if not near.any():
        raise DataError(
            f"no tip sample within {near_mm:g} mm of the surface: the track never reached the "
            "planned line (wrong plan or frame?)"
        )
    first, last = np.flatnonzero(near)[[0, -1]]
    path = thin_path(P[first : last + 1])
    if len(path) > MAX_PATH_POINTS:
        path = path[np.linspace(0, len(path) - 1, MAX_PATH_POINTS).astype(int)]

    def plan_to_image(points_plan: np.ndarray) -> np.ndarray:
        return apply(to_image, apply(F, points_plan))

    edges, depth = depth_profile(p_plan, length_mm, bin_mm)
    full = np.isfinite(depth)
    centres = 0.5 * (edges[:-1] + edges[1:])
    profile_plan = np.column_stack([centres, np.zeros_like(centres), -depth])[full]
    # The edge's reach: bin j is cut as deep as the deepest tip within half the edge of it.
    kerf_depth = np.full(depth.shape, np.nan)
    reach = 0.5 * edge_width_mm + 0.5 * (edges[1] - edges[0])
    for j in range(depth.size):
        near_bins = full & (np.abs(centres - centres[j]) <= reach + 1e-9)
        if near_bins.any():
            kerf_depth[j] = float(np.max(depth[near_bins]))
    boxes_v: list[np.ndarray] = []
    boxes_f: list[np.ndarray] = []
    for j in (int(i) for i in np.flatnonzero(np.isfinite(kerf_depth))):
        scale = np.array([edges[j + 1] - edges[j], kerf_width_mm, kerf_depth[j]])
        corners = _BOX * scale + [edges[j], 0.0, 0.0]
        boxes_f.append(np.array(_BOX_FACES) + 8 * len(boxes_v))
        boxes_v.append(plan_to_image(corners))
    line_plan = np.array([[0.0, 0.0, 0.0], [length_mm, 0.0, 0.0]])
    return ReviewGeometry(
        line=plan_to_image(line_plan),
        path=apply(to_image, path),
        profile=plan_to_image(profile_plan) if len(profile_plan) else np.zeros((0, 3)),
        profile_depth_mm=depth[full],
        kerf_vertices=np.vstack(boxes_v) if boxes_v else np.zeros((0, 3)),
        kerf_faces=np.vstack(boxes_f) if boxes_f else np.zeros((0, 3), dtype=int),
    )


def obj_text(vertices: np.ndarray, faces: np.ndarray, comment: str = "") -> str:
    """A Wavefront OBJ of a triangle mesh (1-based indices in the file)."""
    lines = [f"# {c}" for c in comment.splitlines()]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def write_review(geometry: ReviewGeometry, folder: Path, name: str = "cut") -> list[Path]:
    """Write the review files into ``folder``; return their paths."""
    g = geometry
    files = [
        write_markups_json(
            folder / "planned_line.mrk.json",
            [markup_object("Line", g.line, ["entry", "end"], f"{name} plan", (0.2, 0.9, 0.2))],
        ),
        write_markups_json(
            folder / "tip_path.mrk.json",
            [markup_object("Curve", g.path, [""] * len(g.path), f"{name} tip", (1.0, 0.6, 0.0))],
        ),
    ]
    labels = [f"{d:.2f} mm" for d in g.profile_depth_mm]
    if len(g.profile):
        files.append(
            write_markups_json(
                folder / "depth_profile.mrk.json",
                [markup_object("Curve", g.profile, labels, f"{name} depth", (0.9, 0.1, 0.1))],
            )
        )
        kerf = folder / "kerf.obj"
        kerf.write_text(
            obj_text(
                g.kerf_vertices,
                g.kerf_faces,
                f"SPACE=LPS\nusoctl export: the kerf of {name} (one box per depth bin), mm",
            ),
            encoding="utf-8",
        )
        files.append(kerf)
    return files


PREVIEW_STEP_MM = 1.0
"""[mm] Arc length between two points of a previewed curved path (and of its floor)."""


@dataclass(frozen=True)
class PlanPreview:
    """A constraint set's planned cut, before cutting, in one frame (image LPS or base) [mm].

    Attributes:
        path: (M, 3) the planned line's ends, or points along the curved path.
        floor: (M, 3) the final floor under them (the floor depth along the local normal).
        kerf_vertices: (4 M, 3) the kerf volume's corners: at each path point the blade's
            thickness across the cut surface, from the surface down to the target depth.
        kerf_faces: (F, 3) 0-based triangles of the closed kerf volume, outward.
        curved: Whether the path is curved (a Curve markup) or a line (a Line markup).
        depth_mm: Target depth [mm]; floor_depth_mm: the floor's [mm]; width_mm: the kerf's.
    """

    path: np.ndarray
    floor: np.ndarray
    kerf_vertices: np.ndarray
    kerf_faces: np.ndarray
    curved: bool
    depth_mm: float
    floor_depth_mm: float
    width_mm: float


def _path_frames(plan: Plan, step_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, laterals and normals (each (M, 3)) along the planned cut, base [mm]."""
    if plan.path is None:
        F = plan.plan_frame
        ends = np.array([plan.entry, plan.entry + plan.length * F[:3, 0]]) * MM_PER_M
        return ends, np.tile(F[:3, 1], (2, 1)), np.tile(F[:3, 2], (2, 1))
    p = plan.path
    s_mm = p.s * MM_PER_M
    count = max(2, int(np.ceil(s_mm[-1] / step_mm)) + 1)
    at = np.searchsorted(s_mm, np.linspace(0.0, s_mm[-1], count))
    keep = np.unique(at.clip(0, len(s_mm) - 1))
    keep[-1] = len(s_mm) - 1
    return p.c[keep] * MM_PER_M, p.l[keep], p.n[keep]


def _tube_faces(m: int) -> np.ndarray:
    """Triangles of a closed tube of ``m`` rectangular sections (4 corners each), with caps."""
    faces = []
    for k in range(m - 1):
        a, b = 4 * k, 4 * (k + 1)
        for j in range(4):
            i0, i1 = a + j, a + (j + 1) % 4
            k0, k1 = b + j, b + (j + 1) % 4
            faces += [(i0, k0, k1), (i0, k1, i1)]
    last = 4 * (m - 1)
    faces += [(0, 1, 2), (0, 2, 3), (last, last + 2, last + 1), (last, last + 3, last + 2)]
    return np.array(faces, dtype=int)


def mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume of a closed triangle mesh (positive when its faces point outward)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def plan_preview(
    plan: Plan, to_frame_mm: np.ndarray, kerf_width_mm: float, step_mm: float = PREVIEW_STEP_MM
) -> PlanPreview:
    """The planned cut, floor and kerf volume of ``plan``, mapped by ``to_frame_mm``.

    Args:
        plan: The constraint set's plan (base frame).
        to_frame_mm: (4, 4) base -> the frame to show it in, translation [mm] (the
            registration's :meth:`~.registration.ImageRegistration.base_in_image`, or the
            identity for the base frame).
        kerf_width_mm: Width of the kerf across the cut (the blade's thickness) [mm].
        step_mm: Arc length between the points of a curved path [mm].
    """
    c, lat, n = _path_frames(plan, step_mm)
    depth = plan.target_depth * MM_PER_M
    floor_depth = plan.floor_depth * MM_PER_M
    h = 0.5 * kerf_width_mm
    corners = np.stack([c + h * lat, c - h * lat, c - h * lat - depth * n, c + h * lat - depth * n])
    vertices = corners.transpose(1, 0, 2).reshape(-1, 3)
    faces = _tube_faces(len(c))
    if mesh_volume(vertices, faces) < 0.0:
        faces = faces[:, ::-1].copy()
    return PlanPreview(
        path=apply(to_frame_mm, c),
        floor=apply(to_frame_mm, c - floor_depth * n),
        kerf_vertices=apply(to_frame_mm, vertices),
        kerf_faces=faces,
        curved=plan.path is not None,
        depth_mm=depth,
        floor_depth_mm=floor_depth,
        width_mm=kerf_width_mm,
    )


def write_plan_preview(preview: PlanPreview, folder: Path, name: str = "plan") -> list[Path]:
    """Write the preview for Slicer (image frame, LPS [mm]): ``<name>_cut.mrk.json`` (a Line or
    a Curve markup), ``<name>_floor.mrk.json`` (the same under the cut at the floor depth) and
    ``<name>_kerf.obj`` (the kerf volume, ``SPACE=LPS`` in its header as Slicer reads it)."""
    kind = "Curve" if preview.curved else "Line"
    labels = [""] * len(preview.path) if preview.curved else ["entry", "end"]
    cut = write_markups_json(
        folder / f"{name}_cut.mrk.json",
        [markup_object(kind, preview.path, labels, f"{name} cut", (0.2, 0.8, 0.2))],
    )
    floor = write_markups_json(
        folder / f"{name}_floor.mrk.json",
        [
            markup_object(
                kind,
                preview.floor,
                [""] * len(preview.floor) if preview.curved else ["floor entry", "floor end"],
                f"{name} floor {preview.floor_depth_mm:g} mm",
                (0.9, 0.1, 0.1),
            )
        ],
    )
    kerf = folder / f"{name}_kerf.obj"
    kerf.write_text(
        obj_text(
            preview.kerf_vertices,
            preview.kerf_faces,
            f"SPACE=LPS\nusoctl export: the planned kerf of {name}, {preview.width_mm:g} mm wide, "
            f"{preview.depth_mm:g} mm deep (floor at {preview.floor_depth_mm:g} mm), mm",
        ),
        encoding="utf-8",
    )
    return [cut, floor, kerf]


def tool_model(tool: ToolSpec, sections: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """The blade and the handpiece as one triangle mesh in the tip frame [mm].

    The blade is its box (:meth:`~usoctl.model.tool.ToolSpec.blade_vertices`), the handpiece
    a cylinder of ``sections`` sides along the flange z axis from the flange (as the MuJoCo
    model has them). Shown under the streamed tip transform, it is the tool where the robot
    measures it.

    Returns:
        (vertices (N, 3) [mm], faces (F, 3)), each part closed with outward faces.
    """
    import trimesh  # only the tool model needs it (about 0.3 s to import)

    blade = trimesh.convex.convex_hull(tool.blade_vertices() * MM_PER_M)
    hp = trimesh.creation.cylinder(
        radius=tool.handpiece_radius * MM_PER_M,
        height=tool.handpiece_length * MM_PER_M,
        sections=sections,
    )
    flange_in_tip = np.linalg.inv(tool.tip_in_flange)
    shift = np.eye(4)
    shift[2, 3] = 0.5 * tool.handpiece_length * MM_PER_M
    to_tip = flange_in_tip.copy()
    to_tip[:3, 3] *= MM_PER_M
    hp.apply_transform(to_tip @ shift)
    vertices = np.vstack([blade.vertices, hp.vertices])
    faces = np.vstack([blade.faces, hp.faces + len(blade.vertices)])
    return np.asarray(vertices, dtype=float), np.asarray(faces, dtype=int)
