"""The controller's fixtures as flat tables for the compiled tick (made once, refreshed on change).

Every row of the controller (in its row order) is one entry of :attr:`KernelLayout.rows`:

- a *point* row :math:`m = s\\, a^T (p_k - o) + c` (:mod:`..virtual_fixtures.points`): the
  blade point :math:`k`, the plan axis :math:`a`, the sign and the constant;
- an *orientation* row :math:`m = s\\, u^T b + c` (:class:`~..virtual_fixtures.BladeOrientation`):
  which of the four dot products of the plan's x, z with the blade's y, z axes;
- for the bone keep-out's rows also the *mode* they belong to (above / slot): the rows of the
  mode not chosen are inert, exactly as :class:`~..virtual_fixtures.BoneKeepOut` makes them.

The fixtures along a path (:class:`~..virtual_fixtures.PathKeepOut`, ``PathTube``,
``LocalFloor``, ``PathOrientation``: a line is a path too) have the same rows with the plan
coordinates replaced by the path coordinates of each point (arc length, lateral offset, height
above the local surface) and the orientation's plan axes by the tip's local frame: with
``path=True`` (the controller's compiled tick) they are laid out like the planar ones, their
coordinates and gradients coming each tick from the path's compiled query
(:class:`~.tick.CompiledTick`). The obstacle clearance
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
    PathKeepOut,
    PathOrientation,
)
from ..virtual_fixtures.base import LINEARISATION_ALLOWANCE
from ..virtual_fixtures.keep_out import FEASIBLE_TOLERANCE, INERT_MARGIN
from ..virtual_fixtures.path_points import PathPointFixture
from ..virtual_fixtures.points import PointFixture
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


class KernelLayout:
    """Tables of the controller's fixtures (and its posture, weights, limits) for the kernels.

    Everything is packed in two flat arrays, :attr:`tf` (float) and :attr:`ti` (int64), in the
    order :func:`.kernels.tables` reads them (a few kernel arguments instead of dozens: a
    compiled call's cost grows with its argument count); the attributes below are views.

    Args:
        fixtures: The controller's fixtures, in its row order.
        posture: (n,) posture target [rad]. weights: (6,) task weights.
        lower, upper, v_max: (n,) joint limits with margin [rad], velocity limits [rad/s].
        path: Whether fixtures along a path may be laid out (their coordinates then come from
            the path's query each tick, :class:`~.tick.CompiledTick`).

    Raises:
        KernelUnsupported: a fixture type the kernel does not know, point fixtures on more
            than one plan frame or path, planar and path fixtures together, or more than one
            keep-out.

    Attributes:
        rows: (R, 5) int64 per row: kind, point index, plan axis, keep-out mode tag, dot index.
        sign, const: (R,) float per row (point and orientation rows alike).
        points: (K, 3) blade points of all point rows, in the tip frame [m].
        frame: (4, 4) the plan frame of the point rows [m].
        target_points: (V,) int64 indices in :attr:`points` of the keep-out's whole-blade
            vertices (its mode choice tests the target pose with them).
        keep_out: The :class:`BoneKeepOut` (or :class:`PathKeepOut`) among the fixtures, or
            ``None``.
        path: The :class:`~usoctl.geometry.path.SurfacePath` of the fixtures along a path, or
            ``None`` (planar fixtures).
    """

    def __init__(
        self,
        fixtures: Sequence[Fixture],
        posture: np.ndarray,
        weights: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        v_max: np.ndarray,
        path: bool = False,
    ):
        self.fixtures = list(fixtures)
        if not self.fixtures:
            raise KernelUnsupported("no fixtures (the reference tick runs a controller without)")
        point_fixtures: list[PointFixture | PathPointFixture] = []
        keep_outs = [f for f in self.fixtures if isinstance(f, (BoneKeepOut, PathKeepOut))]
        if len(keep_outs) > 1:
            raise KernelUnsupported("more than one bone keep-out")
        self.keep_out = keep_outs[0] if keep_outs else None
        kinds = (PathKeepOut, PathPointFixture, PathOrientation)
        for f in self.fixtures:
            if isinstance(f, kinds) and not path:
                raise KernelUnsupported(f"fixture {f.name!r} ({type(f).__name__}) is not compiled")
            if isinstance(f, (BoneKeepOut, PathKeepOut)):
                point_fixtures += [f.above, f.kerf, f.upper]
            elif isinstance(f, (PointFixture, PathPointFixture)):
                point_fixtures.append(f)
            elif isinstance(f, ObstacleClearance):
                pass  # external rows, filled by the caller (kernels.EXTERNAL)
            elif type(f) is not BladeOrientation and not isinstance(f, kinds):
                raise KernelUnsupported(f"fixture {f.name!r} ({type(f).__name__}) is not compiled")
        on_path = [f for f in self.fixtures if isinstance(f, kinds)]
        self.path = on_path[0].path if on_path else None
        if on_path:
            self._check_one_path(on_path)
            frame = np.eye(4)  # unused: every row reads the path's query
        else:
            frame = self._one_plan_frame(point_fixtures)
        self.frame = frame.copy()
        self._point_fixtures = point_fixtures
        for f in point_fixtures:  # a parameter change (a pass floor) reaches these tables too
            if not hasattr(f, "_compiled_in"):
                f._compiled_in = []
            f._compiled_in.append(self)  # type: ignore[arg-type]  # both have refresh()
        n_rows = sum(f.rows for f in self.fixtures)
        n_points = sum(len(f.points) for f in point_fixtures)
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
            offset = self._point_offset[id(self.keep_out.above)]
            self.target_points[:] = offset + np.arange(n_target)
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

    def _check_one_path(self, on_path: Sequence[Fixture]) -> None:
        """Every blade fixture on the same path, none planar."""
        blade = [f for f in self.fixtures if not isinstance(f, ObstacleClearance)]
        if len(on_path) != len(blade):
            planar = next(f for f in blade if f not in on_path)
            raise KernelUnsupported(f"fixture {planar.name!r} is planar beside path fixtures")
        for f in on_path:
            if getattr(f, "path", None) is not self.path:
                raise KernelUnsupported(f"fixture {f.name!r} is on another path")

    def _one_plan_frame(self, point_fixtures: list) -> np.ndarray:
        """The plan frame all planar fixtures share (orientation fixtures included)."""
        frame = np.asarray(point_fixtures[0].plan_frame if point_fixtures else np.eye(4), float)
        if any(not np.array_equal(f.plan_frame, frame) for f in point_fixtures[1:]):
            raise KernelUnsupported("point fixtures on more than one plan frame")
        for f in self.fixtures:
            if isinstance(f, BladeOrientation):
                if not point_fixtures:
                    frame = np.eye(4)
                    frame[:3, 0], frame[:3, 2] = f.x, f.z
                    frame[:3, 1] = np.cross(f.z, f.x)
                if not (np.array_equal(f.x, frame[:3, 0]) and np.array_equal(f.z, frame[:3, 2])):
                    raise KernelUnsupported("orientation fixture on another plan frame")
        return frame

    def refresh(self) -> None:
        """Re-read every row (after a fixture's parameter changed, e.g. a pass floor)."""
        self._point_offset: dict[int, int] = {}
        offset = 0
        for f in self._point_fixtures:
            if offset + len(f.points) > len(self.points):
                raise KernelUnsupported(f"fixture {f.name!r} changed its number of points")
            self._point_offset[id(f)] = offset
            self.points[offset : offset + len(f.points)] = f.points
            offset += len(f.points)
        r = 0
        for fixture in self.fixtures:
            if isinstance(fixture, (BoneKeepOut, PathKeepOut)):
                modes = (BoneKeepOut.ABOVE, BoneKeepOut.SLOT, BoneKeepOut.SLOT)
                parts = zip((fixture.above, fixture.kerf, fixture.upper), modes, strict=True)
                for part, mode in parts:
                    r = self._point_rows(part, r, mode)
            elif isinstance(fixture, (PointFixture, PathPointFixture)):
                r = self._point_rows(fixture, r, NO_MODE)
            elif isinstance(fixture, ObstacleClearance):
                n = fixture.rows
                self.rows[r : r + n, KIND] = EXTERNAL
                self.rows[r : r + n, MODE] = NO_MODE
                self.sign[r : r + n] = 0.0
                self.const[r : r + n] = 0.0
                r += n
            else:  # BladeOrientation or PathOrientation (checked in __init__)
                assert isinstance(fixture, (BladeOrientation, PathOrientation))
                n = fixture.rows
                self.rows[r : r + n, KIND] = ORIENTATION
                self.rows[r : r + n, MODE] = NO_MODE
                self.rows[r : r + n, DOT] = fixture.row_dots
                self.sign[r : r + n] = fixture.row_signs
                self.const[r : r + n] = fixture.row_constants
                r += n

    def _point_rows(self, fixture: PointFixture | PathPointFixture, r: int, mode: int) -> int:
        k, axis, sign, const = fixture.row_spec()
        n = len(k)
        self.rows[r : r + n, KIND] = POINT
        self.rows[r : r + n, POINT_INDEX] = np.asarray(k) + self._point_offset[id(fixture)]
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
