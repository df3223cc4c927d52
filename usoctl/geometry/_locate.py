"""The compiled closest-point query of :class:`~.path.SurfacePath` (numba, no allocation).

The same math as :meth:`~.path.SurfacePath.locate_reference` (the numpy definition; the tests
hold the two to 1e-12), point by point: nearest coarse station, nearest station around it, the
foot in the segment ahead of it (two Newton steps on the quadratic), coordinates and gradients.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=False)
def locate_kernel(
    p: np.ndarray,
    c: np.ndarray,
    s: np.ndarray,
    seg_data: np.ndarray,
    seg_len: np.ndarray,
    frames: np.ndarray,
    coarse: np.ndarray,
    coarse_step: int,
    coords: np.ndarray,
    grads: np.ndarray,
    tangent: np.ndarray,
    normal: np.ndarray,
    d_tangent: np.ndarray,
    d_normal: np.ndarray,
    du_dp: np.ndarray,
) -> None:  # pragma: no cover - compiled
    n_st = c.shape[0]
    last = n_st - 1
    for k in range(p.shape[0]):
        px, py, pz = p[k, 0], p[k, 1], p[k, 2]
        best = np.inf
        i0 = 0
        for j in range(coarse.shape[0]):
            ci = coarse[j]
            dx, dy, dz = px - c[ci, 0], py - c[ci, 1], pz - c[ci, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best:
                best = d2
                i0 = ci
        lo = max(i0 - coarse_step, 0)
        hi = min(i0 + coarse_step, last)
        i = i0
        for j in range(lo, hi + 1):
            dx, dy, dz = px - c[j, 0], py - c[j, 1], pz - c[j, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best:
                best = d2
                i = j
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
        if end < 0:
            f = seg_data[sg]
            d0, d1, d2_ = px - c[sg, 0], py - c[sg, 1], pz - c[sg, 2]
            a0 = f[0, 0] * d0 + f[0, 1] * d1 + f[0, 2] * d2_
            t_dc = f[0, 0] * f[2, 0] + f[0, 1] * f[2, 1] + f[0, 2] * f[2, 2]
            dt_dc = f[1, 0] * f[2, 0] + f[1, 1] * f[2, 1] + f[1, 2] * f[2, 2]
            a1 = f[1, 0] * d0 + f[1, 1] * d1 + f[1, 2] * d2_ - t_dc
            a2 = -dt_dc
            u = -a0 / a1
            for _ in range(2):
                u -= (a0 + u * (a1 + a2 * u)) / (a1 + 2.0 * a2 * u)
            dg = a1 + 2.0 * a2 * u
            if sg == 0 and u < 0.0:
                end = 0
            elif sg == last - 1 and u > 1.0:
                end = last
        if end >= 0:
            r0, r1, r2 = px - c[end, 0], py - c[end, 1], pz - c[end, 2]
            for a in range(3):
                coords[k, a] = (
                    frames[end, a, 0] * r0 + frames[end, a, 1] * r1 + (frames[end, a, 2] * r2)
                )
                for b in range(3):
                    grads[k, a, b] = frames[end, a, b]
            coords[k, 0] += s[end]
            for b in range(3):
                tangent[k, b] = frames[end, 0, b]
                normal[k, b] = frames[end, 2, b]
                d_tangent[k, b] = 0.0
                d_normal[k, b] = 0.0
                du_dp[k, b] = 0.0
            continue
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


@njit(cache=True, fastmath=False)
def locate_pose_kernel(
    points: np.ndarray,
    position: np.ndarray,
    rotation: np.ndarray,
    offsets: np.ndarray,
    world: np.ndarray,
    c: np.ndarray,
    s: np.ndarray,
    seg_data: np.ndarray,
    seg_len: np.ndarray,
    frames: np.ndarray,
    coarse: np.ndarray,
    coarse_step: int,
    coords: np.ndarray,
    grads: np.ndarray,
    tangent: np.ndarray,
    normal: np.ndarray,
    d_tangent: np.ndarray,
    d_normal: np.ndarray,
    du_dp: np.ndarray,
) -> float:  # pragma: no cover - compiled
    """:func:`locate_kernel` of the points (K, 3) of a body at the pose ``position``,
    ``rotation``: ``offsets`` = R p_k, ``world`` = position + offsets (its rows past K: the
    position itself, e.g. the tip); returns the lowest height (coordinate z) of the K points."""
    k = points.shape[0]
    for j in range(k):
        for i in range(3):
            o = rotation[i, 0] * points[j, 0] + rotation[i, 1] * points[j, 1]
            o += rotation[i, 2] * points[j, 2]
            offsets[j, i] = o
            world[j, i] = o + position[i]
    for j in range(k, world.shape[0]):
        for i in range(3):
            world[j, i] = position[i]
    locate_kernel(
        world, c, s, seg_data, seg_len, frames, coarse, coarse_step, coords, grads, tangent,
        normal, d_tangent, d_normal, du_dp,
    )  # fmt: skip
    lowest = np.inf
    for j in range(k):
        lowest = min(lowest, coords[j, 2])
    return lowest
