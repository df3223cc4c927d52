r"""Bone keep-out: outside the kerf slot, the whole blade stays above the surface.

The bone is the half-space below the planned surface plane. The blade may only be in it through
the slot it cuts, so the allowed set of the blade is a union of two convex sets, *modes*:

- **above**: every vertex :math:`v_k` of the blade box (edge to full blade length) is at least
  the clearance :math:`c` above the surface, :math:`z^T (v_k - o) - c \ge 0`;
- **slot**: the vertices of the blade part up to the immersion height :math:`H`
  (:meth:`usoctl.model.tool.ToolSpec.immersion_height`) lie in the kerf column
  (:class:`~.kerf.Kerf`: :math:`-a \le x \le L + a`, :math:`|y| \le h_y`), and the vertices
  from :math:`H` to the blade's end are above the clearance.

Both modes are convex hulls of vertex constraints, so a mode holding at the vertices holds for
the whole blade body: in *above* the blade is above the clearance plane; in *slot* the part up
to :math:`H` is inside the column and the rest above the plane. Either way no blade point is in
the bone outside the kerf.

**Mode choice** (:meth:`BoneKeepOut.prepare`, once per tick before the QP is built): a mode is
*feasible* when the current state satisfies it (all its margins :math:`\ge -\delta`). The
preferred mode is *slot* when the target pose would put a blade vertex below the clearance,
else *above*; the preferred mode is taken when feasible, else the other feasible one, else
(only for a state imposed from outside) the one with the larger smallest margin. The QP rows
are those of the chosen mode only (the other mode's rows are made inert: zero gradient, margin
:data:`INERT_MARGIN`).

**Why this can never make the QP infeasible, and never lets the blade into the bone.** The
chosen mode holds at the current state, so its tightened rows admit :math:`\Delta q = 0`
(:func:`~.base.tightened`). The controller accepts a step only when the chosen mode's nonlinear
margins hold at the next state (its verification), so that mode is feasible again at the next
tick: by induction, from a start that satisfies either mode, some mode holds at every commanded
state, and the blade is never in the bone outside the kerf. Switching modes needs a state where
both hold (the blade in the column, above the clearance): the motion program passes through
one above the entry and above the end of the line.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...errors import ConfigError
from ...model.blade import BladeState
from .base import Fixture
from .kerf import Kerf
from .points import AXIS_Z, CompiledPointFixtures, PointFixture

#: Margin [m] of the rows of the mode not chosen (never active in the QP).
INERT_MARGIN = 1.0
#: A mode counts as feasible down to this margin [m] (the controller's verification tolerance).
FEASIBLE_TOLERANCE = 5e-10


class ClearancePlane(PointFixture):
    r"""Points of the blade at least :math:`c` above the surface plane.

    .. math::

        m_k = z^T (v_k - o) - c \ge 0, \qquad \nabla m_k = z^T J_{v_k}.

    Args:
        plan_frame: (4, 4) plan frame in the base frame [m] (z the outward normal).
        clearance: :math:`c` [m], >= 0.
        points: (k, 3) blade points in the tip frame [m].
    """

    name = "clearance_plane"

    def __init__(self, plan_frame: np.ndarray, clearance: float, points: np.ndarray):
        if not clearance >= 0.0:
            raise ConfigError(f"surface clearance {clearance!r} m must be >= 0")
        self.plan_frame = np.array(plan_frame, dtype=float)
        self.clearance = float(clearance)
        self.points = np.asarray(points, dtype=float)
        self.rows = len(self.points)

    def row_spec(self):
        k = np.arange(len(self.points))
        return k, np.full(k.size, AXIS_Z), np.ones(k.size), np.full(k.size, -self.clearance)


class TwoModeKeepOut(Fixture):
    """The mode mechanics shared by the bone keep-outs (planar, :class:`BoneKeepOut`; along a
    path, :class:`~.path_keep_out.PathKeepOut`): the *above* rows then the *slot* rows, the mode
    chosen each tick (:meth:`choose_mode`), the rows of the other mode inert.

    Subclasses set :attr:`rows`, ``_rows`` (every row's margins), ``_mode_rows`` (the two row
    slices), ``_mode_sets`` (each mode's rows on their own), ``_inert`` (the rows inert in each
    mode), ``_all`` (a buffer of every row) and :attr:`mode`, and implement :meth:`prepare`
    with the target's height above the clearance.
    """

    #: Armed from the first tick to the last (the approach and the return included).
    armed_from_start = True
    ABOVE, SLOT = 0, 1
    mode: int
    # Set by the subclasses (compiled planar or path rows: both have margins / evaluate).
    _rows: Any
    _mode_sets: tuple[Any, Any]
    _mode_rows: tuple[slice, slice]
    _inert: tuple[slice, slice]
    _all: np.ndarray

    def mode_margins(self, state: BladeState) -> tuple[float, float]:
        """Smallest margin of the *above* and of the *slot* mode at ``state`` [m]."""
        m = self._rows.margins(state, self._all)
        above, slot = self._mode_rows
        return float(m[above].min()), float(m[slot].min())

    def clearance_margin(self, state: BladeState) -> float:
        """Signed distance to the allowed set: the better mode's smallest margin [m]."""
        return max(self.mode_margins(state))

    def choose_mode(self, state: BladeState, target_above: float) -> None:
        """Set this tick's mode (module docstring): *slot* preferred when the target puts a
        blade vertex below the clearance (``target_above`` < 0 [m]), *above* otherwise; the
        preferred mode when the current state satisfies it, else the other feasible one, else
        the one with the larger smallest margin."""
        above, slot = self.mode_margins(state)
        preferred = self.ABOVE if target_above >= 0.0 else self.SLOT
        feasible = (above >= -FEASIBLE_TOLERANCE, slot >= -FEASIBLE_TOLERANCE)
        if feasible[preferred]:
            self.mode = preferred
        elif feasible[1 - preferred]:
            self.mode = 1 - preferred
        else:
            self.mode = self.ABOVE if above >= slot else self.SLOT

    def margins(self, state: BladeState) -> np.ndarray:
        out = np.empty(self.rows)
        rows = self._mode_rows[self.mode]
        self._mode_sets[self.mode].margins(state, out[rows])
        out[self._inert[self.mode]] = INERT_MARGIN
        return out

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        rows = self._mode_rows[self.mode]
        self._mode_sets[self.mode].evaluate(state, margins[rows], gradient[rows])
        inert = self._inert[self.mode]
        margins[inert] = INERT_MARGIN
        gradient[inert] = 0.0


class BoneKeepOut(TwoModeKeepOut):
    """The blade touches the bone only through the kerf slot (module docstring).

    Rows: first the *above* mode's (one per vertex of ``blade_vertices``), then the *slot*
    mode's (the kerf's four per vertex of ``slot_vertices``, then one per ``upper_vertices``).

    Args:
        plan_frame: (4, 4) plan frame in the base frame [m].
        length: Line length :math:`L` [m], > 0.
        half_width: Lateral half-width :math:`h_y` of the slot [m], > 0.
        end_overrun: Overrun tolerance :math:`a` past each line end [m], >= 0.
        clearance: Clearance :math:`c` above the surface outside the slot [m], >= 0.
        blade_vertices: (8, 3) vertices of the whole blade box in the tip frame [m].
        slot_vertices: (8, 3) vertices of the blade part up to the immersion height [m].
        upper_vertices: (8, 3) vertices from the immersion height to the blade's end [m].
    """

    name = "bone_keep_out"

    def __init__(
        self,
        plan_frame: np.ndarray,
        length: float,
        half_width: float,
        end_overrun: float,
        clearance: float,
        blade_vertices: np.ndarray,
        slot_vertices: np.ndarray,
        upper_vertices: np.ndarray,
    ):
        self.above = ClearancePlane(plan_frame, clearance, blade_vertices)
        self.kerf = Kerf(plan_frame, length, half_width, end_overrun, slot_vertices)
        self.upper = ClearancePlane(plan_frame, clearance, upper_vertices)
        self._rows = CompiledPointFixtures([self.above, self.kerf, self.upper])
        self.rows = self._rows.rows
        n_above = self.above.rows
        self._mode_rows = (slice(0, n_above), slice(n_above, self.rows))
        self._inert = (self._mode_rows[1], self._mode_rows[0])  # rows inert in each mode
        # Each mode's rows on their own: only the chosen mode's gradient is computed.
        self._mode_sets = (
            CompiledPointFixtures([self.above]),
            CompiledPointFixtures([self.kerf, self.upper]),
        )
        self._origin = self.above.plan_frame[:3, 3].copy()
        self._normal = self.above.plan_frame[:3, 2].copy()
        self.clearance = float(clearance)
        self.mode = self.ABOVE
        self._all = np.empty(self.rows)

    def prepare(self, state: BladeState, target: np.ndarray) -> None:
        """Choose this tick's mode from the current state and the 4x4 target tip pose."""
        # Lowest blade vertex of the target pose above the clearance plane.
        n = self._normal
        lowest = float((self.above.points @ (target[:3, :3].T @ n)).min())
        target_above = float(n @ (target[:3, 3] - self._origin)) + lowest - self.clearance
        self.choose_mode(state, target_above)
