r"""The compiled control step (numba): the reference tick's maths in one call.

:func:`step` builds, solves (DAQP's C functions, :mod:`.daqp_workspace`) and finishes a step;
its parts: :func:`build` fills the whole QP of
:class:`~usoctl.control.controller.DiffIKController` for one tick (the keep-out's mode choice,
the fixture margins and rows, the task error and Jacobian, :math:`H`, :math:`c`, the step bounds
with the trust region, DAQP's stacked bounds);
:func:`finish` clips the solver's step to the bounds and proves it by Taylor's bound, or asks for
the nonlinear check; :func:`check_trial` is that check at one shortened step. The maths is the
reference path's, line by line (the docstrings of :mod:`usoctl.control.controller`,
:mod:`usoctl.control.virtual_fixtures.points`, ``orientation`` and ``keep_out`` give it):

- point row: :math:`m = s\,a^T(p_k - o) + c`, :math:`\nabla m = s\,(a^T J_v + (r_k \times a)^T
  J_\omega)` with :math:`r_k = R \ell_k` (since :math:`r^T [a]_\times \omega = (r \times a)^T
  \omega`);
- orientation row: :math:`m = s\,u^T b + c`, :math:`\nabla m = s\,(b \times u)^T J_\omega`;
- rows past the active count (fixtures not armed) get :math:`G = 0` and an infinite upper bound,
  so that the QP's size never changes and DAQP's workspace is set up once.

Nothing here allocates: every array is a view of the buffers made by
:class:`~.tick.CompiledTick`.

**The SE(3) logarithm and its Jacobian** (:func:`log6`, :func:`jlog6`), as Pinocchio defines
them (the reference path calls ``pinocchio.log6`` and ``Jlog6``): the task error is
:math:`e = \log_6(T_b^{-1} T^*)` and its Jacobian uses :math:`J_{\log_6}` of the inverse
(mink's ``FrameTask``). With :math:`\theta` the rotation angle and :math:`\omega` the
rotation vector (:func:`log3`):

.. math::

    J_{\log_3} = \alpha\, \omega\omega^T + d\, I + \tfrac12 [\omega]_\times,\quad
    \alpha = \frac{1}{\theta^2} - \frac{\sin\theta}{2\theta(1-\cos\theta)},\quad
    d = \frac{\theta \sin\theta}{2(1-\cos\theta)},

    \log_6(R, p) = \big(a\, p - \tfrac12\, \omega \times p + b\,(\omega^T p)\,\omega,\ \omega\big),
    \quad a = \frac{\theta\sin\theta}{2(1-\cos\theta)},\quad b = \alpha,

and :math:`J_{\log_6} = \begin{bmatrix} J_{\log_3} & C J_{\log_3} \\ 0 & J_{\log_3}
\end{bmatrix}` with :math:`C = v\,\omega^T + \beta\,\omega p^T + \beta(\omega^T p) I +
\tfrac12 [p]_\times`, :math:`v = \dot\beta_\theta (\omega^T p)\,\omega - (\theta^2
\dot\beta_\theta + 2\beta)\, p`, :math:`\beta = \alpha`, :math:`\dot\beta_\theta =
-2/\theta^4 + (1 + \sin\theta/\theta)/(2\theta^2(1-\cos\theta))`. Below the Taylor thresholds
(:data:`PREC2`, :data:`PREC3`: :math:`\epsilon^{1/3}`, :math:`\epsilon^{1/4}`) the series of
Pinocchio are used, and near :math:`\theta = \pi` its axis extraction from the symmetric part.
``tests/test_compiled.py`` holds both against ``pinocchio.log6`` / ``Jlog6`` on random poses.

All the compiled functions live in this one module on purpose: numba's on-disk cache of a
function is invalidated by a change of its own source file only, not of the files of the
functions it calls (and inlines), so a kernel split across modules could run stale code.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit, types
from numpy.lib.stride_tricks import as_strided

EPS = float(np.finfo(float).eps)
#: Taylor thresholds of degree 2 and 3 (Pinocchio's ``TaylorSeriesExpansion::precision``).
PREC2 = EPS ** (1.0 / 3.0)
PREC3 = EPS ** (1.0 / 4.0)


@njit(cache=True)
def _axis_near_pi(R: np.ndarray, tr: float, out: np.ndarray) -> float:
    """Rotation vector into ``out`` (3,) of a rotation near pi; returns the angle [rad]."""
    best, i0 = -1e300, 0
    for i in range(3):
        val = 2.0 * R[i, i] - tr + 1.0
        if val > best:
            best, i0 = val, i
    i1, i2 = (i0 + 1) % 3, (i0 + 2) % 3
    sign = 1.0 if R[i2, i1] >= R[i1, i2] else -1.0
    s = math.sqrt(best + EPS + EPS * EPS) * sign
    out[i0] = s / 2.0
    out[i1] = (R[i1, i0] + R[i0, i1]) / (2.0 * s)
    out[i2] = (R[i2, i0] + R[i0, i2]) / (2.0 * s)
    w = (R[i2, i1] - R[i1, i2]) / (2.0 * s)
    norm = math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2)
    angle = 2.0 * math.atan2(norm, w)
    for k in range(3):
        out[k] = angle * out[k] / norm
    return angle


@njit(cache=True)
def log3(R: np.ndarray, out: np.ndarray) -> float:
    """Rotation vector :math:`\\omega` (3,) of ``R`` into ``out``; returns :math:`\\theta` [rad].

    ``R`` is assumed orthonormal (products of rotations are, to round-off); Pinocchio also
    re-orthonormalises, which changes the result by round-off only.
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cos_value = (tr - 1.0) / 2.0
    a0 = 0.5 * (R[2, 1] - R[1, 2])
    a1 = 0.5 * (R[0, 2] - R[2, 0])
    a2 = 0.5 * (R[1, 0] - R[0, 1])
    if cos_value < -1.0 + PREC2:
        return _axis_near_pi(R, tr, out)
    # Round-off can put the trace of a rotation a few ulp above 3 (Pinocchio renormalises R
    # first): clamp, so that the expansion stays real.
    acos_expansion = math.sqrt(max(2.0 * (1.0 - cos_value), 0.0) + EPS * EPS)
    if tr <= 3.0 - PREC2:
        theta = math.acos(cos_value)
    else:
        theta = acos_expansion
    if theta >= PREC2:
        t = theta / math.sin(theta)
    else:
        n2 = a0 * a0 + a1 * a1 + a2 * a2
        t = 1.0 + n2 / 6.0 + n2 * n2 * 3.0 / 40.0
    out[0], out[1], out[2] = t * a0, t * a1, t * a2
    return theta


@njit(cache=True)
def jlog3(theta: float, w: np.ndarray, out: np.ndarray) -> None:
    """:math:`J_{\\log_3}` (3, 3) at rotation vector ``w`` of angle ``theta`` into ``out``."""
    st, ct = math.sin(theta), math.cos(theta)
    if theta < PREC3:
        alpha = 1.0 / 12.0 + theta * theta / 720.0
        diag = 0.5 * (2.0 - theta * theta / 6.0)
    else:
        st_1mct = st / (1.0 - ct)
        alpha = 1.0 / (theta * theta) - st_1mct / (2.0 * theta)
        diag = 0.5 * (theta * st_1mct)
    for i in range(3):
        for j in range(3):
            out[i, j] = alpha * w[i] * w[j]
        out[i, i] += diag
    out[0, 1] -= 0.5 * w[2]
    out[0, 2] += 0.5 * w[1]
    out[1, 0] += 0.5 * w[2]
    out[1, 2] -= 0.5 * w[0]
    out[2, 0] -= 0.5 * w[1]
    out[2, 1] += 0.5 * w[0]


@njit(cache=True)
def log6(R: np.ndarray, p: np.ndarray, out: np.ndarray, w: np.ndarray) -> None:
    """Twist ``(v, omega)`` (6,) of the pose ``(R, p)`` into ``out``; ``w`` (3,) scratch."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    a0 = 0.5 * (R[2, 1] - R[1, 2])
    a1 = 0.5 * (R[0, 2] - R[2, 0])
    a2 = 0.5 * (R[1, 0] - R[0, 1])
    t2 = a0 * a0 + a1 * a1 + a2 * a2
    theta = log3(R, w)
    if tr >= 3.0 - PREC2:
        alpha = 1.0 - t2 / 12.0 - t2 * t2 / 720.0
        beta = 1.0 / 12.0 + t2 / 720.0
    else:
        st, ct = math.sin(theta), math.cos(theta)
        alpha = theta * st / (2.0 * (1.0 - ct))
        beta = 1.0 / (theta * theta) - st / (2.0 * theta * (1.0 - ct))
    wp = w[0] * p[0] + w[1] * p[1] + w[2] * p[2]
    cx = w[1] * p[2] - w[2] * p[1]
    cy = w[2] * p[0] - w[0] * p[2]
    cz = w[0] * p[1] - w[1] * p[0]
    out[0] = alpha * p[0] - 0.5 * cx + beta * wp * w[0]
    out[1] = alpha * p[1] - 0.5 * cy + beta * wp * w[1]
    out[2] = alpha * p[2] - 0.5 * cz + beta * wp * w[2]
    out[3], out[4], out[5] = w[0], w[1], w[2]


@njit(cache=True)
def jlog6(R: np.ndarray, p: np.ndarray, out: np.ndarray, w: np.ndarray, C: np.ndarray) -> None:
    """:math:`J_{\\log_6}` (6, 6) of the pose ``(R, p)`` into ``out``; ``w`` (3,), ``C`` (3, 3)
    scratch."""
    t = log3(R, w)
    A = out[:3, :3]
    jlog3(t, w, A)
    out[3:, 3:] = A
    out[3:, :3] = 0.0
    t2 = t * t
    if t < PREC3:
        beta = 1.0 / 12.0 + t2 / 720.0
        beta_dot_over_theta = 1.0 / 360.0
    else:
        tinv = 1.0 / t
        t2inv = tinv * tinv
        st, ct = math.sin(t), math.cos(t)
        inv_2_2ct = 1.0 / (2.0 * (1.0 - ct))
        beta = t2inv - st * tinv * inv_2_2ct
        beta_dot_over_theta = -2.0 * t2inv * t2inv + (1.0 + st * tinv) * t2inv * inv_2_2ct
    wp = w[0] * p[0] + w[1] * p[1] + w[2] * p[2]
    k = t2 * beta_dot_over_theta + 2.0 * beta
    for i in range(3):
        v = beta_dot_over_theta * wp * w[i] - k * p[i]
        for j in range(3):
            C[i, j] = v * w[j] + beta * w[i] * p[j]
        C[i, i] += wp * beta
    C[0, 1] -= 0.5 * p[2]
    C[0, 2] += 0.5 * p[1]
    C[1, 0] += 0.5 * p[2]
    C[1, 2] -= 0.5 * p[0]
    C[2, 0] -= 0.5 * p[1]
    C[2, 1] += 0.5 * p[0]
    for i in range(3):
        for j in range(3):
            s = 0.0
            for k2 in range(3):
                s += C[i, k2] * A[k2, j]
            out[i, 3 + j] = s


@njit(cache=True, inline="always")
def _matrix(flat, rows, cols):  # pragma: no cover - compiled
    """``flat.reshape((rows, cols))`` of a contiguous slice, as a view that costs nothing
    (numba's ``reshape`` takes 25-40 ns a call, some 60 of them a curved tick). The same
    helper is in :mod:`usoctl.geometry._locate`: numba's cache of a function follows its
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


#: Row kinds. An *external* row is filled by the caller, not here: its margin, G row and h
#: before :func:`build`, its trial margin (in the scratch's trial margins,
#: :func:`trial_offset`) before :func:`check_trial` and :func:`fixture_minima` (the obstacle
#: clearance: coal distances, :class:`~usoctl.control.virtual_fixtures.ObstacleClearance`).
POINT, ORIENTATION, EXTERNAL = 0, 1, 2
#: Mode tag of a row that belongs to no keep-out mode.
NO_MODE = -1
#: Columns of :attr:`KernelLayout.rows`.
KIND, POINT_INDEX, AXIS, MODE, DOT = range(5)
#: Indices of the scalar settings in :attr:`KernelLayout.scalars`.
# The tables' layout (written by :class:`~.layout.KernelLayout`); here, not there, so that a
# change of them invalidates the compiled cache (module docstring).
(
    S_POSTURE_COST2,
    S_DAMPING,
    S_POSTURE_GAIN,
    S_DT,
    S_CURVATURE,
    S_ROW_TOLERANCE,
    S_VERIFY_TOLERANCE,
    S_INERT,
    S_ALLOWANCE,
    S_FEASIBLE,
    S_CLEARANCE,
    S_MAX_STEP,
    S_MIN_TRUST,
    S_TRUST,
    S_PATH,
    S_TARGET_ABOVE,
    S_BOTH_HELD,
) = range(17)
N_SCALARS = 17

#: "No bound" of DAQP.
INF = 1e30
#: :func:`finish` results.
PROVEN, NEEDS_CHECK = 0, 1
#: :func:`build` result when the joint step bounds cross (the limits demand a return faster
#: than the velocity allows): the QP is infeasible. Checked here because DAQP's persistent
#: workspace checks the bounds at setup only (``daqp.Model.update`` then ``solve`` reports a
#: crossed bound as optimal, with a step outside it).
BOUNDS_CROSSED = -2
#: :func:`build` result on a path when both keep-out modes hold at the current state and the
#: target's height is not given yet (``s[S_TARGET_ABOVE]`` NaN): only then does the target's
#: lowest vertex decide the mode, so only then is the target located (and build called again).
#: Whether both modes held is left in ``s[S_BOTH_HELD]`` (1 or 0) for the next tick: where they
#: held, the tick locates the target before calling build (they still hold, mostly).
NEEDS_TARGET = -3
ABOVE, SLOT = 0, 1


#: Entries of the ``dims`` array every kernel takes.
D_N, D_ACTIVE, D_ROWS, D_POINTS, D_TARGET_POINTS = range(5)


@njit(cache=True)
def tables(dims, tf, ti):
    """Views of the packed tables (:class:`~.layout.KernelLayout`): posture, weights, joint
    lower/upper limits, velocity limits, plan frame (4, 4), row signs, row constants, blade
    points (K, 3), rows (R, 5), target points (V,)."""
    n, R, K, V = dims[D_N], dims[D_ROWS], dims[D_POINTS], dims[D_TARGET_POINTS]
    posture = tf[0:n]
    weights = tf[n : n + 6]
    o = n + 6
    lim_lower = tf[o : o + n]
    lim_upper = tf[o + n : o + 2 * n]
    v_max = tf[o + 2 * n : o + 3 * n]
    o += 3 * n
    frame = _matrix(tf[o : o + 16], 4, 4)
    o += 16
    sign = tf[o : o + R]
    const = tf[o + R : o + 2 * R]
    o += 2 * R
    points = _matrix(tf[o : o + 3 * K], K, 3)
    rows = _matrix(ti[0 : 5 * R], R, 5)
    target_points = ti[5 * R : 5 * R + V]
    return (
        posture,
        weights,
        lim_lower,
        lim_upper,
        v_max,
        frame,
        sign,
        const,
        points,
        rows,
        (target_points),
    )


@njit(cache=True)
def qp_views(dims, qpbuf):
    """Views of :attr:`~usoctl.control.qp.QPProblem.buffer` (in the order of
    :func:`~usoctl.control.qp.buffer_layout`): H, c, lb, ub, G, h, margins, upper, lower."""
    n, m = dims[D_N], dims[D_ROWS]
    o = 0
    H = _matrix(qpbuf[o : o + n * n], n, n)
    o += n * n
    c = qpbuf[o : o + n]
    lb = qpbuf[o + n : o + 2 * n]
    ub = qpbuf[o + 2 * n : o + 3 * n]
    o += 3 * n
    G = _matrix(qpbuf[o : o + m * n], m, n)
    o += m * n
    h = qpbuf[o : o + m]
    margins = qpbuf[o + m : o + 2 * m]
    o += 2 * m
    upper = qpbuf[o : o + n + m]
    lower = qpbuf[o + n + m : o + 2 * (n + m)]
    return H, c, lb, ub, G, h, margins, upper, lower


def scratch_size(n: int, rows: int, points: int) -> int:
    """Length of the kernels' scratch buffer."""
    return trial_offset(n, points) + rows


def trial_offset(n: int, points: int) -> int:
    """Index of the trial margins (R,) in the scratch buffer (:func:`scratch_views`)."""
    return 36 + 6 * points + 6 + 36 + 6 * n + n


@njit(cache=True)
def scratch_views(dims, scratch):
    """Views of the scratch buffer: (12, 3) small matrices, offsets and coordinates (K, 3),
    task error (6,), Jlog6 (6, 6), task Jacobian (6, n), step (n,), trial margins (R,)."""
    n, R, K = dims[D_N], dims[D_ROWS], dims[D_POINTS]
    small = _matrix(scratch[0:36], 12, 3)
    o = 36
    offsets = _matrix(scratch[o : o + 3 * K], K, 3)
    coords = _matrix(scratch[o + 3 * K : o + 6 * K], K, 3)
    o += 6 * K
    task6 = scratch[o : o + 6]
    jl6 = _matrix(scratch[o + 6 : o + 42], 6, 6)
    o += 42
    je = _matrix(scratch[o : o + 6 * n], 6, n)
    o += 6 * n
    dq = scratch[o : o + n]
    trial = scratch[o + n : o + n + R]
    return small, offsets, coords, task6, jl6, je, dq, trial


#: Floats per located point of the pose buffer's warm start of the path query (the layout of
#: :func:`usoctl.geometry._locate.pose_buffer_size`, here for the compiled cache's sake;
#: :class:`~.path_buffer.PathBuffer` checks the two agree).
WARM_FLOATS = 5


def path_buffer_size(points: int) -> int:
    """Length of the path buffer of ``points`` blade points (and the tip): the pose buffer of
    :meth:`~usoctl.geometry.path.SurfacePath.locate_buffered` (query, offsets, world points,
    warm starts), then the orientation frame."""
    kp = points + 1
    return 27 * kp + 3 * points + 3 * kp + WARM_FLOATS * kp + 16


@njit(cache=True)
def path_views(dims, pbuf):
    r"""Views of the path buffer (:class:`~.tick.CompiledTick` fills it with the path query of
    the blade points, the tip last): coordinates (K+1, 3), their gradients (K+1, 3, 3),
    tangent, normal, their changes over the foot's segment and the foot's gradient (K+1, 3)
    each, the points' offsets :math:`R \ell_k` (K, 3) and, past the located points in the
    world (K+1, 3), the orientation frame (4, 4) (its columns 0 and 2: the tip's tangent and
    normal, filled by :func:`_path_frame` from the query where a kernel reads it). The layout
    of the pose buffer is :func:`usoctl.geometry._locate.query_views`'s (a test holds the two
    together)."""
    kp = dims[D_POINTS] + 1
    o = 0
    coords = _matrix(pbuf[o : o + 3 * kp], kp, 3)
    o += 3 * kp
    grads = _blocks(pbuf[o : o + 9 * kp], kp, 3, 3)
    o += 9 * kp
    tangent = _matrix(pbuf[o : o + 3 * kp], kp, 3)
    normal = _matrix(pbuf[o + 3 * kp : o + 6 * kp], kp, 3)
    d_tangent = _matrix(pbuf[o + 6 * kp : o + 9 * kp], kp, 3)
    d_normal = _matrix(pbuf[o + 9 * kp : o + 12 * kp], kp, 3)
    du_dp = _matrix(pbuf[o + 12 * kp : o + 15 * kp], kp, 3)
    o += 15 * kp
    offsets = _matrix(pbuf[o : o + 3 * (kp - 1)], kp - 1, 3)
    o = _frame_offset(kp)
    oframe = _matrix(pbuf[o : o + 16], 4, 4)
    return coords, grads, tangent, normal, d_tangent, d_normal, du_dp, offsets, oframe


@njit(cache=True, inline="always")
def _frame_offset(kp):
    """Where the orientation frame starts in the path buffer of ``kp`` located points: past
    the query (27 floats a point), the offsets, the points in the world and the warm starts."""
    return 27 * kp + 3 * (kp - 1) + 3 * kp + WARM_FLOATS * kp


@njit(cache=True, inline="always")
def _path_frame(dims, pbuf):
    """The path query's coordinates and its orientation frame, filled from the tip's row
    (columns 0 and 2: its tangent and normal; the rest stays zero): the two views of
    :func:`path_views` a check reads, and no other."""
    kp = dims[D_POINTS] + 1
    coords = _matrix(pbuf[0 : 3 * kp], kp, 3)
    tangent, normal = 12 * kp + 3 * (kp - 1), 15 * kp + 3 * (kp - 1)  # the tip's rows
    o = _frame_offset(kp)
    oframe = _matrix(pbuf[o : o + 16], 4, 4)
    for i in range(3):
        oframe[i, 0] = pbuf[tangent + i]
        oframe[i, 2] = pbuf[normal + i]
    return coords, oframe


@njit(cache=True, inline="always")
def _coordinates(pos, rot, deflection, points, frame, offsets, coords):
    """Offsets :math:`r_k = R\\ell_k` and plan coordinates of every blade point (K, 3)."""
    for k in range(points.shape[0]):
        for i in range(3):
            offsets[k, i] = (
                rot[i, 0] * points[k, 0] + rot[i, 1] * points[k, 1] + (rot[i, 2] * points[k, 2])
            )
        for a in range(3):
            s = 0.0
            for i in range(3):
                s += frame[i, a] * (offsets[k, i] + (pos[i] + deflection[i] - frame[i, 3]))
            coords[k, a] = s


@njit(cache=True, inline="always")
def _raw_margins(m, rows, sign, const, coords, rot, frame, out):
    """Margins of the first ``m`` rows into ``out``, every keep-out mode's rows included.

    The row's formula is written out here, not in a helper called per row: a compiled call
    per row cost ~0.1 us each (its array arguments), 60 times a tick.
    """
    for r in range(m):
        kind = rows[r, KIND]
        if kind == EXTERNAL:  # filled by the caller
            continue
        if kind == ORIENTATION:
            d = rows[r, DOT]
            u = 0 if d < 2 else 2  # plan x or z
            b = 1 if d % 2 == 0 else 2  # blade y or z
            dot = frame[0, u] * rot[0, b] + frame[1, u] * rot[1, b] + frame[2, u] * rot[2, b]
            out[r] = sign[r] * dot + const[r]
        else:
            out[r] = sign[r] * coords[rows[r, POINT_INDEX], rows[r, AXIS]] + const[r]


@njit(cache=True, inline="always")
def _apply_inert(m, mode, rows, inert, out):
    """The rows of the keep-out mode not chosen get the inert margin."""
    for r in range(m):
        tag = rows[r, MODE]
        if tag != NO_MODE and tag != mode:
            out[r] = inert


@njit(cache=True, inline="always")
def _margins(m, mode, rows, sign, const, coords, rot, frame, inert, out):
    """Margins of the first ``m`` rows, the rows of the mode not chosen inert."""
    _raw_margins(m, rows, sign, const, coords, rot, frame, out)
    _apply_inert(m, mode, rows, inert, out)


@njit(cache=True, inline="always")
def _choose_mode(m, rows, raw, frame, target, points, target_points, s):
    """The keep-out's mode (:meth:`BoneKeepOut.prepare`) from the raw margins, or -1."""
    if target_points.size == 0:
        return -1
    above, slot = 1e300, 1e300
    for r in range(m):
        tag = rows[r, MODE]
        if tag == ABOVE:
            above = min(above, raw[r])
        elif tag == SLOT:
            slot = min(slot, raw[r])
    tol = s[S_FEASIBLE]
    feasible_above, feasible_slot = above >= -tol, slot >= -tol
    if s[S_PATH] != 0.0:  # the target's lowest vertex above the local surface, given
        s[S_BOTH_HELD] = 1.0 if feasible_above and feasible_slot else 0.0
        if feasible_above and feasible_slot and math.isnan(s[S_TARGET_ABOVE]):
            return NEEDS_TARGET  # the only case the preference decides
        preferred = ABOVE if s[S_TARGET_ABOVE] >= 0.0 else SLOT
    else:
        preferred = _preferred_on_plane(frame, target, points, target_points, s)
    if feasible_above if preferred == ABOVE else feasible_slot:
        return preferred
    other = SLOT if preferred == ABOVE else ABOVE
    if feasible_above if other == ABOVE else feasible_slot:
        return other
    return ABOVE if above >= slot else SLOT


@njit(cache=True, inline="always")
def _preferred_on_plane(frame, target, points, target_points, s):
    """*slot* when the target pose puts a blade vertex below the clearance plane, else
    *above*."""
    # Lowest whole-blade vertex of the target pose above the clearance plane.
    nt0 = target[0, 0] * frame[0, 2] + target[1, 0] * frame[1, 2] + target[2, 0] * frame[2, 2]
    nt1 = target[0, 1] * frame[0, 2] + target[1, 1] * frame[1, 2] + target[2, 1] * frame[2, 2]
    nt2 = target[0, 2] * frame[0, 2] + target[1, 2] * frame[1, 2] + target[2, 2] * frame[2, 2]
    lowest = 1e300
    for j in range(target_points.size):
        k = target_points[j]
        lowest = min(lowest, points[k, 0] * nt0 + points[k, 1] * nt1 + points[k, 2] * nt2)
    height = 0.0
    for i in range(3):
        height += frame[i, 2] * (target[i, 3] - frame[i, 3])
    return ABOVE if height + lowest - s[S_CLEARANCE] >= 0.0 else SLOT


@njit(cache=True)
def build(q, pos, rot, jac, target, deflection, dims, tf, ti, s, qpbuf, scratch, pbuf):
    """Fill this tick's QP; returns the keep-out's mode (-1: none), :data:`BOUNDS_CROSSED` or
    :data:`NEEDS_TARGET` (nothing filled but the raw margins: give the target's height and
    call again).

    Args:
        q, pos, rot, jac: The blade state (n,), (3,), (3, 3), (6, n).
        target: (4, 4) tip pose target of the next tick [m].
        deflection: (3,) deflection compensation [m] (the fixtures and the task act on the
            shifted blade).
        dims: (5,) int64: n, active rows (a prefix), all rows, blade points, target points.
        tf, ti: The packed tables (:func:`tables`); ``s`` the scalar settings.
        qpbuf: The QP's buffer (output, :func:`qp_views`); ``scratch`` the kernels' scratch.
        pbuf: With ``s[S_PATH]`` set, the path query of the blade points at this state
            (:func:`path_views`, the compensated blade): the rows' coordinates are path
            coordinates, their gradients the query's, the orientation rows' frame the tip's
            local frame (and its change along the path); else unused.
    """
    n = q.size
    m, m_all = dims[D_ACTIVE], dims[D_ROWS]
    (
        posture,
        weights,
        lim_lower,
        lim_upper,
        v_max,
        frame,
        sign,
        const,
        points,
        rows,
        (target_points),
    ) = tables(dims, tf, ti)
    H, c, lb, ub, G, h, margins, upper, lower = qp_views(dims, qpbuf)
    scratch3, offsets, coords, task6, jl6, je, _, _ = scratch_views(dims, scratch)
    on_path = s[S_PATH] != 0.0
    pcoords, grads, _, _, d_tangent, d_normal, du_dp, poffsets, oframe = path_views(dims, pbuf)
    tip = dims[D_POINTS]  # the tip's row in the path query
    if on_path:
        coords, offsets = pcoords, poffsets
        oframe = _path_frame(dims, pbuf)[1]
    else:
        _coordinates(pos, rot, deflection, points, frame, offsets, coords)
        oframe = frame
    # -- fixture rows: G = -grad m, h = m - min(eps, max(m, 0)) ------------------------------
    _raw_margins(m, rows, sign, const, coords, rot, oframe, margins)
    mode = _choose_mode(m, rows, margins, frame, target, points, target_points, s)
    if mode == NEEDS_TARGET:
        return mode
    _apply_inert(m, mode, rows, s[S_INERT], margins)
    _fixture_rows(m, m_all, mode, rows, sign, margins, s[S_ALLOWANCE], rot, jac, oframe, frame,
                  offsets, on_path, grads, d_tangent, d_normal, du_dp, tip, G, h)  # fmt: skip
    _task(rot, pos, target, deflection, jac, weights, scratch3, task6, jl6, je)
    _cost(q, posture, weights, task6, je, s, H, c)
    crossed = _step_bounds(q, lim_lower, lim_upper, v_max, s, lb, ub, upper, lower)
    for r in range(m_all):
        upper[n + r] = h[r]
        lower[n + r] = -INF
    return BOUNDS_CROSSED if crossed else mode


@njit(cache=True, inline="always")
def _fixture_rows(
    m, m_all, mode, rows, sign, margins, allowance, rot, jac, oframe, frame, offsets, on_path,
    grads, d_tangent, d_normal, du_dp, tip, G, h,
):  # fmt: skip
    """The fixture rows: ``G = -grad m`` (point rows ``-s (a^T J_v + (r_k x a)^T J_w)``,
    orientation rows ``-s (b x u)^T J_w``, on a path plus the frame's motion with the tip),
    ``h = m - min(allowance, max(m, 0))``; the other mode's rows and the rows past ``m`` zero
    with ``h = inf``; external rows left as the caller filled them."""
    n = jac.shape[1]
    for r in range(m):
        tag = rows[r, MODE]
        if rows[r, KIND] == EXTERNAL:  # G, h and the margin filled by the caller
            continue
        if tag != NO_MODE and tag != mode:
            for j in range(n):
                G[r, j] = 0.0
        elif rows[r, KIND] == ORIENTATION:
            d = rows[r, DOT]
            u = 0 if d < 2 else 2
            b = 1 if d % 2 == 0 else 2
            # (b x u) . J_w
            x0 = rot[1, b] * oframe[2, u] - rot[2, b] * oframe[1, u]
            x1 = rot[2, b] * oframe[0, u] - rot[0, b] * oframe[2, u]
            x2 = rot[0, b] * oframe[1, u] - rot[1, b] * oframe[0, u]
            for j in range(n):
                G[r, j] = -sign[r] * (x0 * jac[3, j] + x1 * jac[4, j] + x2 * jac[5, j])
            if on_path:  # the frame moves with the tip: + (b . du) (du*/dp)^T J_v
                du = d_tangent[tip] if u == 0 else d_normal[tip]
                bd = rot[0, b] * du[0] + rot[1, b] * du[1] + rot[2, b] * du[2]
                g0, g1, g2 = du_dp[tip, 0], du_dp[tip, 1], du_dp[tip, 2]
                for j in range(n):
                    G[r, j] -= sign[r] * bd * (g0 * jac[0, j] + g1 * jac[1, j] + g2 * jac[2, j])
        else:
            k, a = rows[r, POINT_INDEX], rows[r, AXIS]
            if on_path:  # the gradient of the point's path coordinate
                a0, a1, a2 = grads[k, a, 0], grads[k, a, 1], grads[k, a, 2]
            else:
                a0, a1, a2 = frame[0, a], frame[1, a], frame[2, a]
            o0, o1, o2 = offsets[k, 0], offsets[k, 1], offsets[k, 2]
            x0 = o1 * a2 - o2 * a1  # r_k x a
            x1 = o2 * a0 - o0 * a2
            x2 = o0 * a1 - o1 * a0
            for j in range(n):
                g = a0 * jac[0, j] + a1 * jac[1, j] + a2 * jac[2, j]
                g += x0 * jac[3, j] + x1 * jac[4, j] + x2 * jac[5, j]
                G[r, j] = -sign[r] * g
        v = margins[r]
        h[r] = v - min(max(v, 0.0), allowance)
    for r in range(m, m_all):
        for j in range(n):
            G[r, j] = 0.0
        h[r] = INF


@njit(cache=True, inline="always")
def _task(rot, pos, target, deflection, jac, weights, scratch3, task6, jl6, je):
    """The task error ``e = log6(T_b^-1 T*)`` into ``task6`` and its weighted Jacobian
    ``W J_e = -W Jlog6((T_b^-1 T*)^-1) [R^T J_v; R^T J_w]`` into ``je``."""
    n = jac.shape[1]
    # scratch3 rows: 0-2 R_rel, 3 p_rel, 4 w, 5 p_inv, 6-8 R_inv, 9-11 C
    rel = scratch3[0:3]
    prel = scratch3[3]
    w = scratch3[4]
    pinv = scratch3[5]
    rinv = scratch3[6:9]
    cbuf = scratch3[9:12]
    for i in range(3):
        for j in range(3):
            rel[i, j] = (
                rot[0, i] * target[0, j] + rot[1, i] * target[1, j] + rot[2, i] * (target[2, j])
            )
        prel[i] = (
            rot[0, i] * (target[0, 3] - pos[0] - deflection[0])
            + rot[1, i] * (target[1, 3] - pos[1] - deflection[1])
            + rot[2, i] * (target[2, 3] - pos[2] - deflection[2])
        )
    log6(rel, prel, task6, w)
    for i in range(3):
        for j in range(3):
            rinv[i, j] = rel[j, i]
    for i in range(3):
        pinv[i] = -(rel[0, i] * prel[0] + rel[1, i] * prel[1] + rel[2, i] * prel[2])
    jlog6(rinv, pinv, jl6, w, cbuf)
    # je = -jl6 @ [R^T J_v; R^T J_w], weighted by W
    for col in range(n):
        for i in range(3):
            lv = rot[0, i] * jac[0, col] + rot[1, i] * jac[1, col] + rot[2, i] * jac[2, col]
            lw = rot[0, i] * jac[3, col] + rot[1, i] * jac[4, col] + rot[2, i] * jac[5, col]
            scratch3[0, i] = lv  # reuse rel's first row as (R^T J)[:, col] scratch
            scratch3[1, i] = lw
        for row in range(6):
            acc = 0.0
            for i in range(3):
                acc += jl6[row, i] * scratch3[0, i] + jl6[row, 3 + i] * scratch3[1, i]
            je[row, col] = -weights[row] * acc


@njit(cache=True, inline="always")
def _cost(q, posture, weights, task6, je, s, H, c):
    """The cost: ``H = (W J_e)^T (W J_e) + (w_p^2 + lambda) I`` and
    ``c = (W J_e)^T W e + w_p^2 g_p (q - q0)``."""
    n = q.size
    wp2 = s[S_POSTURE_COST2]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for row in range(6):
                acc += je[row, i] * je[row, j]
            H[i, j] = acc
        H[i, i] += wp2 + s[S_DAMPING]
        acc = 0.0
        for row in range(6):
            acc += weights[row] * task6[row] * je[row, i]
        c[i] = acc + wp2 * (s[S_POSTURE_GAIN] * (q[i] - posture[i]))


@njit(cache=True, inline="always")
def _step_bounds(q, lim_lower, lim_upper, v_max, s, lb, ub, upper, lower):
    """The joint step bounds (limits, velocity, the trust region) into ``lb``, ``ub`` and the
    first n entries of DAQP's ``upper`` / ``lower``; whether a pair of bounds crosses."""
    n = q.size
    dt, trust = s[S_DT], s[S_TRUST]
    crossed = False
    for i in range(n):
        step = v_max[i] * dt
        lo = max(lim_lower[i] - q[i], -step)
        hi = min(lim_upper[i] - q[i], step)
        lb[i] = max(lo, min(-trust, hi))
        ub[i] = min(hi, max(trust, lo))
        upper[i] = ub[i]
        lower[i] = lb[i]
        crossed = crossed or lb[i] > ub[i]
    return crossed


@njit(cache=True, inline="always")
def _adapt_trust(alpha, dq, s):
    if alpha < 1.0:
        biggest = 0.0
        for i in range(dq.size):
            biggest = max(biggest, abs(dq[i]))
        s[S_TRUST] = max(alpha * biggest, s[S_MIN_TRUST])
    else:
        s[S_TRUST] = min(2.0 * s[S_TRUST], s[S_MAX_STEP])


@njit(cache=True)
def finish(q, x, dims, qpbuf, scratch, last, q_next, s):
    """Clip the solver's step to the bounds; prove it by Taylor's bound when it is small.

    Returns:
        :data:`PROVEN` (``q_next`` and ``last`` filled, trust adapted) or
        :data:`NEEDS_CHECK` (``dq`` filled, ``q_next`` the full step's trial command; the
        caller checks the nonlinear margins).
    """
    n, m = q.size, dims[D_ACTIVE]
    _, _, lb, ub, G, _, margins, _, _ = qp_views(dims, qpbuf)
    dq = scratch_views(dims, scratch)[6]
    l1 = 0.0
    for i in range(n):
        dq[i] = min(max(x[i], lb[i]), ub[i])
        l1 += abs(dq[i])
    if m == 0:  # nothing armed: the reference leaves the last margins as they were
        for i in range(n):
            q_next[i] = q[i] + dq[i]
        return PROVEN
    for r in range(m, last.size):
        last[r] = np.nan
    tol = s[S_ROW_TOLERANCE]
    if tol >= 0.0 and 0.5 * s[S_CURVATURE] * l1 * l1 + tol <= s[S_VERIFY_TOLERANCE]:
        for i in range(n):
            q_next[i] = q[i] + dq[i]
        for r in range(m):
            acc = 0.0
            for j in range(n):
                acc += G[r, j] * dq[j]
            last[r] = margins[r] - acc
        _adapt_trust(1.0, dq, s)
        return PROVEN
    for i in range(n):  # the full step's trial command (trial_command with alpha = 1)
        q_next[i] = q[i] + dq[i]
    return NEEDS_CHECK


#: :func:`step` results past :data:`PROVEN` and :data:`NEEDS_CHECK`: DAQP failed (its exit flag
#: in the result), no solve (the mode is :data:`NEEDS_TARGET` or :data:`BOUNDS_CROSSED`), or
#: nothing done: the path query is not the one at the state.
SOLVER_FAILED, NOT_SOLVED, NEEDS_LOCATE = 2, 3, 4
#: Entries of the ``solver`` array of :func:`step` (:class:`~.daqp_workspace.DaqpWorkspace`):
#: the addresses of DAQP's workspace, problem and result structs, the workspace's constraint
#: states, and the entry of the problem's pointer to its constraint states.
WORK, PROBLEM, RESULT, WORK_SENSE, SENSE_AT = range(5)
#: ``DAQP_UPDATE_Rinv | _M | _v | _d | _sense`` (what ``daqp.Model.update(H, f, A, bupper,
#: blower)`` updates).
UPDATE_ALL = 1 | 2 | 4 | 8 | 16
# DAQP's C functions by symbol name (resolved when the compiled code is linked; the library is
# loaded by :mod:`.daqp_workspace`), pointers as 64-bit integers:
# int daqp_update_ldp(const int mask, DAQPWorkspace* work, DAQPProblem* qp);
_daqp_update_ldp: Any = types.ExternalFunction(
    "daqp_update_ldp", types.int32(types.int32, types.uint64, types.uint64)
)
# void daqp_solve(DAQPResult* res, DAQPWorkspace* work);
_daqp_solve: Any = types.ExternalFunction("daqp_solve", types.void(types.uint64, types.uint64))


@njit(cache=True)
def solve_in(solver, exitflag):
    """DAQP on the QP its C workspace points at: ``daqp_update_ldp`` with :data:`UPDATE_ALL`,
    then ``daqp_solve`` (the calls of ``daqp.Model.update(H, f, A, bupper, blower)`` and
    ``solve``), after which the problem's constraint states are the workspace's own (the
    next solve's hot start). Returns DAQP's exit flag, the update's when it failed (no solve
    then); it is also in ``exitflag`` (1,)."""
    flag = _daqp_update_ldp(UPDATE_ALL, solver[WORK], solver[PROBLEM])
    if flag < 0:
        exitflag[0] = flag
        return flag
    _daqp_solve(solver[RESULT], solver[WORK])
    solver[solver[SENSE_AT]] = solver[WORK_SENSE]
    return exitflag[0]


@njit(cache=True, inline="always")
def _located_at(key, pos, rot, deflection):
    """Whether the pose key (:meth:`~usoctl.geometry.path.SurfacePath.locate_buffered`: the
    located position, the rotation row by row) holds the pose ``pos + deflection``, ``rot``
    bit for bit (the sum as ``np.add`` computes it; a NaN key never does)."""
    same = True
    for i in range(3):
        same &= key[i] == pos[i] + deflection[i]
        for j in range(3):
            same &= key[3 + 3 * i + j] == rot[i, j]
    return same


@njit(cache=True)
def step(
    q, pos, rot, jac, target, deflection, dims, tf, ti, s, qpbuf, scratch, pbuf, located, solver,
    exitflag, x, last, q_next,
):  # fmt: skip
    """:func:`build`, DAQP's update and solve in its C workspace, :func:`finish`: one call.

    The solve is :func:`solve_in` (the C calls of ``daqp.Model.update`` and ``solve``,
    hot-started from the last working set).

    On a path the query in ``pbuf`` must be the one at this state: ``located`` is its pose
    key (:meth:`~usoctl.geometry.path.SurfacePath.locate_buffered`); at another pose nothing is
    done (:data:`NEEDS_LOCATE`: locate, then call again). The accepted trial of the last step
    is the next state, so the query of its check is this one's.

    Args:
        q ... pbuf: As :func:`build`; ``last``, ``q_next`` as :func:`finish`.
        located: (13,) the pose key of the query in ``pbuf`` (on a path).
        solver: (uint64) the workspace's entries :data:`WORK` ... :data:`SENSE_AT` and structs.
        exitflag: (1,) int32: DAQP's exit flag (the update's when it failed).
        x: (n,) where DAQP writes the solution.

    Returns:
        ``(mode, status)``: the keep-out mode as :func:`build` returns it, and
        :data:`PROVEN` / :data:`NEEDS_CHECK` (as :func:`finish`), :data:`SOLVER_FAILED`,
        :data:`NOT_SOLVED` (mode :data:`NEEDS_TARGET` or :data:`BOUNDS_CROSSED`) or
        :data:`NEEDS_LOCATE` (mode :data:`NO_MODE`).
    """
    if s[S_PATH] != 0.0 and not _located_at(located, pos, rot, deflection):
        return NO_MODE, NEEDS_LOCATE
    mode = build(q, pos, rot, jac, target, deflection, dims, tf, ti, s, qpbuf, scratch, pbuf)
    if mode == NEEDS_TARGET or mode == BOUNDS_CROSSED:
        return mode, NOT_SOLVED
    if solve_in(solver, exitflag) < 1:
        return mode, SOLVER_FAILED
    return mode, finish(q, x, dims, qpbuf, scratch, last, q_next, s)


@njit(cache=True)
def trial_command(q, dims, scratch, alpha, q_next):
    """``q_next = q + alpha dq``."""
    dq = scratch_views(dims, scratch)[6]
    for i in range(q.size):
        q_next[i] = q[i] + alpha * dq[i]


@njit(cache=True)
def check_trial(pos, rot, mode, deflection, dims, tf, ti, qpbuf, scratch, last, alpha, s, pbuf):
    """Nonlinear margins at the trial state (pose ``pos``, ``rot``) against the floor.

    The floor is :math:`\\min(m_{current}, -\\delta_v)`. Accepting fills ``last`` and adapts
    the trust region. Returns True when the trial step is accepted. With ``s[S_PATH]`` set,
    ``pbuf`` holds the path query at the trial state (as for :func:`build`).
    """
    m = dims[D_ACTIVE]
    frame, sign, const, points, rows = tables(dims, tf, ti)[5:10]
    margins = qp_views(dims, qpbuf)[6]
    _, offsets, coords, _, _, _, dq, trial = scratch_views(dims, scratch)
    oframe = frame
    if s[S_PATH] != 0.0:
        coords, oframe = _path_frame(dims, pbuf)
    else:
        _coordinates(pos, rot, deflection, points, frame, offsets, coords)
    _margins(m, mode, rows, sign, const, coords, rot, oframe, s[S_INERT], trial)
    verify = s[S_VERIFY_TOLERANCE]
    for r in range(m):
        if trial[r] < min(margins[r], -verify):
            return False
    for r in range(m):
        last[r] = trial[r]
    _adapt_trust(alpha, dq, s)
    return True


@njit(cache=True)
def hold(q, dims, qpbuf, last, q_next, s):
    """No shortened step held: hold the current command, trust to its minimum."""
    m = dims[D_ACTIVE]
    margins = qp_views(dims, qpbuf)[6]
    for i in range(q.size):
        q_next[i] = q[i]
    for r in range(m):
        last[r] = margins[r]
    s[S_TRUST] = max(0.0, s[S_MIN_TRUST])


@njit(cache=True)
def fixture_minima(
    pos, rot, deflection, mode, inert, dims, tf, ti, scratch, starts, out, pbuf, on_path
):
    """Smallest nonlinear margin of each fixture at the pose ``pos``, ``rot`` into ``out``.

    ``starts`` (F,) int64: each fixture's first row (rows in the layout's order). The
    keep-out's rows of the mode not ``mode`` are ``inert``, as :meth:`BoneKeepOut.margins`
    makes them; ``deflection`` (3,) shifts the blade [m]. With ``on_path``, the fixtures along
    a path read the path query in ``pbuf`` (:func:`path_views`, filled at that pose, shifted
    by ``deflection``, by the caller).
    """
    m = dims[D_ROWS]
    frame, sign, const, points, rows = tables(dims, tf, ti)[5:10]
    _, offsets, coords, _, _, _, _, margins = scratch_views(dims, scratch)
    oframe = frame
    if on_path:
        coords, oframe = _path_frame(dims, pbuf)
    else:
        _coordinates(pos, rot, deflection, points, frame, offsets, coords)
    _margins(m, mode, rows, sign, const, coords, rot, oframe, inert, margins)
    n_fixtures = starts.size
    for f in range(n_fixtures):
        end = starts[f + 1] if f + 1 < n_fixtures else m
        lowest = np.inf
        for r in range(starts[f], end):
            lowest = min(lowest, margins[r])
        out[f] = lowest
