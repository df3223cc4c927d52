"""The controller's fixtures as flat tables for the compiled tick (made once, refreshed on change).

Every row of the controller (in its row order) is one entry of :attr:`KernelLayout.rows`:

- a *point* row :math:`m = s\\, a^T (p_k - o) + c` (:mod:`..virtual_fixtures.points`): the
  blade point :math:`k`, the plan axis :math:`a`, the sign and the constant;
- an *orientation* row :math:`m = s\\, u^T b + c` (:class:`~..virtual_fixtures.BladeOrientation`):
  which of the four dot products of the plan's x, z with the blade's y, z axes;
- for the bone keep-out's rows also the *mode* they belong to (above / slot): the rows of the
  mode not chosen are inert, exactly as :class:`~..virtual_fixtures.BoneKeepOut` makes them.

Every fixture is on the cut path (a line is a path, :mod:`..virtual_fixtures.points`). On a
straight path the rows read the plane frame's coordinates (:attr:`KernelLayout.frame`), computed
in the kernels; on a curved one (:attr:`KernelLayout.path`) the plan coordinates are replaced by
the path coordinates of each point (arc length, lateral offset, height above the local surface)
and the orientation's plan axes by the tip's local frame, the coordinates and gradients coming
each tick from the path's compiled query (:class:`~.tick.CompiledTick`). The obstacle clearance
(:class:`~..virtual_fixtures.ObstacleClearance`: coal distances, no kernel) has *external* rows:
the caller fills them each tick (:attr:`KernelLayout.external`). A fixture this layout does not
know makes
:class:`KernelUnsupported`: the controller then runs its reference (pure Python) tick, which
handles any :class:`~..virtual_fixtures.Fixture`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ...errors import ConfigError
from ..virtual_fixtures import (
    BladeOrientation,
    BoneKeepOut,
    Fixture,
    ObstacleClearance,
    PointFixture,
)
from ..virtual_fixtures.base import LINEARISATION_ALLOWANCE
from ..virtual_fixtures.keep_out import FEASIBLE_TOLERANCE, INERT_MARGIN
from .kernels import (
    AXIS,
    DOT,
    EXTERNAL,
    KIND,
    MODE,
    N_SCALARS,
    NO_MODE,
    ORIENTATION,
    POINT,
    POINT_INDEX,
    S_ALLOWANCE,
    S_CLEARANCE,
    S_CURVATURE,
    S_DAMPING,
    S_DT,
    S_FEASIBLE,
    S_INERT,
    S_MAX_STEP,
    S_MIN_TRUST,
    S_PATH,
    S_POSTURE_COST2,
    S_POSTURE_GAIN,
    S_ROW_TOLERANCE,
    S_TRUST,
    S_VERIFY_TOLERANCE,
)


class KernelUnsupported(ConfigError):
    """The compiled tick cannot represent these fixtures (the reference tick runs instead)."""


def shared_points(fixtures: Sequence[PointFixture]) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """The distinct blade points of ``fixtures`` (U, 3) [m], in order of first use, and for
    each fixture (by ``id``) the index of each of its points among them.

    The fixtures share many points (the keep-out's upper vertices are slot and blade vertices,
    the floor's corners and the corridor's edge ends are blade vertices: 14 distinct of 30 for
    the shipped tool); each is located on a curved path once per query. Equal means equal to
    the bit: a point's coordinates, margins and gradients are then the same numbers.
    """
    index: dict[bytes, int] = {}
    distinct: list[np.ndarray] = []
    of_fixture: dict[int, np.ndarray] = {}
    for f in fixtures:
        points = np.asarray(f.points, dtype=float)
        ids = np.empty(len(points), dtype=np.int64)
        for j, p in enumerate(points):
            key = p.tobytes()
            if key not in index:
                index[key] = len(distinct)
                distinct.append(p)
            ids[j] = index[key]
        of_fixture[id(f)] = ids
    return of_fixture, np.array(distinct).reshape(-1, 3)


class KernelLayout:
    """Tables of the controller's fixtures (and its posture, weights, limits) for the kernels.

    Everything is packed in two flat arrays, :attr:`tf` (float) and :attr:`ti` (int64), in the
    order :func:`.kernels.tables` reads them (a few kernel arguments instead of dozens: a
    compiled call's cost grows with its argument count); the attributes below are views.

    Args:
        fixtures: The controller's fixtures, in its row order.
        posture: (n,) posture target [rad]. weights: (6,) task weights.
        lower, upper, v_max: (n,) joint limits with margin [rad], velocity limits [rad/s].

    Raises:
        KernelUnsupported: a fixture type the kernel does not know, blade fixtures on more
            than one path, or more than one keep-out.

    Attributes:
        rows: (R, 5) int64 per row: kind, point index, plan axis, keep-out mode tag, dot index.
        sign, const: (R,) float per row (point and orientation rows alike).
        points: (K, 3) blade points of all point rows, in the tip frame [m].
        frame: (4, 4) the plane frame of a straight path [m] (the identity on a curved one:
            every row reads the path's query).
        target_points: (V,) int64 indices in :attr:`points` of the keep-out's whole-blade
            vertices (its mode choice tests the target pose with them).
        keep_out: The :class:`BoneKeepOut` among the fixtures, or ``None``.
        path: The curved :class:`~usoctl.geometry.path.SurfacePath` of the fixtures, or
            ``None`` (a straight path: the kernels' affine coordinates).
    """

    def __init__(
        self,
        fixtures: Sequence[Fixture],
        posture: np.ndarray,
        weights: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        v_max: np.ndarray,
    ):
        self.fixtures = list(fixtures)
        if not self.fixtures:
            raise KernelUnsupported("no fixtures (the reference tick runs a controller without)")
        point_fixtures: list[PointFixture] = []
        keep_outs = [f for f in self.fixtures if isinstance(f, BoneKeepOut)]
        if len(keep_outs) > 1:
            raise KernelUnsupported("more than one bone keep-out")
        self.keep_out = keep_outs[0] if keep_outs else None
        for f in self.fixtures:
            if isinstance(f, BoneKeepOut):
                point_fixtures += [f.above, f.kerf, f.upper]
            elif isinstance(f, PointFixture):
                point_fixtures.append(f)
            elif not isinstance(f, (ObstacleClearance, BladeOrientation)):
                # (the obstacle clearance has external rows, filled by the caller)
                raise KernelUnsupported(f"fixture {f.name!r} ({type(f).__name__}) is not compiled")
        cut_path = self._one_path()
        self.path = cut_path if cut_path is not None and cut_path.curved else None
        frame = np.eye(4)
        if cut_path is not None and cut_path.plane_frame is not None:
            frame = cut_path.plane_frame
        self.frame = frame.copy()
        self._point_fixtures = point_fixtures
        for f in point_fixtures:  # a parameter change (a pass floor) reaches these tables too
            if not hasattr(f, "_compiled_in"):
                f._compiled_in = []
            f._compiled_in.append(self)
        n_rows = sum(f.rows for f in self.fixtures)
        n_points = len(shared_points(point_fixtures)[1])
        n = len(posture)
        self.tf = np.zeros(n + 6 + 3 * n + 16 + 2 * n_rows + 3 * n_points)
        o = 0
        for part in (posture, weights, lower, upper, v_max, frame.ravel()):
            self.tf[o : o + len(part)] = part
            o += len(part)
        self.sign = self.tf[o : o + n_rows]
        self.const = self.tf[o + n_rows : o + 2 * n_rows]
        self.points = self.tf[o + 2 * n_rows :].reshape(n_points, 3)
        n_target = len(self.keep_out.above.points) if self.keep_out is not None else 0
        self.ti = np.zeros(5 * n_rows + n_target, dtype=np.int64)
        self.rows = self.ti[: 5 * n_rows].reshape(n_rows, 5)
        self.target_points = self.ti[5 * n_rows :]
        self.refresh()
        if self.keep_out is not None:
            self.target_points[:] = self._point_index[id(self.keep_out.above)]
        #: The fixtures whose rows the caller fills (kernels.EXTERNAL) and their rows.
        starts = np.cumsum([0] + [f.rows for f in self.fixtures])
        self.external: list[tuple[ObstacleClearance, slice]] = [
            (f, slice(int(starts[i]), int(starts[i + 1])))
            for i, f in enumerate(self.fixtures)
            if isinstance(f, ObstacleClearance)
        ]
        #: (5,) int64 ``dims`` of the kernels: n, active rows (set per tick), rows, points,
        #: target points.
        self.dims = np.array([n, n_rows, n_rows, n_points, n_target], dtype=np.int64)

    def _one_path(self):
        """The path every blade fixture is on (``None`` without blade fixtures)."""
        kinds = (BoneKeepOut, PointFixture, BladeOrientation)
        blade = [f for f in self.fixtures if isinstance(f, kinds)]
        paths = {id(f.path): f for f in blade}
        if len(paths) > 1:
            other = list(paths.values())[1]
            raise KernelUnsupported(f"fixture {other.name!r} is on another path")
        return blade[0].path if blade else None

    def refresh(self) -> None:
        """Re-read every row (after a fixture's parameter changed, e.g. a pass floor)."""
        self._point_index, points = shared_points(self._point_fixtures)
        if len(points) != len(self.points):
            raise KernelUnsupported("a fixture changed its blade points")
        self.points[:] = points
        r = 0
        for fixture in self.fixtures:
            if isinstance(fixture, BoneKeepOut):
                modes = (BoneKeepOut.ABOVE, BoneKeepOut.SLOT, BoneKeepOut.SLOT)
                parts = zip((fixture.above, fixture.kerf, fixture.upper), modes, strict=True)
                for part, mode in parts:
                    r = self._point_rows(part, r, mode)
            elif isinstance(fixture, PointFixture):
                r = self._point_rows(fixture, r, NO_MODE)
            elif isinstance(fixture, ObstacleClearance):
                n = fixture.rows
                self.rows[r : r + n, KIND] = EXTERNAL
                self.rows[r : r + n, MODE] = NO_MODE
                self.sign[r : r + n] = 0.0
                self.const[r : r + n] = 0.0
                r += n
            else:  # BladeOrientation (checked in __init__)
                assert isinstance(fixture, BladeOrientation)
                n = fixture.rows
                self.rows[r : r + n, KIND] = ORIENTATION
                self.rows[r : r + n, MODE] = NO_MODE
                self.rows[r : r + n, DOT] = fixture.row_dots
                self.sign[r : r + n] = fixture.row_signs
                self.const[r : r + n] = fixture.row_constants
                r += n

    def _point_rows(self, fixture: PointFixture, r: int, mode: int) -> int:
        k, axis, sign, const = fixture.row_spec()
        n = len(k)
        self.rows[r : r + n, KIND] = POINT
        self.rows[r : r + n, POINT_INDEX] = self._point_index[id(fixture)][np.asarray(k)]
        self.rows[r : r + n, AXIS] = axis
        self.rows[r : r + n, MODE] = mode
        self.sign[r : r + n] = sign
        self.const[r : r + n] = const
        return r + n

    def scalars(
        self,
        gains,
        dt: float,
        curvature: float,
        row_tolerance: float,
        verify_tolerance: float,
        max_step: float,
        min_trust: float,
    ) -> np.ndarray:
        """The kernel's scalar settings (:data:`N_SCALARS`,), :data:`S_TRUST` the live trust."""
        out = np.zeros(N_SCALARS)
        out[S_POSTURE_COST2] = gains.posture_cost**2
        out[S_DAMPING] = gains.damping
        out[S_POSTURE_GAIN] = gains.posture_gain
        out[S_DT] = dt
        out[S_CURVATURE] = curvature
        out[S_ROW_TOLERANCE] = row_tolerance
        out[S_VERIFY_TOLERANCE] = verify_tolerance
        out[S_INERT] = INERT_MARGIN
        out[S_ALLOWANCE] = LINEARISATION_ALLOWANCE
        out[S_FEASIBLE] = FEASIBLE_TOLERANCE
        out[S_CLEARANCE] = self.keep_out.above.clearance if self.keep_out is not None else 0.0
        out[S_PATH] = 1.0 if self.path is not None else 0.0
        out[S_MAX_STEP] = max_step
        out[S_MIN_TRUST] = min_trust
        out[S_TRUST] = max_step
        return out
