r"""A cut path on a bone surface: its local frame by arc length and by closest point.

The path is stored as *stations* :math:`c_i` on the surface, a fixed spacing apart in arc
length (:data:`STATION_SPACING`), each with the local frame

.. math::

    t_i \ \text{(tangent, along the cut)},\qquad n_i \ \text{(outward surface normal)},\qquad
    l_i = n_i \times t_i \ \text{(lateral)},

the same convention as the straight plan frame (x along the line, z the normal, y = z x x).
Between stations :math:`i` and :math:`i+1` the point and the frame are interpolated linearly,
:math:`c(u) = c_i + u\,\Delta c_i`, :math:`t(u) = t_i + u\,\Delta t_i`, ... for
:math:`u \in [0, 1]`; before the first and after the last station the path goes on straight
along its end tangent with the end frame. That polyline *is* the path for every user (fixtures,
motion, metrics): a spline is sampled into it once, at load, within
:math:`\Delta s^2 / (8 R)` of the spline (0.16 um at R = 50 mm).

**Path coordinates of a point** :math:`p` (:meth:`SurfacePath.locate`): the foot
:math:`u^*` of the perpendicular from :math:`p` onto the path, the root in the segment of

.. math::

    g(u) = t(u)^T \big(p - c(u)\big) = 0

(a quadratic in :math:`u`, two Newton steps from its linear root), then

.. math::

    s = s_i + u^* \ell_i,\qquad y = l(u^*)^T (p - c(u^*)),\qquad z = n(u^*)^T (p - c(u^*)),

arc length, lateral offset from the cut surface (the ribbon swept by the normal along the
path) and height above the local surface (the tangent plane at the foot). Their gradients
w.r.t. :math:`p` follow from :math:`\partial u^* / \partial p = -t(u^*) / g'(u^*)`:

.. math::

    \nabla y = l + \big(\Delta l^T (p - c) - l^T \Delta c\big)\,\partial u^*/\partial p,

and likewise for :math:`z` with :math:`n`, and :math:`\nabla s = \ell_i\,\partial u^*/\partial p`.
The station nearest :math:`p` is found coarse to fine (every :data:`COARSE`-th station, then
the stations around it), so a query costs O(stations / COARSE) per point. For a straight path
on a plane every :math:`\Delta t, \Delta l, \Delta n` is zero and the coordinates are exactly
the plan-frame coordinates of the straight line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from scipy.interpolate import CubicSpline

from ..errors import UsoctlError
from ..transforms import frame_from_line
from .surface import Surface

#: [m] Arc length between stations.
STATION_SPACING = 0.25e-3
#: Every COARSE-th station is searched first.
COARSE = 8
#: [m] A given path point may lie at most this far off the surface (as the line's end: 0.1 mm).
MAX_SURFACE_OFFSET = 0.1e-3
#: [m] The surface may rise at most this far above the path's local tangent plane near the
#: path (the keep-out measures heights from those planes: a bulge would hide bone above them).
MAX_BULGE = 0.01e-3
#: [m] Half-width of the band around the path in which the bulge is checked.
BULGE_BAND = 20e-3
#: Share of the corridor the blade's chord may take on a bend (the rest is left to tracking).
CHORD_SHARE = 0.5
#: A segment whose frame changes by less than this is straight (no curvature term).
STRAIGHT_TOLERANCE = 1e-12


class PathGeometryError(UsoctlError, ValueError):
    """A path the blade cannot follow.

    Attributes:
        arc_length: Where along the path [m] (``None`` when nowhere in particular).
    """

    def __init__(self, message: str, arc_length: float | None = None):
        super().__init__(message)
        self.arc_length = arc_length


class PathQuery(NamedTuple):
    """Path coordinates of k points (:meth:`SurfacePath.locate`).

    Attributes:
        coords: (k, 3) arc length s, lateral y, height z [m].
        grads: (k, 3, 3) their gradients w.r.t. the point: ``grads[k, a]`` = d coord_a / dp.
        tangent: (k, 3) interpolated tangent at the foot.
        normal: (k, 3) interpolated normal at the foot.
        d_tangent: (k, 3) change of the tangent over the foot's segment (zero off the path).
        d_normal: (k, 3) change of the normal over the foot's segment.
        du_dp: (k, 3) gradient of the foot's segment parameter w.r.t. the point.
    """

    coords: np.ndarray
    grads: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    d_tangent: np.ndarray
    d_normal: np.ndarray
    du_dp: np.ndarray


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1)[:, None]


class SurfacePath:
    """Stations of a path on a surface and their local frames (module docstring).

    Args:
        points: (N, 3) stations on the surface [m], N >= 2, consecutive ones distinct.
        normals: (N, 3) outward unit surface normals at them.
        frame: For stations on a straight line on a plane, the line's frame to use as is (4, 4)
            (:meth:`straight` passes the plan frame, so that the path's frame is the plan's
            bit for bit); by default :func:`~usoctl.transforms.frame_from_line` of the first
            and last station.

    Attributes:
        plane_frame: (4, 4) for a straight path on a plane, the frame whose coordinates *are*
            the path coordinates (origin the first station, x the tangent, y the lateral, z
            the normal: arc length = x, lateral = y, height = z, beyond the ends too);
            ``None`` for a curved path. The fixtures' zero-curvature branch reads it: affine
            coordinates, constant gradients, no closest-point query.

    Raises:
        PathGeometryError: fewer than two stations, or two consecutive ones equal.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, frame: np.ndarray | None = None):
        c = np.array(points, dtype=float)
        n = _unit_rows(np.array(normals, dtype=float))
        if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2 or n.shape != c.shape:
            raise PathGeometryError(f"a path needs (N >= 2, 3) stations, got {c.shape}")
        dc = np.diff(c, axis=0)
        seg_len = np.linalg.norm(dc, axis=1)
        if not np.all(seg_len > 0.0):
            i = int(np.argmin(seg_len))
            raise PathGeometryError(f"stations {i} and {i + 1} coincide", None)
        # Tangent: central differences (second-order one-sided at the ends), in the tangent
        # plane.
        d = np.empty_like(c)
        d[1:-1] = c[2:] - c[:-2]
        if len(c) >= 3:
            d[0] = -3.0 * c[0] + 4.0 * c[1] - c[2]
            d[-1] = 3.0 * c[-1] - 4.0 * c[-2] + c[-3]
        else:
            d[0] = d[-1] = dc[0]
        d -= np.einsum("kj,kj->k", d, n)[:, None] * n
        t = _unit_rows(d)
        lat = np.cross(n, t)
        #: Whether the frame turns anywhere (a straight path on a plane: False).
        self.curved = bool(
            max(np.abs(np.diff(a, axis=0)).max() for a in (t, lat, n)) > STRAIGHT_TOLERANCE
        )
        self.plane_frame: np.ndarray | None = None
        if not self.curved:
            # Straight on a plane: one frame, the straight line's (frame_from_line), exactly
            # (differences of rounded stations would turn it by ~1e-13).
            if frame is None:
                frame = frame_from_line(c[0], c[-1], n[0])
            self.plane_frame = np.array(frame, dtype=float)
            self.plane_frame[:3, 3] = c[0]
            t, lat, n = (np.tile(self.plane_frame[:3, a], (len(c), 1)) for a in range(3))
        self.s = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.c, self.t, self.n, self.l = c, t, n, lat
        self.dc = dc
        self.dt, self.dl, self.dn = np.diff(t, axis=0), np.diff(lat, axis=0), np.diff(n, axis=0)
        self.seg_len = seg_len
        self.stations = len(c)
        self._coarse = np.unique(np.r_[np.arange(0, len(c), COARSE), len(c) - 1])
        self._coarse_c = c[self._coarse]
        self._window = np.arange(-COARSE, COARSE + 1)
        self._coarse_sq = (self._coarse_c**2).sum(axis=1)
        self._station_sq = (c**2).sum(axis=1)
        self._rows = np.arange(64)
        # Per segment, packed for one gather per query: t, dt, dc, l, dl, n, dn.
        self._seg = np.stack(
            [t[:-1], self.dt, dc, self.l[:-1], self.dl, n[:-1], self.dn], axis=1
        ).copy()
        self.t_dc = (t[:-1] * dc).sum(axis=1)
        self.dt_dc = (self.dt * dc).sum(axis=1)
        #: (N, 3, 3) rows t, l, n of every station.
        self._frames = np.stack([t, self.l, n], axis=1)
        # The compiled query (imported here: numba costs ~0.5 s to import, straight cuts
        # never need it).
        from . import _locate

        self._kernel = _locate.locate_kernel
        #: (A query into a caller's arrays has no warm start of its coarse search.)
        self._no_warm_start = np.zeros((0, _locate.WARM_FLOATS))
        self._buffered = _locate.locate_pose_buffered
        self._buffered_transform = _locate.locate_transform_buffered
        #: The stations, segments and frames packed in one array (one kernel argument).
        self._table = _locate.pack_table(c, self.s, self._seg, seg_len, self._frames, COARSE)

    @classmethod
    def straight(cls, entry: np.ndarray, end: np.ndarray, normal: np.ndarray) -> SurfacePath:
        """A straight line on a plane as a path of zero curvature: two stations, ``entry`` and
        the end moved onto the plane through ``entry`` (the line's component perpendicular to
        ``normal``), one frame (:func:`~usoctl.transforms.frame_from_line`).

        Its path coordinates are the plan-frame coordinates of the line (to round-off, beyond
        its ends too): arc length = x, lateral = y, height = z.

        Raises:
            PathGeometryError: the line has no length across the normal.
        """
        frame = frame_from_line(np.asarray(entry, float), np.asarray(end, float), normal)
        d = np.asarray(end, float) - frame[:3, 3]
        length = float(d @ frame[:3, 0])
        stations = np.array([frame[:3, 3], frame[:3, 3] + length * frame[:3, 0]])
        return cls(stations, np.array([frame[:3, 2], frame[:3, 2]]), frame=frame)

    @property
    def length(self) -> float:
        """Arc length of the path [m]."""
        return float(self.s[-1])

    @property
    def entry_frame(self) -> np.ndarray:
        """(4, 4) the local frame at the path's start: origin the first station, x the tangent,
        y the lateral, z the normal (of a straight path: :attr:`plane_frame`)."""
        if self.plane_frame is not None:
            return self.plane_frame.copy()
        frame = np.eye(4)
        frame[:3, 0], frame[:3, 1], frame[:3, 2], frame[:3, 3] = (
            self.t[0],
            self.l[0],
            self.n[0],
            self.c[0],
        )
        return frame

    # -- by arc length -----------------------------------------------------------------------

    def frame_at(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Point, tangent, lateral and normal (each (3,)) at arc length ``s`` [m].

        Beyond the ends the path goes on straight along its end tangent (end frame).
        """
        if s <= 0.0:
            return self.c[0] + s * self.t[0], self.t[0], self.l[0], self.n[0]
        if s >= self.s[-1]:
            return (self.c[-1] + (s - self.s[-1]) * self.t[-1], self.t[-1], self.l[-1], self.n[-1])
        i = min(int(np.searchsorted(self.s, s, side="right")) - 1, self.stations - 2)
        u = (s - self.s[i]) / self.seg_len[i]
        return (
            self.c[i] + u * self.dc[i],
            self.t[i] + u * self.dt[i],
            self.l[i] + u * self.dl[i],
            self.n[i] + u * self.dn[i],
        )

    # -- by closest point --------------------------------------------------------------------

    def _nearest_station(self, p: np.ndarray) -> np.ndarray:
        # |p - c|^2 = |c|^2 - 2 p.c (+ |p|^2, the same for every station of a point).
        d2 = self._coarse_sq - 2.0 * (p @ self._coarse_c.T)
        i0 = self._coarse[d2.argmin(axis=1)]
        window = i0[:, None] + self._window
        np.clip(window, 0, self.stations - 1, out=window)
        d2 = self._station_sq[window] - 2.0 * np.einsum("kj,kwj->kw", p, self.c[window])
        return window[self._rows[: len(p)], d2.argmin(axis=1)]

    def locate(self, points: np.ndarray) -> PathQuery:
        """Path coordinates of ``points`` (k, 3) [m] and their gradients (module docstring).

        The compiled kernel (:mod:`._locate`); :meth:`locate_reference` is the same in numpy.
        """
        p = np.ascontiguousarray(points, dtype=float)
        k = len(p)
        out = PathQuery(
            np.empty((k, 3)),
            np.empty((k, 3, 3)),
            np.empty((k, 3)),
            np.empty((k, 3)),
            np.empty((k, 3)),
            np.empty((k, 3)),
            np.empty((k, 3)),
        )
        self.locate_into(p, out)
        return out

    def locate_into(self, points: np.ndarray, out: PathQuery) -> PathQuery:
        """:meth:`locate` into preallocated arrays (the tick: nothing allocated)."""
        self._kernel(
            points,
            self.c,
            self.s,
            self._seg,
            self.seg_len,
            self._frames,
            self._coarse,
            COARSE,
            out.coords,
            out.grads,
            out.tangent,
            out.normal,
            out.d_tangent,
            out.d_normal,
            out.du_dp,
            self._no_warm_start,
        )
        return out

    def locate_buffered(
        self,
        points: np.ndarray,
        pose: tuple[np.ndarray, np.ndarray, np.ndarray] | np.ndarray,
        key: np.ndarray,
        buf: np.ndarray,
        rows: int,
    ) -> bool:
        """:meth:`locate_into` of a body's points at a pose, in one compiled call of few
        arguments (the control tick), skipped when ``key`` holds the pose already.

        Args:
            points: (K, 3) the body's points in its frame [m].
            pose: ``(position, rotation, deflection)`` (the query at ``position +
                deflection``), or a (4, 4) transform.
            key: (13,) the pose last located (NaN: none, :func:`new_pose_key`) and, at
                index 12, the lowest height of the K points there [m]; updated.
            buf: The pose buffer (:func:`pose_buffer_size` ``(K, rows)``): the query of the
                ``rows`` located points (past K: the position), the offsets :math:`R p_k`, the
                points in the world (:func:`pose_buffer_query` gives the query's views).
            rows: Located points, >= K.

        Returns:
            Whether it located (False: ``key`` held the pose, bit for bit).
        """
        if isinstance(pose, tuple):
            position, rotation, deflection = pose
            return bool(
                self._buffered(
                    points, position, rotation, deflection, key, self._table, self._coarse,
                    buf, rows,
                )
            )  # fmt: skip
        return bool(
            self._buffered_transform(points, pose, key, self._table, self._coarse, buf, rows)
        )

    def buffered_pose_query(self) -> tuple[Any, np.ndarray, np.ndarray]:
        """The compiled entry :meth:`locate_buffered` calls for a ``(position, rotation,
        deflection)`` pose, and this path's arguments to it: ``kernel(points, position,
        rotation, deflection, key, table, coarse, buf, rows)`` returns whether it located
        (for a caller that queries every tick: one Python call fewer)."""
        return self._buffered, self._table, self._coarse

    def locate_reference(self, points: np.ndarray) -> PathQuery:
        """:meth:`locate` in numpy (the definition the kernel is tested against)."""
        p = np.asarray(points, dtype=float)
        k = len(p)
        if k > len(self._rows):
            self._rows = np.arange(k)
        last = self.stations - 1
        i = self._nearest_station(p)
        d = p - self.c[i]
        seg = i - ((self.t[i] * d).sum(axis=1) < 0.0)
        before = seg < 0
        after = seg > last - 1
        if before.any() or after.any():
            seg = np.clip(seg, 0, last - 1)
            d = p - self.c[seg]
        elif (seg != i).any():
            d = p - self.c[seg]
        f = self._seg[seg]  # (k, 6, 3): t, dt, dc, l, dl, n, dn rows packed (see __init__)
        ti, dt, dc, li, dl, ni, dn = (f[:, j] for j in range(7))
        a0 = (ti * d).sum(axis=1)
        a1 = (dt * d).sum(axis=1) - self.t_dc[seg]
        a2 = -self.dt_dc[seg]
        u = -a0 / a1
        if self.curved:
            for _ in range(2):
                u -= (a0 + u * (a1 + a2 * u)) / (a1 + 2.0 * a2 * u)
        dg = a1 + 2.0 * a2 * u
        before |= (seg == 0) & (u < 0.0)
        after |= (seg == last - 1) & (u > 1.0)
        clamped = (u < 0.0) | (u > 1.0)
        if clamped.any():
            np.clip(u, 0.0, 1.0, out=u)
        uc = u[:, None]
        r = d - uc * dc
        tu = ti + uc * dt
        lu = li + uc * dl
        nu = ni + uc * dn
        du_dp = tu / -dg[:, None]
        if clamped.any():
            du_dp[clamped] = 0.0
        coords = np.empty((k, 3))
        coords[:, 0] = self.s[seg] + u * self.seg_len[seg]
        coords[:, 1] = (lu * r).sum(axis=1)
        coords[:, 2] = (nu * r).sum(axis=1)
        grads = np.empty((k, 3, 3))
        grads[:, 0] = self.seg_len[seg][:, None] * du_dp
        if self.curved:
            grads[:, 1] = lu + ((dl * r).sum(axis=1) - (lu * dc).sum(axis=1))[:, None] * du_dp
            grads[:, 2] = nu + ((dn * r).sum(axis=1) - (nu * dc).sum(axis=1))[:, None] * du_dp
        else:
            grads[:, 1] = lu - (lu * dc).sum(axis=1)[:, None] * du_dp
            grads[:, 2] = nu - (nu * dc).sum(axis=1)[:, None] * du_dp
        d_tangent, d_normal = dt, dn
        # Off the ends: the straight extension along the end tangent, with the end frame.
        for mask, j in ((before, 0), (after, last)):
            if not mask.any():
                continue
            d_tangent, d_normal = d_tangent.copy(), d_normal.copy()
            rj = p[mask] - self.c[j]
            coords[mask, 0] = self.s[j] + rj @ self.t[j]
            coords[mask, 1] = rj @ self.l[j]
            coords[mask, 2] = rj @ self.n[j]
            grads[mask] = self._frames[j]
            tu[mask], nu[mask] = self.t[j], self.n[j]
            d_tangent[mask] = d_normal[mask] = du_dp[mask] = 0.0
        return PathQuery(coords, grads, tu, nu, d_tangent, d_normal, du_dp)

    def coordinates(self, points: np.ndarray, chunk: int = 20000) -> np.ndarray:
        """(k, 3) arc length, lateral offset and height [m] of ``points`` (k, 3) [m]."""
        p = np.asarray(points, dtype=float)
        out = np.empty((len(p), 3))
        for a in range(0, len(p), chunk):
            out[a : a + chunk] = self.locate(p[a : a + chunk]).coords
        return out

    # -- shape -------------------------------------------------------------------------------

    def curvatures(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r"""Per segment (N-1,): geodesic curvature :math:`\kappa_g = \Delta t^T \bar l / \ell`
        [1/m] (the bend in the surface), normal curvature :math:`\kappa_n = \Delta t^T \bar n
        / \ell` and the turn rate of the normal :math:`\|\Delta n\| / \ell` [rad/m]."""
        l_mid = 0.5 * (self.l[1:] + self.l[:-1])
        n_mid = 0.5 * (self.n[1:] + self.n[:-1])
        kg = np.einsum("kj,kj->k", self.dt, l_mid) / self.seg_len
        kn = np.einsum("kj,kj->k", self.dt, n_mid) / self.seg_len
        turn = np.linalg.norm(self.dn, axis=1) / self.seg_len
        return kg, kn, turn


def _arc_of_params(params: np.ndarray, dense_param: np.ndarray, arc: np.ndarray) -> np.ndarray:
    return np.interp(params, dense_param, arc)


def build_path(
    points: np.ndarray,
    surface: Surface,
    interpolation: str = "spline",
    spacing: float = STATION_SPACING,
) -> SurfacePath:
    """The path through ``points`` on ``surface``, sampled into stations ``spacing`` apart.

    Args:
        points: (P, 3) given path points [m], P >= 2, each within :data:`MAX_SURFACE_OFFSET`
            of the surface.
        surface: The bone surface.
        interpolation: ``"spline"`` (a cubic spline through the points by chord length,
            not-a-knot ends; a straight line through two) or ``"polyline"`` (straight segments).
        spacing: Arc length between stations [m].

    Raises:
        PathGeometryError: a point off the surface or outside a height map, two equal
            consecutive points (each with the arc length where).
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
        raise PathGeometryError(f"a path needs at least 2 points (P, 3), got shape {p.shape}")
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    chord = np.concatenate([[0.0], np.cumsum(steps)])
    if not np.all(steps > 0.0):
        j = int(np.argmin(steps))
        raise PathGeometryError(
            f"points {j} and {j + 1} are equal: consecutive points must differ", chord[j]
        )
    inside = surface.contains(p)
    if not inside.all():
        j = int(np.argmin(inside))
        raise PathGeometryError(
            f"point {j} ({np.round(p[j] * 1e3, 3).tolist()} mm) is outside the "
            f"{surface.kind}'s {surface.footprint}; allowed: points over it",
            chord[j],
        )
    off = surface.offset(p)
    worst = int(np.argmax(np.abs(off)))
    if abs(off[worst]) > MAX_SURFACE_OFFSET:
        side = "above" if off[worst] > 0 else "below"
        raise PathGeometryError(
            f"point {worst} ({np.round(p[worst] * 1e3, 3).tolist()} mm) is "
            f"{abs(off[worst]) * 1e3:.3g} mm {side} the {surface.kind}; allowed: at most "
            f"{MAX_SURFACE_OFFSET * 1e3:g} mm off it (points are not projected silently)",
            chord[worst],
        )
    dense_param = np.linspace(0.0, chord[-1], max(2, math.ceil(chord[-1] / (spacing / 4)) + 1))
    if interpolation == "spline" and len(p) >= 3:
        dense = CubicSpline(chord, p, bc_type="not-a-knot")(dense_param)
    elif interpolation in ("spline", "polyline"):
        dense = np.column_stack([np.interp(dense_param, chord, p[:, a]) for a in range(3)])
    else:
        raise PathGeometryError(
            f"interpolation {interpolation!r} not allowed; allowed: 'spline', 'polyline'"
        )
    outside = ~surface.contains(dense)
    dense = surface.project(dense)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    if outside.any():
        j = int(np.argmax(outside))
        raise PathGeometryError(
            f"the path leaves the {surface.kind}'s {surface.footprint}; allowed: a path over it "
            "all along (no hole, no edge under it)",
            arc[j],
        )
    count = max(2, math.ceil(arc[-1] / spacing) + 1)
    s = np.linspace(0.0, arc[-1], count)
    stations = np.column_stack([np.interp(s, arc, dense[:, a]) for a in range(3)])
    stations[0], stations[-1] = dense[0], dense[-1]
    stations = surface.project(stations)
    return SurfacePath(stations, surface.normal(stations))


def minimum_radius(lateral: float, blade_width: float, blade_thickness: float) -> float:
    r"""Smallest bend radius [m] (geodesic, in the surface) the straight blade can follow.

    The edge (width :math:`w`) is a chord of the bend with the tip on the path: its ends lie
    :math:`\sqrt{w^2/4 + R^2} - R` outside it, the blade's outer corners (thickness
    :math:`b`) :math:`\sqrt{w^2/4 + (R + b/2)^2} - R` outside it. Allowing the chord
    :data:`CHORD_SHARE` of the corridor, :math:`\lambda = \text{share} \cdot w_{lat}`, the
    corridor on the edge ends and the kerf (half-width :math:`\lambda + b/2` for the corners)
    hold when

    .. math::

        R \ge R_{min} = \max\Big(\frac{w^2/4 - \lambda^2}{2\lambda},\;
        \frac{w^2/4 - \lambda^2}{2\lambda} - \frac{b}{2}\Big)
        = \frac{w^2/4 - \lambda^2}{2\lambda}

    (the corridor binds; 40.9 mm for w = 6.4 mm and a 0.25 mm corridor).
    """
    lam = CHORD_SHARE * lateral
    corridor = (blade_width**2 / 4.0 - lam**2) / (2.0 * lam)
    kerf = corridor - blade_thickness / 2.0
    return max(corridor, kerf, 0.0)


def check_followable(
    path: SurfacePath,
    surface: Surface,
    *,
    lateral: float,
    orientation: float,
    blade_width: float,
    blade_thickness: float,
    band: float = BULGE_BAND,
) -> None:
    """Refuse a path the blade cannot follow, naming the reason and where (arc length).

    - a bend tighter than :func:`minimum_radius`;
    - the surface normal turning between the tip and an end of the edge (over :math:`w/2`)
      by more than the orientation tolerance (the blade, straight and held within it of the
      normal at the tip, would not be within it of the local normal along its edge);
    - the path coming within one blade width of itself (a self-intersection, or two parts of
      the cut the blade would confuse) between points more than :math:`\\pi R_{min}` apart;
    - the surface rising more than :data:`MAX_BULGE` above the path's local tangent planes
      within ``band`` of the path (the keep-out measures heights from those planes).

    Raises:
        PathGeometryError: with the arc length [m].
    """
    r_min = minimum_radius(lateral, blade_width, blade_thickness)
    kg, _, turn = path.curvatures()
    mid = 0.5 * (path.s[1:] + path.s[:-1])
    j = int(np.argmax(np.abs(kg)))
    if abs(kg[j]) > 0.0 and 1.0 / abs(kg[j]) < r_min:
        raise PathGeometryError(
            f"the path bends with a radius of {1e3 / abs(kg[j]):.3g} mm at s = "
            f"{mid[j] * 1e3:.2f} mm; allowed: at least {r_min * 1e3:.3g} mm, R_min = "
            f"(w^2/4 - lambda^2) / (2 lambda) for the blade's edge w = {blade_width * 1e3:g} mm "
            f"(thickness {blade_thickness * 1e3:g} mm) and half the corridor, lambda = "
            f"{CHORD_SHARE * lateral * 1e3:g} mm (a wider tolerances.lateral_mm allows tighter "
            "bends)",
            float(mid[j]),
        )
    j = int(np.argmax(turn))
    under_edge = float(turn[j]) * blade_width / 2.0
    if under_edge > orientation:
        raise PathGeometryError(
            f"the surface normal turns by {math.degrees(under_edge):.3g} deg over half the "
            f"blade's edge ({blade_width * 1e3 / 2:g} mm) at s = {mid[j] * 1e3:.2f} mm (radius "
            f"{1e3 / float(turn[j]):.3g} mm); allowed: at most the orientation tolerance, "
            f"{math.degrees(orientation):.3g} deg",
            float(mid[j]),
        )
    step = max(1, round(1e-3 / float(np.mean(path.seg_len))))  # ~1 mm apart
    idx = np.arange(0, path.stations, step)
    sub, s_sub = path.c[idx], path.s[idx]
    far = np.abs(s_sub[:, None] - s_sub[None]) > math.pi * max(r_min, blade_width)
    dist = np.linalg.norm(sub[:, None] - sub[None], axis=2)
    close = far & (dist < blade_width)
    if close.any():
        a, b = np.unravel_index(int(np.argmax(np.where(close, -dist, -np.inf))), dist.shape)
        a, b = min(a, b), max(a, b)
        raise PathGeometryError(
            f"the path comes within {dist[a, b] * 1e3:.3g} mm of itself between s = "
            f"{s_sub[a] * 1e3:.2f} mm and s = {s_sub[b] * 1e3:.2f} mm (it crosses itself or "
            f"nearly); allowed: at least the blade's width, {blade_width * 1e3:g} mm, apart",
            float(s_sub[a]),
        )
    offsets = np.linspace(-band, band, 2 * round(band / 1e-3) + 1)
    near = (path.c[idx][:, None, :] + offsets[None, :, None] * path.l[idx][:, None, :]).reshape(
        -1, 3
    )
    near = near[surface.contains(near)]
    if len(near):
        heights = path.coordinates(surface.project(near))
        j = int(np.argmax(heights[:, 2]))
        if heights[j, 2] > MAX_BULGE:
            raise PathGeometryError(
                f"the surface rises {heights[j, 2] * 1e3:.3g} mm above the path's local tangent "
                f"plane at s = {heights[j, 0] * 1e3:.2f} mm, {abs(heights[j, 1]) * 1e3:.3g} mm "
                f"to its side; allowed: at most {MAX_BULGE * 1e3:g} mm within "
                f"{band * 1e3:g} mm of the path (a surface that is convex around the path: the "
                "bone keep-out measures heights from those planes)",
                float(heights[j, 0]),
            )


def polyline_length(points: np.ndarray | Sequence[Sequence[float]]) -> float:
    """Length of the polyline through ``points`` [same unit]."""
    p = np.asarray(points, dtype=float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def new_pose_key() -> np.ndarray:
    """A pose key for :meth:`SurfacePath.locate_buffered` that matches no pose (NaN)."""
    from ._locate import KEY_SIZE

    return np.full(KEY_SIZE, np.nan)


def pose_buffer_size(points: int, rows: int) -> int:
    """Length of a pose buffer of :meth:`SurfacePath.locate_buffered`."""
    from ._locate import pose_buffer_size as size

    return size(points, rows)


def pose_buffer_query(buf: np.ndarray, points: int, rows: int) -> tuple[PathQuery, np.ndarray]:
    """The query (``rows`` points) and the offsets (``points``, 3) in a pose buffer (views)."""
    from ._locate import QUERY_FLOATS

    views, o = [], 0
    for shape in ((rows, 3), (rows, 3, 3), *[(rows, 3)] * 5):
        size = int(np.prod(shape))
        views.append(buf[o : o + size].reshape(shape))
        o += size
    assert o == QUERY_FLOATS * rows
    return PathQuery(*views), buf[o : o + 3 * points].reshape((points, 3))
