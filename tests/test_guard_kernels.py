"""The supervisor's compiled arithmetic equals its numpy statement (random vectors)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from usoctl.safety import guard_kernels as g

VECTOR = st.lists(st.floats(-4.0, 4.0, allow_nan=False), min_size=7, max_size=7).map(np.array)


@settings(max_examples=200, deadline=None)
@given(q=VECTOR, allowed=st.floats(-0.01, 0.01), bad=st.sampled_from([None, np.nan, np.inf]))
def test_joint_guard_is_the_margin_statement(q, allowed, bad):
    lower, upper = np.full(7, -2.9), np.full(7, 2.9)
    if bad is not None:
        q[3] = bad
    headroom = np.full(7, 0.5)
    code = g.joint_guard(q, lower, upper, headroom, allowed)
    if bad is not None:
        assert code == g.NOT_FINITE
        assert np.all(headroom == 0.5)  # untouched
        return
    margins = np.minimum(q - lower, upper - q)
    np.testing.assert_array_equal(headroom, np.minimum(0.5, margins))
    expected = int(np.argmin(margins)) if np.any(margins < allowed) else g.OK
    assert code == expected


@settings(max_examples=200, deadline=None)
@given(q=VECTOR, offset=VECTOR, tol=st.floats(0.0, 2.0), nan=st.booleans())
def test_tracking_guard_is_the_error_statement(q, offset, tol, nan):
    measured = q + 0.1 * offset
    if nan:
        measured[0] = np.nan
        assert g.tracking_guard(measured, q, tol) == g.NOT_FINITE
        return
    err = np.abs(measured - q)
    expected = int(np.argmax(err)) if np.any(err > tol) else g.OK
    assert g.tracking_guard(measured, q, tol) == expected


@settings(max_examples=200, deadline=None)
@given(minima=VECTOR, active=st.integers(0, 7), tol=st.floats(0.0, 1.0))
def test_lowest_below_is_the_minimum_statement(minima, active, tol):
    expected = int(np.argmin(minima[:active])) if active and minima[:active].min() < -tol else g.OK
    assert g.lowest_below(minima, active, tol) == expected


def test_tip_distance_and_the_ideal_plant_test():
    target = np.eye(4)
    target[:3, 3] = [0.1, 0.2, 0.3]
    position = np.array([0.1, 0.2, 0.7])
    assert g.tip_distance(position, target) == np.linalg.norm(position - target[:3, 3])
    q = np.arange(7.0)
    assert g.measured_is_commanded(q, q.copy(), np.zeros(3))
    assert not g.measured_is_commanded(q, q + 1e-15, np.zeros(3))
    assert not g.measured_is_commanded(q, q.copy(), np.array([0.0, 1e-12, 0.0]))


def test_any_nonzero():
    assert not g.any_nonzero(np.zeros(3))
    assert g.any_nonzero(np.array([0.0, -1e-300, 0.0]))
