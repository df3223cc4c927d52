r"""A bone surface given as a triangle mesh (STL, OBJ, PLY), read as a height field.

The mesh is in the robot base frame, **in millimetres** (the unit of every mesh file a CT
segmentation exports; :func:`read_mesh` converts to [m]). It must be a height field over the
path: above each point :math:`(x, y)` of the base xy plane at most one surface point, the bone
below, the robot above (like a height map). Between the vertices the surface is piecewise
linear, :math:`z = \sum_i \beta_i z_i` with the barycentric coordinates :math:`\beta` of
:math:`(x, y)` in the triangle's xy projection; the outward normal is the barycentric blend of
the vertex normals (each the area-weighted mean of its triangles' upward normals), normalised,
so that it turns continuously along the path (the facets' own normals jump at every edge, which
the orientation check would read as a bend of radius zero).

Every query is vectorised over a bucket grid built once at load time: the triangles are sorted
into square xy cells (side about the median edge) by their xy bounding box, so a query tests only
the few triangles of its cell. The queries run at load time only (the path's stations, normals
and the plan's checks); the control tick never touches the mesh.

Refused (:class:`MeshGeometryError`, where the path meets it): two surface points above one
another (a fold, an overhang, a doubled sheet), a vertical facet, a degenerate (zero-area)
triangle under the path.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..errors import UsoctlError
from .path import PathGeometryError
from .surface import Surface

#: Mesh file suffixes read (:func:`read_mesh`).
MESH_SUFFIXES = (".stl", ".obj", ".ply")
#: Most triangles a mesh may have (a CT patch of a sacrum: some 1e5).
MAX_TRIANGLES = 2_000_000
#: [m] Two surface heights above one (x, y) farther apart than this are two surface points.
HEIGHT_FIELD_TOL = 1e-9
#: [m^2] A triangle of less area than this is degenerate (1e-6 mm^2).
MIN_TRIANGLE_AREA = 1e-12
#: Smallest |n_z| of a facet's unit normal: steeper facets (within ~0.6 deg of vertical) are
#: refused, a height field cannot stand on them.
MIN_NORMAL_Z = 0.01
#: Most (cell, triangle) entries of the bucket grid (a memory bound: ~160 MB at most).
MAX_BUCKET_ENTRIES = 20_000_000
#: Query points x candidate triangles evaluated at once.
_MAX_CANDIDATES = 2_000_000
#: Barycentric slack of "inside a triangle" (points on a shared edge are in both).
_BARY_EPS = 1e-9


class MeshFileError(UsoctlError, ValueError):
    """A mesh file that cannot be read, or is no usable triangle mesh (the message says why)."""


class MeshGeometryError(PathGeometryError):
    """The mesh is not a height field (or has a degenerate triangle) where the path queries
    it; the message names the point [mm] and the triangles."""


def read_mesh(file: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [m] and triangles of a mesh file in millimetres (trimesh reads it).

    Args:
        file: An STL (ASCII or binary), OBJ or PLY file; coordinates in the base frame [mm].

    Returns:
        ``(vertices, faces)``: (V, 3) float [m] and (F, 3) int vertex indices.

    Raises:
        MeshFileError: unreadable, not a triangle mesh, empty, non-finite, beyond the limits.
    """
    import trimesh  # only a mesh surface needs it (about 0.3 s to import)

    suffix = file.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshFileError(
            f"{_name(file)}: suffix {suffix or '(none)'!r} not allowed; allowed: "
            f"{', '.join(MESH_SUFFIXES)} (a triangle mesh in mm)"
        )
    try:
        data = file.read_bytes()
    except OSError as e:
        raise MeshFileError(f"cannot read {_name(file)}: {e.strerror or e}") from e
    if not data.strip():
        raise MeshFileError(f"{_name(file)} is empty; allowed: a triangle mesh [mm]")
    if suffix == ".stl":
        _check_stl_layout(file, data)
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=suffix[1:], force="mesh", process=False)
    except Exception as e:  # trimesh raises anything from a garbled file: all are "unreadable"
        reason = " ".join(str(e).split())[:200] or type(e).__name__
        raise MeshFileError(
            f"{_name(file)} is no readable {suffix[1:].upper()} mesh: {reason}"
        ) from e
    faces = getattr(loaded, "faces", None)
    vertices = getattr(loaded, "vertices", None)
    if faces is None or vertices is None:
        raise MeshFileError(f"{_name(file)} is not a triangle mesh (no faces)")
    faces = np.asarray(faces)
    vertices = np.asarray(vertices, dtype=float)
    if vertices.size == 0:
        other = _what_else(data, suffix)
        if other:
            raise MeshFileError(
                f"{_name(file)} is not a triangle mesh but {other}; allowed: a triangle mesh [mm]"
            )
        raise MeshFileError(f"{_name(file)} is empty (no vertices); allowed: a triangle mesh [mm]")
    if faces.size == 0:
        raise MeshFileError(
            f"{_name(file)} is not a triangle mesh: {len(vertices)} vertices and no triangles "
            "(a point cloud or lines); allowed: a triangle mesh [mm]"
        )
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshFileError(
            f"{_name(file)} is not a triangle mesh (faces of shape {faces.shape}); allowed: "
            "triangles only"
        )
    if vertices.ndim != 2 or vertices.shape[1] != 3:  # e.g. an OBJ of 2-coordinate vertices
        raise MeshFileError(
            f"{_name(file)} has vertices of shape {vertices.shape}; allowed: x, y, z of each "
            "vertex [mm]"
        )
    if len(faces) > MAX_TRIANGLES:
        raise MeshFileError(
            f"{_name(file)} has {len(faces)} triangles; allowed: at most {MAX_TRIANGLES}"
        )
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshFileError(f"{_name(file)} has triangles indexing missing vertices")
    if not np.all(np.isfinite(vertices)):
        raise MeshFileError(f"{_name(file)} has non-finite vertex coordinates")
    # An STL is a soup of triangles: weld equal corners (exactly equal, as a writer repeats
    # them) so that neighbours share vertices and their normals.
    vertices, inverse = np.unique(vertices, axis=0, return_inverse=True)
    return vertices / 1000.0, inverse.reshape(-1)[faces].astype(np.int64)


def _name(file: Path) -> str:
    """The file's name for a message (quoted; shortened past 120 characters)."""
    text = repr(str(file))
    return text if len(text) <= 120 else f"{text[:100]}...{text[-12:]} ({len(text)} characters)"


def _what_else(data: bytes, suffix: str) -> str | None:
    """What a file with no mesh in it holds instead ("a point cloud of 3 points"), if trimesh
    reads anything from it."""
    import trimesh

    try:
        other = trimesh.load(io.BytesIO(data), file_type=suffix[1:], process=False)
    except Exception:  # nothing readable: the caller says "empty"
        return None
    count = len(getattr(other, "vertices", ()))
    if count == 0:
        return None
    return f"a {type(other).__name__} of {count} vertices and no triangles (points or lines)"


def _check_stl_layout(file: Path, data: bytes) -> None:
    """Refuse an STL that is neither binary (an 80-byte header, a triangle count n, then n
    records of 50 bytes) nor ASCII text (``solid`` ...): trimesh's message for such a file
    names whatever failed last, not the file's fault."""
    if len(data) >= 84:
        count = int.from_bytes(data[80:84], "little")
        if len(data) == 84 + 50 * count:
            return
    if data.lstrip()[:5].lower() == b"solid":
        try:
            data.decode("ascii")
        except UnicodeDecodeError as e:
            raise MeshFileError(
                f"{_name(file)} is no readable STL: an ASCII STL with a non-ASCII byte at "
                f"offset {e.start}"
            ) from e
        return
    count_text = f"{int.from_bytes(data[80:84], 'little')}" if len(data) >= 84 else "-"
    raise MeshFileError(
        f"{_name(file)} is no readable STL: {len(data)} bytes, not 84 + 50 n for a binary STL "
        f"of n = {count_text} triangles, and no ASCII 'solid' text; allowed: a binary or "
        "ASCII STL [mm]"
    )


class MeshSurface(Surface):
    r"""A height field :math:`z = h(x, y)` given by a triangle mesh in the base frame.

    Offsets are vertical, :math:`z - h(x, y)`, the projection along the base z axis (like
    :class:`~.surface.HeightMapSurface`). Points outside the mesh's xy footprint (or in a hole)
    are not :meth:`contains`-ed; :meth:`project` leaves them where they are and
    :meth:`normal` gives +z there (the path's builder refuses them by :meth:`contains`).

    Args:
        vertices: (V, 3) vertex positions [m].
        faces: (F, 3) vertex indices of the triangles (any winding: normals are taken upward).
    """

    kind = "triangle mesh"
    footprint = "triangles (seen from above, along -z)"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.asarray(vertices, dtype=float)
        self.faces = np.asarray(faces, dtype=np.int64)
        tri = self.vertices[self.faces]  # (F, 3, 3)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        #: (F,) triangle areas [m^2].
        self.areas = 0.5 * area2
        up = np.where(cross[:, 2:3] < 0.0, -cross, cross)
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = up / area2[:, None]
        #: (F,) triangles the queries refuse: degenerate (0) or vertical (1); -1 for usable.
        self.bad = np.full(len(self.faces), -1, dtype=np.int8)
        self.bad[~(self.areas >= MIN_TRIANGLE_AREA)] = 0
        self.bad[(self.bad < 0) & ~(unit[:, 2] >= MIN_NORMAL_Z)] = 1
        unit[self.bad >= 0] = 0.0
        # Vertex normals: the area-weighted sum of the incident upward facet normals.
        vn = np.zeros_like(self.vertices)
        for corner in range(3):
            np.add.at(vn, self.faces[:, corner], up * (self.bad < 0)[:, None])
        norm = np.linalg.norm(vn, axis=1)
        vn[norm > 0] /= norm[norm > 0, None]
        #: (V, 3) unit vertex normals (upward).
        self.vertex_normals = vn
        # xy barycentric solve per triangle: beta_1, beta_2 = inv(T) @ (p - v0).
        e1 = tri[:, 1, :2] - tri[:, 0, :2]
        e2 = tri[:, 2, :2] - tri[:, 0, :2]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        usable = self.bad < 0
        safe = np.where(usable, det, 1.0)
        self._inv = (
            np.stack([np.stack([e2[:, 1], -e2[:, 0]], 1), np.stack([-e1[:, 1], e1[:, 0]], 1)], 1)
            / safe[:, None, None]
        )  # (F, 2, 2)
        self._v0 = tri[:, 0, :2]
        self._lo, self._hi = tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1)
        self._z = tri[:, :, 2]
        # Bucket grid over the xy footprint, cells about the median edge long.
        lo, hi = tri[:, :, :2].min(axis=1), tri[:, :, :2].max(axis=1)
        edge = float(np.median(np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)))
        self.origin = lo.min(axis=0)
        extent = hi.max(axis=0) - self.origin
        cell = max(edge, float(extent.max()) / 1000.0, 1e-9)
        self.cell = cell
        self.shape = (np.floor(extent / cell).astype(int) + 1).tolist()
        c_lo = np.floor((lo - self.origin) / cell).astype(int)
        c_hi = np.floor((hi - self.origin) / cell).astype(int)
        span = c_hi - c_lo + 1
        counts = span[:, 0] * span[:, 1]
        if int(counts.sum()) > MAX_BUCKET_ENTRIES:
            raise MeshFileError(
                f"the mesh's triangles cover {int(counts.sum())} cells of its {cell * 1e3:.3g} "
                "mm bucket grid (huge or overlapping triangles: no height field); allowed: at "
                f"most {MAX_BUCKET_ENTRIES}"
            )
        owner = np.repeat(np.arange(len(tri)), counts)
        offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        cx = c_lo[owner, 0] + offs % span[owner, 0]
        cy = c_lo[owner, 1] + offs // span[owner, 0]
        key = cx * self.shape[1] + cy
        order = np.argsort(key, kind="stable")
        key, owner = key[order], owner[order]
        n_cells = self.shape[0] * self.shape[1]
        start = np.searchsorted(key, np.arange(n_cells + 1))
        width = int(np.diff(start).max())
        if n_cells * width > MAX_BUCKET_ENTRIES:
            busiest = int(np.argmax(np.diff(start)))
            at = (self.origin + cell * np.array(divmod(busiest, self.shape[1]))) * 1e3
            raise MeshFileError(
                f"{width} triangles over one {cell * 1e3:.3g} mm cell at ({at[0]:.1f}, "
                f"{at[1]:.1f}) mm (a mesh folded onto itself, or far finer there than its median "
                f"edge); allowed: at most {MAX_BUCKET_ENTRIES // n_cells} per cell"
            )
        #: (cells, width) triangle ids of each cell, -1 padded.
        self._buckets = np.full((n_cells, width), -1, dtype=np.int64)
        slot = np.arange(len(key)) - start[key]
        self._buckets[key, slot] = owner

    def _locate(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_locate_chunk` over chunks of ``p`` (the work arrays stay below ~2e6
        candidates)."""
        step = max(1, _MAX_CANDIDATES // self._buckets.shape[1])
        if len(p) <= step:
            return self._locate_chunk(p)
        parts = [self._locate_chunk(p[i : i + step]) for i in range(0, len(p), step)]
        return tuple(np.concatenate(a) for a in zip(*parts, strict=True))  # type: ignore[return-value]

    def _locate_chunk(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The triangle under each point (-1: none), its barycentric coordinates (k, 3) and the
        height there (k,) [m]; refuses a fold, a vertical or a degenerate triangle there."""
        k = len(p)
        ij = np.floor((p[:, :2] - self.origin) / self.cell).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] >= 0)
        ok &= ij[:, 1] < self.shape[1]
        cells = np.where(ok, ij[:, 0] * self.shape[1] + ij[:, 1], 0)
        cand = np.where(ok[:, None], self._buckets[cells], -1)  # (k, width)
        safe = np.maximum(cand, 0)
        d = p[:, None, :2] - self._v0[safe]
        b12 = np.einsum("kwij,kwj->kwi", self._inv[safe], d)
        bary = np.concatenate([1.0 - b12.sum(axis=2, keepdims=True), b12], axis=2)
        inside = (cand >= 0) & (bary >= -_BARY_EPS).all(axis=2)
        # A degenerate or vertical triangle has no xy barycentrics: its bounding box decides.
        in_box = (cand >= 0) & (self.bad[safe] >= 0)
        in_box &= (
            (p[:, None, :2] >= self._lo[safe] - 1e-9) & (p[:, None, :2] <= self._hi[safe] + 1e-9)
        ).all(axis=2)
        inside &= self.bad[safe] < 0
        bad = in_box
        if bad.any():
            i, w = np.argwhere(bad)[0]
            f = int(cand[i, w])
            what = "degenerate (zero-area)" if self.bad[f] == 0 else "vertical"
            raise MeshGeometryError(
                f"triangle {f} of the mesh under ({p[i, 0] * 1e3:.3f}, {p[i, 1] * 1e3:.3f}) mm "
                f"near the path is {what} (area {self.areas[f] * 1e6:.3g} mm^2); allowed: "
                f"triangles of at least {MIN_TRIANGLE_AREA * 1e6:g} mm^2, no steeper than "
                f"{np.degrees(np.arccos(MIN_NORMAL_Z)):.1f} deg"
            )
        z = np.einsum("kwi,kwi->kw", bary, self._z[safe])
        z_hi = np.where(inside, z, -np.inf).max(axis=1)
        z_lo = np.where(inside, z, np.inf).min(axis=1)
        fold = z_hi - z_lo > HEIGHT_FIELD_TOL
        if fold.any():
            i = int(np.argmax(fold))
            raise MeshGeometryError(
                f"the mesh is not a height field at ({p[i, 0] * 1e3:.3f}, "
                f"{p[i, 1] * 1e3:.3f}) mm near the path: surface points at z = "
                f"{z_lo[i] * 1e3:.4f} and {z_hi[i] * 1e3:.4f} mm above one another; allowed: "
                "one surface point above each (x, y) of the base frame (the bone below, the "
                "robot above: no fold, overhang or doubled sheet)"
            )
        first = np.argmax(inside, axis=1)
        found = inside[np.arange(k), first]
        face = np.where(found, cand[np.arange(k), first], -1)
        return face, bary[np.arange(k), first], np.where(found, z_hi, np.nan)

    def contains(self, points: np.ndarray) -> np.ndarray:
        face, _, _ = self._locate(np.asarray(points, dtype=float).reshape(-1, 3))
        return face >= 0

    def height(self, points: np.ndarray) -> np.ndarray:
        """:math:`h(x, y)` (k,) [m] under ``points`` (k, 3) (NaN outside the mesh)."""
        return self._locate(np.asarray(points, dtype=float).reshape(-1, 3))[2]

    def offset(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return p[:, 2] - self.height(p)

    def project(self, points: np.ndarray) -> np.ndarray:
        p = np.array(points, dtype=float).reshape(-1, 3)
        h = self.height(p)
        p[:, 2] = np.where(np.isnan(h), p[:, 2], h)
        return p

    def normal(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        face, bary, _ = self._locate(p)
        n = np.einsum("ki,kij->kj", bary, self.vertex_normals[self.faces[np.maximum(face, 0)]])
        n[face < 0] = (0.0, 0.0, 1.0)
        return n / np.linalg.norm(n, axis=1)[:, None]
