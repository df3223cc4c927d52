r"""Bone keep-out: outside the kerf slot, the whole blade stays above the bone surface.

The bone is below its surface; heights are measured along the normal above the local tangent
plane at each vertex's closest path point (:mod:`usoctl.geometry.path`; on a straight line on a
plane, above the planned surface plane: :math:`z^T (v - o)`). The blade may only be in the bone
through the slot it cuts, so the allowed set of the blade is a union of two sets, *modes*:

- **above**: every vertex :math:`v_k` of the blade box (edge to full blade length) is at least
  the clearance :math:`c` above the surface, :math:`z(v_k) - c \ge 0`;
- **slot**: the vertices of the blade part up to the immersion height :math:`H`
  (:meth:`usoctl.model.tool.ToolSpec.immersion_height`) lie in the kerf column swept along the
  path (:class:`~.kerf.Kerf`: :math:`-a \le s(v_k) \le L + a`, :math:`|y(v_k)| \le h_y`), and
  the vertices from :math:`H` to the blade's end are above the clearance.

On a straight line both modes are convex hulls of vertex constraints, so a mode holding at the
vertices holds for the whole blade body: in *above* the blade is above the clearance plane; in
*slot* the part up to :math:`H` is inside the column and the rest above the plane. Either way no
blade point is in the bone outside the kerf. On a curved path the blade's faces are straight
between the vertices while the column and the local tangent planes bend: the straight faces
between vertices that satisfy a mode stay within :math:`\kappa_g w^2/8` of the column's walls
and above the surface where it is convex (the plan's loader refuses a surface that rises above
the local tangent planes near the path, so that a height above them is a height above the
bone); the bend bound of the plan (:func:`usoctl.geometry.path.minimum_radius`) keeps that
within the kerf's corridor share.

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
state, and the blade is never in the bone outside the kerf (on a curved path every step is
checked nonlinearly, :mod:`.points`). Switching modes needs a state where
both hold (the blade in the column, above the clearance): the motion program passes through
one above the entry and above the end of the line.
"""

from __future__ import annotations

import numpy as np

from ...errors import ConfigError
from ...geometry.path import SurfacePath
from ...model.blade import BladeState
from .base import Fixture
from .kerf import Kerf
from .points import COORD_Z, CompiledPointFixtures, PointFixture

#: Margin [m] of the rows of the mode not chosen (never active in the QP).
INERT_MARGIN = 1.0
#: A mode counts as feasible down to this margin [m] (the controller's verification tolerance).
FEASIBLE_TOLERANCE = 5e-10


class SurfaceClearance(PointFixture):
    r"""Points of the blade at least :math:`c` above the local bone surface.

    .. math::

        m_k = z(v_k) - c \ge 0 \quad\text{(on a straight line: } z^T (v_k - o) - c\text{)}.

    Args:
        path: The cut path.
        clearance: :math:`c` [m], >= 0.
        points: (k, 3) blade points in the tip frame [m].
    """

    name = "surface_clearance"

    def __init__(self, path: SurfacePath, clearance: float, points: np.ndarray):
        if not clearance >= 0.0:
            raise ConfigError(f"surface clearance {clearance!r} m must be >= 0")
        self.path = path
        self.clearance = float(clearance)
        self.points = np.asarray(points, dtype=float)
        self.rows = len(self.points)

    def row_spec(self):
        k = np.arange(len(self.points))
        return k, np.full(k.size, COORD_Z), np.ones(k.size), np.full(k.size, -self.clearance)


class BoneKeepOut(Fixture):
    """The blade touches the bone only through the kerf slot (module docstring).

    Rows: first the *above* mode's (one per vertex of ``blade_vertices``), then the *slot*
    mode's (the kerf's four per vertex of ``slot_vertices``, then one per ``upper_vertices``);
    the mode is chosen each tick (:meth:`prepare`), the rows of the other mode are inert.

    Args:
        path: The cut path (its arc length :math:`L`).
        half_width: Lateral half-width :math:`h_y` of the slot [m], > 0 (corridor tolerance
            plus half the blade thickness).
        end_overrun: Overrun tolerance :math:`a` past each end of the path [m], >= 0.
        clearance: Clearance :math:`c` above the surface outside the slot [m], >= 0.
        blade_vertices: (8, 3) vertices of the whole blade box in the tip frame [m].
        slot_vertices: (8, 3) vertices of the blade part up to the immersion height [m].
        upper_vertices: (8, 3) vertices from the immersion height to the blade's end [m].
    """

    name = "bone_keep_out"
    #: Armed from the first tick to the last (the approach and the return included).
    armed_from_start = True
    ABOVE, SLOT = 0, 1

    def __init__(
        self,
        path: SurfacePath,
        half_width: float,
        end_overrun: float,
        clearance: float,
        blade_vertices: np.ndarray,
        slot_vertices: np.ndarray,
        upper_vertices: np.ndarray,
    ):
        self.path = path
        self.above = SurfaceClearance(path, clearance, blade_vertices)
        self.kerf = Kerf(path, half_width, end_overrun, slot_vertices)
        self.upper = SurfaceClearance(path, clearance, upper_vertices)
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
        self.clearance = float(clearance)
        self.mode = self.ABOVE
        self._all = np.empty(self.rows)

    def second_derivative_bound(self, reach: float) -> float:
        return self.above.second_derivative_bound(reach)

    def prepare(self, state: BladeState, target: np.ndarray) -> None:
        """Choose this tick's mode from the current state and the 4x4 target tip pose: the
        lowest whole-blade vertex of the target above the clearance (:meth:`choose_mode`)."""
        # The above mode's own set (every use of it locates anew, so the target's query in
        # its buffers is never read as the state's).
        coords = self._mode_sets[self.ABOVE].coordinates(target[:3, 3], target[:3, :3])
        self.choose_mode(state, float(coords[:, COORD_Z].min()) - self.clearance)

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
