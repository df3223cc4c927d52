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
        # rows of f: t, dt, dc, l, dl, n, dn
        r = np.empty(3)
        tu = np.empty(3)
        lu = np.empty(3)
        nu = np.empty(3)
        r[0] = d0 - u * f[2, 0]
        r[1] = d1 - u * f[2, 1]
        r[2] = d2_ - u * f[2, 2]
        for b in range(3):
            tu[b] = f[0, b] + u * f[1, b]
            lu[b] = f[3, b] + u * f[4, b]
            nu[b] = f[5, b] + u * f[6, b]
        y = lu[0] * r[0] + lu[1] * r[1] + lu[2] * r[2]
        z = nu[0] * r[0] + nu[1] * r[1] + nu[2] * r[2]
        coords[k, 0] = s[sg] + u * seg_len[sg]
        coords[k, 1] = y
        coords[k, 2] = z
        ly = f[4, 0] * r[0] + f[4, 1] * r[1] + f[4, 2] * r[2]
        ly -= lu[0] * f[2, 0] + lu[1] * f[2, 1] + lu[2] * f[2, 2]
        nz = f[6, 0] * r[0] + f[6, 1] * r[1] + f[6, 2] * r[2]
        nz -= nu[0] * f[2, 0] + nu[1] * f[2, 1] + nu[2] * f[2, 2]
        for b in range(3):
            du = 0.0 if clamped else -tu[b] / dg
            du_dp[k, b] = du
            grads[k, 0, b] = seg_len[sg] * du
            grads[k, 1, b] = lu[b] + ly * du
            grads[k, 2, b] = nu[b] + nz * du
            tangent[k, b] = tu[b]
            normal[k, b] = nu[b]
            d_tangent[k, b] = f[1, b]
            d_normal[k, b] = f[6, b]
