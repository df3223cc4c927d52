r"""The compiled closest-point query of :class:`~.path.SurfacePath` (numba, no allocation).

The same math as :meth:`~.path.SurfacePath.locate_reference` (the numpy definition; the tests
hold the two to 1e-12), point by point: nearest coarse station, nearest station around it, the
foot in the segment ahead of it (two Newton steps on the quadratic), coordinates and gradients.

**Warm start of the coarse search** (the buffered queries of the tick, :func:`_nearest_coarse`):
a point that moved by :math:`\delta` since the last scan of all coarse stations is nearer to
every station by at most :math:`\delta`, so the nearest coarse station of that scan is still the
strictly nearest while its distance stays below the second nearest's of that scan less
:math:`\delta` (less a margin 1e8 times the rounding). Then the scan's answer is known without
it: the same station, the same squared distance, the same query bit for bit. A tick moves the
blade by micrometres, the coarse stations are 2 mm apart: the scan runs only where a point
crosses the middle between two of them.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.lib.stride_tricks import as_strided


@njit(cache=True, inline="always")
def _matrix(flat, rows, cols):  # pragma: no cover - compiled
    """``flat.reshape((rows, cols))`` of a contiguous slice, as a view that costs nothing
    (numba's ``reshape`` takes 25-40 ns a call, some 60 of them a curved tick). The same
    helper is in :mod:`usoctl.control.compiled.kernels`: numba's cache of a function follows its
    own file only, so the compiled modules do not share compiled helpers."""
    if flat.size != rows * cols:
        raise ValueError("a view of the wrong size")
    step = flat.itemsize
    return as_strided(flat, shape=(rows, cols), strides=(cols * step, step))


@njit(cache=True, inline="always")
def _blocks(flat, rows, a, b):  # pragma: no cover - compiled
    """``flat.reshape((rows, a, b))`` of a contiguous slice (as :func:`_matrix`)."""
    if flat.size != rows * a * b:
        raise ValueError("a view of the wrong size")
    step = flat.itemsize
    return as_strided(flat, shape=(rows, a, b), strides=(a * b * step, b * step, step))


@njit(cache=True, fastmath=False, inline="always")
def _nearest_coarse(px, py, pz, c, coarse, warm, k):  # pragma: no cover - compiled
    r"""The nearest coarse station (first of equals) and its squared distance, by the scan of
    them all, or, when ``warm`` (rows, :data:`WARM_FLOATS`) holds row ``k``, by the bound of the
    last scan (module docstring): the anchor point a of that scan, its nearest coarse station
    j* and the distance g of the second nearest. With :math:`\delta = |p - a|`, every other
    coarse station is at least :math:`g - \delta` from p (triangle inequality), so if
    :math:`|p - c_{j^*}| <` that less :data:`WARM_MARGIN`, j* is the scan's answer (strictly
    nearest, far beyond the rounding of the squared distances); else the scan runs and the row
    takes p as its anchor."""
    if k < warm.shape[0]:
        w = warm[k]
        ci = coarse[int(w[3])]
        dx, dy, dz = px - c[ci, 0], py - c[ci, 1], pz - c[ci, 2]
        d2 = dx * dx + dy * dy + dz * dz
        ax, ay, az = px - w[0], py - w[1], pz - w[2]
        delta = np.sqrt(ax * ax + ay * ay + az * az)
        if np.sqrt(d2) + WARM_MARGIN < w[4] - delta:
            return ci, d2
    best, second = np.inf, np.inf
    i0, j0 = 0, 0
    for j in range(coarse.shape[0]):
        ci = coarse[j]
        dx, dy, dz = px - c[ci, 0], py - c[ci, 1], pz - c[ci, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best:
            second = best
            best = d2
            i0, j0 = ci, j
        elif d2 < second:
            second = d2
    if k < warm.shape[0]:
        warm[k, 0], warm[k, 1], warm[k, 2] = px, py, pz
        warm[k, 3], warm[k, 4] = j0, np.sqrt(second)
    return i0, best


@njit(cache=True, fastmath=False, inline="always")
def _nearest_station(px, py, pz, c, coarse, coarse_step, warm, k):  # pragma: no cover - compiled
    """The station nearest the point: the nearest coarse station (:func:`_nearest_coarse`),
    then the nearest station within ``coarse_step`` of it."""
    last = c.shape[0] - 1
    i0, best = _nearest_coarse(px, py, pz, c, coarse, warm, k)
    lo = max(i0 - coarse_step, 0)
    hi = min(i0 + coarse_step, last)
    i = i0
    for j in range(lo, hi + 1):
        dx, dy, dz = px - c[j, 0], py - c[j, 1], pz - c[j, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best:
            best = d2
            i = j
    return i


@njit(cache=True, fastmath=False, inline="always")
def _segment_foot(f, d0, d1, d2_):  # pragma: no cover - compiled
    """The foot's parameter u in a segment (rows of ``f``: t, dt, dc, ...) of the point at
    ``(d0, d1, d2_)`` from the segment's start: the linear root of g(u) = 0, then two Newton
    steps on the quadratic; and g'(u) there."""
    a0 = f[0, 0] * d0 + f[0, 1] * d1 + f[0, 2] * d2_
    t_dc = f[0, 0] * f[2, 0] + f[0, 1] * f[2, 1] + f[0, 2] * f[2, 2]
    dt_dc = f[1, 0] * f[2, 0] + f[1, 1] * f[2, 1] + f[1, 2] * f[2, 2]
    a1 = f[1, 0] * d0 + f[1, 1] * d1 + f[1, 2] * d2_ - t_dc
    a2 = -dt_dc
    u = -a0 / a1
    for _ in range(2):
        u -= (a0 + u * (a1 + a2 * u)) / (a1 + 2.0 * a2 * u)
    return u, a1 + 2.0 * a2 * u


@njit(cache=True, fastmath=False, inline="always")
def _beyond_end(
    k, end, px, py, pz, c, s, frames, coords, grads, tangent, normal, d_tangent, d_normal, du_dp
):  # pragma: no cover - compiled
    """Point ``k`` before the first or after the last station ``end``: the end's frame, the
    path going on straight along its tangent."""
    r0, r1, r2 = px - c[end, 0], py - c[end, 1], pz - c[end, 2]
    for a in range(3):
        coords[k, a] = frames[end, a, 0] * r0 + frames[end, a, 1] * r1 + (frames[end, a, 2] * r2)
        for b in range(3):
            grads[k, a, b] = frames[end, a, b]
    coords[k, 0] += s[end]
    for b in range(3):
        tangent[k, b] = frames[end, 0, b]
        normal[k, b] = frames[end, 2, b]
        d_tangent[k, b] = 0.0
        d_normal[k, b] = 0.0
        du_dp[k, b] = 0.0


@njit(cache=True, fastmath=False)
def locate_kernel(
    p, c, s, seg_data, seg_len, frames, coarse, coarse_step, coords, grads, tangent, normal,
    d_tangent, d_normal, du_dp, warm,
):  # fmt: skip  # pragma: no cover - compiled
    """The query of the points ``p`` (K, 3) into the arrays of a :class:`~.path.PathQuery`,
    the coarse search of row k warm from ``warm[k]`` where ``warm`` has that row."""
    last = c.shape[0] - 1
    for k in range(p.shape[0]):
        px, py, pz = p[k, 0], p[k, 1], p[k, 2]
        i = _nearest_station(px, py, pz, c, coarse, coarse_step, warm, k)
        ahead = (
            frames[i, 0, 0] * (px - c[i, 0])
            + frames[i, 0, 1] * (py - c[i, 1])
            + frames[i, 0, 2] * (pz - c[i, 2])
        ) >= 0.0
        sg = i if ahead else i - 1
        end = -1
        if sg < 0:
            end = 0
        elif sg > last - 1:
            end = last
        u, dg, d0, d1, d2_ = 0.0, 1.0, 0.0, 0.0, 0.0
        if end < 0:
            d0, d1, d2_ = px - c[sg, 0], py - c[sg, 1], pz - c[sg, 2]
            u, dg = _segment_foot(seg_data[sg], d0, d1, d2_)
            if sg == 0 and u < 0.0:
                end = 0
            elif sg == last - 1 and u > 1.0:
                end = last
        if end >= 0:
            _beyond_end(
                k, end, px, py, pz, c, s, frames, coords, grads, tangent, normal, d_tangent,
                d_normal, du_dp,
            )  # fmt: skip
            continue
        f = seg_data[sg]
        clamped = u < 0.0 or u > 1.0
        if u < 0.0:
            u = 0.0
        elif u > 1.0:
            u = 1.0
        # rows of f: t, dt, dc, l, dl, n, dn (scalars: nothing allocated per point)
        r0 = d0 - u * f[2, 0]
        r1 = d1 - u * f[2, 1]
        r2 = d2_ - u * f[2, 2]
        tu0, tu1, tu2 = f[0, 0] + u * f[1, 0], f[0, 1] + u * f[1, 1], f[0, 2] + u * f[1, 2]
        lu0, lu1, lu2 = f[3, 0] + u * f[4, 0], f[3, 1] + u * f[4, 1], f[3, 2] + u * f[4, 2]
        nu0, nu1, nu2 = f[5, 0] + u * f[6, 0], f[5, 1] + u * f[6, 1], f[5, 2] + u * f[6, 2]
        coords[k, 0] = s[sg] + u * seg_len[sg]
        coords[k, 1] = lu0 * r0 + lu1 * r1 + lu2 * r2
        coords[k, 2] = nu0 * r0 + nu1 * r1 + nu2 * r2
        ly = f[4, 0] * r0 + f[4, 1] * r1 + f[4, 2] * r2
        ly -= lu0 * f[2, 0] + lu1 * f[2, 1] + lu2 * f[2, 2]
        nz = f[6, 0] * r0 + f[6, 1] * r1 + f[6, 2] * r2
        nz -= nu0 * f[2, 0] + nu1 * f[2, 1] + nu2 * f[2, 2]
        scale = 0.0 if clamped else -1.0 / dg
        for b in range(3):
            tb = tu0 if b == 0 else (tu1 if b == 1 else tu2)
            lb = lu0 if b == 0 else (lu1 if b == 1 else lu2)
            nb = nu0 if b == 0 else (nu1 if b == 1 else nu2)
            du = scale * tb
            du_dp[k, b] = du
            grads[k, 0, b] = seg_len[sg] * du
            grads[k, 1, b] = lb + ly * du
            grads[k, 2, b] = nb + nz * du
            tangent[k, b] = tb
            normal[k, b] = nb
            d_tangent[k, b] = f[1, b]
            d_normal[k, b] = f[6, b]


# -- one compiled call per query (the control tick) -------------------------------------------
#
# A call from Python into numba costs ~0.1-0.2 us per array argument (their unboxing): the
# query above takes 15. The entries below take the path as
# one packed table (:func:`pack_table`) and the query, the body's offsets and its points in the
# world as views of one buffer (:func:`pose_buffer_size`), and remember the pose they located
# at (a ``key``), so that a tick locates with one call of 7-9 arguments, and not at all for the
# pose it located last.

#: Floats per point of a query in a buffer: coordinates 3, gradients 9, tangent, normal, their
#: changes and the foot's gradient 3 each.
QUERY_FLOATS = 27
#: Length of a pose key: the located position (3), the rotation row by row (9), the lowest
#: height of the body's points at that pose (1).
KEY_SIZE = 13
#: Floats per located point of a pose buffer's warm start of the coarse search
#: (:func:`_nearest_coarse`): the anchor point (3), its nearest coarse station, the distance of
#: the second nearest [m]. Zeros (a new buffer) start no search warm.
WARM_FLOATS = 5
#: [m] How much nearer than every other the anchor's nearest coarse station must be for the
#: search to skip its scan: 1 nm, some 1e8 times the rounding of the distances.
WARM_MARGIN = 1e-9


def pack_table(c, s, seg_data, seg_len, frames, coarse_step: int) -> np.ndarray:
    """The path's arrays in one float table: ``[N, coarse step, c, s, seg_data, seg_len,
    frames]`` (:func:`table_views`)."""
    n = len(c)
    parts = [np.array([n, coarse_step], dtype=float), c, s, seg_data, seg_len, frames]
    return np.ascontiguousarray(np.concatenate([np.ravel(p) for p in parts]))


def pose_buffer_size(points: int, rows: int) -> int:
    """Length of a pose buffer: the query of ``rows`` points, the offsets of the body's
    ``points``, the ``rows`` located points in the world and their warm starts of the coarse
    search (:data:`WARM_FLOATS` each)."""
    return QUERY_FLOATS * rows + 3 * points + 3 * rows + WARM_FLOATS * rows


@njit(cache=True)
def table_views(table):  # pragma: no cover - compiled
    """Views of a packed table: c, s, seg_data, seg_len, frames, coarse step."""
    n, step = int(table[0]), int(table[1])
    o = 2
    c = _matrix(table[o : o + 3 * n], n, 3)
    o += 3 * n
    s = table[o : o + n]
    o += n
    seg_data = _blocks(table[o : o + 21 * (n - 1)], n - 1, 7, 3)
    o += 21 * (n - 1)
    seg_len = table[o : o + n - 1]
    o += n - 1
    frames = _blocks(table[o : o + 9 * n], n, 3, 3)
    return c, s, seg_data, seg_len, frames, step


@njit(cache=True)
def query_views(buf, rows):  # pragma: no cover - compiled
    """The query of ``rows`` points at the start of a pose buffer: coords, grads, tangent,
    normal, d_tangent, d_normal, du_dp (:class:`~.path.PathQuery`'s fields)."""
    coords = _matrix(buf[0 : 3 * rows], rows, 3)
    grads = _blocks(buf[3 * rows : 12 * rows], rows, 3, 3)
    o = 12 * rows
    tangent = _matrix(buf[o : o + 3 * rows], rows, 3)
    normal = _matrix(buf[o + 3 * rows : o + 6 * rows], rows, 3)
    d_tangent = _matrix(buf[o + 6 * rows : o + 9 * rows], rows, 3)
    d_normal = _matrix(buf[o + 9 * rows : o + 12 * rows], rows, 3)
    du_dp = _matrix(buf[o + 12 * rows : o + 15 * rows], rows, 3)
    return coords, grads, tangent, normal, d_tangent, d_normal, du_dp


@njit(cache=True)
def _locate_at_key(points, key, table, coarse, buf, rows):  # pragma: no cover - compiled
    """The query of the body's points (and, past them, the pose's position) at the pose in
    ``key``; the lowest height of the body's points into ``key[12]``."""
    k = points.shape[0]
    o = QUERY_FLOATS * rows
    offsets = _matrix(buf[o : o + 3 * k], k, 3)
    world = _matrix(buf[o + 3 * k : o + 3 * k + 3 * rows], rows, 3)
    o += 3 * k + 3 * rows
    warm = _matrix(buf[o : o + WARM_FLOATS * rows], rows, WARM_FLOATS)
    for j in range(k):
        for i in range(3):
            r0, r1, r2 = key[3 + 3 * i], key[4 + 3 * i], key[5 + 3 * i]
            v = r0 * points[j, 0] + r1 * points[j, 1]
            v += r2 * points[j, 2]
            offsets[j, i] = v
            world[j, i] = v + key[i]
    for j in range(k, rows):
        for i in range(3):
            world[j, i] = key[i]
    c, s, seg_data, seg_len, frames, step = table_views(table)
    coords, grads, tangent, normal, d_tangent, d_normal, du_dp = query_views(buf, rows)
    locate_kernel(
        world, c, s, seg_data, seg_len, frames, coarse, step, coords, grads, tangent, normal,
        d_tangent, d_normal, du_dp, warm,
    )  # fmt: skip
    lowest = np.inf
    for j in range(k):
        lowest = min(lowest, coords[j, 2])
    key[12] = lowest


@njit(cache=True, inline="always")
def _kept(key, index, value):  # pragma: no cover - compiled
    """Whether ``key[index]`` holds ``value`` already (bit for bit); if not it takes it."""
    if key[index] == value:
        return True
    key[index] = value
    return False


@njit(cache=True, inline="always")
def _pose_kept(key, x, y, z, rotation):  # pragma: no cover - compiled
    """Whether ``key`` holds the pose (position ``x, y, z``, the rotation's upper-left 3x3)
    already, bit for bit; every entry of ``key`` takes the pose's either way."""
    same = _kept(key, 0, x) & _kept(key, 1, y) & _kept(key, 2, z)
    for i in range(3):
        for j in range(3):
            same &= _kept(key, 3 + 3 * i + j, rotation[i, j])
    return same


@njit(cache=True)
def locate_pose_buffered(
    points, position, rotation, deflection, key, table, coarse, buf, rows
):  # pragma: no cover - compiled
    """The query of a body's points (K, 3) at the pose ``position + deflection``,
    ``rotation`` into the pose buffer ``buf`` (``rows`` >= K located points: past K the
    position itself, e.g. the tip), unless ``key`` holds that pose bit for bit already (the
    sum as ``np.add`` computes it). Returns whether it located (``key`` then holds the new
    pose and the lowest height); a NaN key never matches."""
    x, y, z = position[0] + deflection[0], position[1] + deflection[1], position[2] + deflection[2]
    if _pose_kept(key, x, y, z, rotation):
        return False
    _locate_at_key(points, key, table, coarse, buf, rows)
    return True


@njit(cache=True)
def locate_transform_buffered(
    points, transform, key, table, coarse, buf, rows
):  # pragma: no cover - compiled
    """:func:`locate_pose_buffered` at the pose of a (4, 4) transform, no deflection."""
    if _pose_kept(key, transform[0, 3], transform[1, 3], transform[2, 3], transform):
        return False
    _locate_at_key(points, key, table, coarse, buf, rows)
    return True
