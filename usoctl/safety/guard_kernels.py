"""The supervisor's per-tick arithmetic, compiled (numba): one call instead of a dozen numpy
calls on 7-vectors, each of which costs about a microsecond of call overhead.

Each kernel returns a code; the supervisor words a fault (with numpy, off the hot path) only
when one is found. The checks are the supervisor's own (:mod:`.supervisor` gives their
meaning); ``tests/test_guard_kernels.py`` holds them against their numpy statements.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Codes: no fault, a non-finite value.
OK, NOT_FINITE = -1, -2


@njit(cache=True)
def joint_guard(q_next, lower, upper, headroom, allowed):
    """Joint limit margins of the command ``q_next`` (n,) [rad].

    Updates ``headroom`` (n,) with each joint's smallest margin :math:`\\min(q - l, u - q)`.

    Returns:
        :data:`NOT_FINITE` (headroom untouched), the joint with the smallest margin when some
        margin is below ``allowed`` [rad], else :data:`OK`.
    """
    n = q_next.size
    for i in range(n):
        if not math.isfinite(q_next[i]):
            return NOT_FINITE
    worst, worst_margin, crossed = 0, np.inf, False
    for i in range(n):
        margin = min(q_next[i] - lower[i], upper[i] - q_next[i])
        headroom[i] = min(headroom[i], margin)
        if margin < worst_margin:
            worst, worst_margin = i, margin
        if margin < allowed:
            crossed = True
    return worst if crossed else OK


@njit(cache=True)
def tracking_guard(q_meas, q_cmd, tolerance):
    """:data:`NOT_FINITE`, the joint farthest from its command when one is farther than
    ``tolerance`` [rad], else :data:`OK`."""
    n = q_meas.size
    for i in range(n):
        if not math.isfinite(q_meas[i]):
            return NOT_FINITE
    worst, worst_error, crossed = 0, -1.0, False
    for i in range(n):
        error = abs(q_meas[i] - q_cmd[i])
        if error > worst_error:
            worst, worst_error = i, error
        if error > tolerance:
            crossed = True
    return worst if crossed else OK


@njit(cache=True)
def lowest_below(minima, active, tolerance):
    """Index of the smallest of ``minima[:active]`` when it is below ``-tolerance``, else
    :data:`OK`."""
    worst, worst_margin = 0, np.inf
    for i in range(active):
        if minima[i] < worst_margin:
            worst, worst_margin = i, minima[i]
    return worst if active > 0 and worst_margin < -tolerance else OK


@njit(cache=True)
def tip_distance(position, target):
    """Distance [m] of the tip ``position`` (3,) from the ``target`` (4, 4) pose's origin."""
    s = 0.0
    for i in range(3):
        d = position[i] - target[i, 3]
        s += d * d
    return math.sqrt(s)


@njit(cache=True)
def measured_is_commanded(q_meas, q_cmd, deflection):
    """True when the measured joints equal the command and no deflection is estimated (an
    ideal plant: the measured blade is the commanded one, already checked)."""
    for i in range(q_meas.size):
        if q_meas[i] != q_cmd[i]:
            return False
    for i in range(deflection.size):
        if deflection[i] != 0.0:
            return False
    return True


@njit(cache=True)
def any_nonzero(vector):
    """True when some entry of ``vector`` is not zero (e.g. a deflection estimate)."""
    for i in range(vector.size):
        if vector[i] != 0.0:
            return True
    return False
