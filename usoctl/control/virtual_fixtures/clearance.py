r"""Obstacle clearance: the whole arm, the flange and the handpiece keep clear of an obstacle.

One fixture per obstacle (the patient's body, the table, a declared box or mesh); one row per
robot body (:mod:`usoctl.model.collision`: capsules of links 1 to 7, the flange and the
handpiece; the fixed base is checked once before motion, not here). Its margins are the
clearances beyond the obstacle's safety distance :math:`d_s`,

.. math:: m_b(q) = d_b(q) - d_s \ge 0,

with :math:`d_b` the signed distance of body :math:`b` to the obstacle (``coal``). Its QP rows
are the **velocity damper** (Faverjon & Tournassoud 1987; Kanoun et al. 2011; mink's
``CollisionAvoidanceLimit``, mc_rtc's collision constraints) for every body closer than the
influence distance :math:`d_i`:

.. math::

    \dot d_b \ge -\xi\,\frac{d_b - d_s}{d_i - d_s}
    \quad\Longrightarrow\quad
    -\frac{\nabla d_b}{\rho}\,\Delta q \le d_b - d_s, \qquad
    \rho = \frac{\xi\,\Delta t}{d_i - d_s} \in (0, 1],

(:math:`\xi` [m/s] the approach speed allowed at the influence distance, :math:`\Delta t` the
tick): the body approaches no faster than :math:`\xi` at :math:`d_i`, linearly slower closer in,
and not at all at :math:`d_s`. The linear prediction of the next margin is then at least
:math:`(1 - \rho)(d_b - d_s) \ge 0`. A body farther than :math:`d_i` gets an inert row (zero
gradient). The row's "gradient" :math:`\nabla d_b / \rho` is the damper's, not the margin's (the
margins themselves are the true clearances, which the controller verifies).

**Verification.** :math:`d_b` is the minimum over the body's points, so it has kinks (two witness
points trading places: a capsule over a table, level) where the linearisation of the current
witness does not bound the others. The fixture therefore has no finite Taylor bound
(:meth:`ObstacleClearance.second_derivative_bound` is infinite): every step of a controller with
an obstacle is checked nonlinearly, :math:`d_b(q + \Delta q) - d_s \ge -\delta_v` for every body
(within the influence distance or not), and shortened or held otherwise; the supervisor checks
the same margins before the command leaves.

**Far pairs.** The source's broad phase (:mod:`usoctl.model.collision`) computes a body's
distance exactly when it is within ``exact_within`` (at least the influence distance) of the
margin, and otherwise gives a proven lower bound beyond it: such a row is inert (as it would be
with the exact distance) and its margin, larger than the influence distance, is a true lower
bound of the clearance at every state asked for, the trial states of the nonlinear check
included. Each obstacle's least clearance is exact (the fixture's minimum, logged and reported).

The fixture imports no kinematics library: the distances and their gradients come from a
:class:`ClearanceSource` (the model's :class:`~usoctl.model.collision.CollisionScene`) given at
construction, evaluated at the state's joints ``state.q``.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from ...errors import ConfigError
from ...model.blade import BladeState
from .base import Fixture


class ClearanceSource(Protocol):
    """Distances of the robot's bodies to the obstacles
    (:class:`~usoctl.model.collision.CollisionScene`)."""

    body_names: tuple[str, ...]
    obstacle_names: tuple[str, ...]
    margins: np.ndarray
    #: [m] Beyond the margin, distances exact below this (lower bounds beyond it).
    exact_within: float
    #: (obstacles,) the least distance to each obstacle at the last ``update`` [m] (exact).
    least: np.ndarray

    def update(self, q: np.ndarray) -> np.ndarray:
        """(obstacles, bodies) signed distances [m] at ``q`` [rad]."""
        ...

    def gradients(
        self, q: np.ndarray, obstacle: int, out: np.ndarray, bodies: np.ndarray | None = None
    ) -> np.ndarray:
        """(bodies, n) gradients of the distances to ``obstacle`` [m/rad] into ``out`` (of the
        ``bodies`` rows, a bool mask; ``None``: all)."""
        ...

    def inside_mesh(self, q: np.ndarray) -> tuple[int, int] | None:
        """A (mesh obstacle, body) pair with the body inside the closed mesh at ``q``."""
        ...

    def base_intrusion(self) -> tuple[int, float] | None:
        """The obstacle whose margin the fixed base is inside and its clearance [m]."""
        ...


class ObstacleClearance(Fixture):
    """Every robot body at least the obstacle's safety distance from it (module docstring).

    Args:
        scene: The distances (bodies and obstacles).
        obstacle: Index of the obstacle in ``scene``.
        influence: :math:`d_i - d_s` [m], > 0.
        approach_speed: :math:`\\xi` [m/s], > 0.
        dt: The control tick :math:`\\Delta t` [s], > 0; :math:`\\rho` must be <= 1.

    Raises:
        ConfigError: a non-positive value, :math:`\\rho > 1` (the damper would allow a body
            past the margin within one tick), or a source exact over less than the influence
            distance (a damper row would see a bound, not the distance).
    """

    unit = "m"
    #: Armed from the program's first tick to its last.
    armed_from_start = True

    def __init__(
        self,
        scene: ClearanceSource,
        obstacle: int,
        influence: float,
        approach_speed: float,
        dt: float,
    ):
        if not (influence > 0.0 and approach_speed > 0.0 and dt > 0.0):
            raise ConfigError(
                f"obstacle clearance: influence {influence!r} m, approach speed "
                f"{approach_speed!r} m/s and tick {dt!r} s must all be > 0"
            )
        ratio = approach_speed * dt / influence
        if ratio > 1.0:
            raise ConfigError(
                f"obstacle clearance: approach speed {approach_speed * 1e3:g} mm/s over a "
                f"{dt * 1e3:g} ms tick passes the influence distance {influence * 1e3:g} mm in "
                "less than one tick; allowed: approach_speed * tick <= influence"
            )
        if scene.exact_within < influence:
            raise ConfigError(
                f"obstacle clearance: the distances are exact within {scene.exact_within * 1e3:g}"
                f" mm of the margin, less than the influence distance {influence * 1e3:g} mm; "
                "allowed: exact_within >= influence"
            )
        self.scene = scene
        self.obstacle = int(obstacle)
        self.obstacle_name = scene.obstacle_names[self.obstacle]
        self.name = f"clearance_{self.obstacle_name}"
        self.body_names = scene.body_names
        self.rows = len(scene.body_names)
        self.safety_distance = float(scene.margins[self.obstacle])
        self.influence = float(influence)
        self._far = self.safety_distance + self.influence  # [m] d_i
        self.ratio = float(ratio)
        self._margins = np.zeros(self.rows)
        self._near = np.zeros(self.rows, dtype=bool)
        self._row_scale = np.zeros(self.rows)

    def second_derivative_bound(self, reach: float) -> float:
        """Infinite: every step is checked nonlinearly (module docstring)."""
        return math.inf

    def margins(self, state: BladeState) -> np.ndarray:
        """Clearances :math:`d_b - d_s` (bodies,) [m] at ``state.q``."""
        distances = self.scene.update(state.q)[self.obstacle]
        return np.subtract(distances, self.safety_distance, out=self._margins)

    def evaluate(self, state: BladeState, margins: np.ndarray, gradient: np.ndarray) -> None:
        """Clearances and the damper rows' gradients :math:`\\nabla d_b / \\rho` (zero beyond
        the influence distance)."""
        distances = self.scene.update(state.q)
        np.subtract(distances[self.obstacle], self.safety_distance, out=margins)
        if self.scene.least[self.obstacle] >= self._far:  # every row inert
            gradient[:] = 0.0
            return
        near = np.less(margins, self.influence, out=self._near)
        self.scene.gradients(state.q, self.obstacle, gradient, near)
        # 1 / rho within the influence distance, 0 beyond (an inert row)
        np.multiply(near, 1.0 / self.ratio, out=self._row_scale)
        gradient *= self._row_scale[:, None]

    def closest(self, state: BladeState) -> tuple[str, float]:
        """The body nearest the obstacle and its clearance :math:`d_b - d_s` [m]."""
        m = self.margins(state)
        b = int(np.argmin(m))
        return self.body_names[b], float(m[b])

    def intrusion(self, state: BladeState) -> tuple[str, str]:
        """The body nearest the obstacle and, in words, how far it is inside the margin
        (``"1.37 mm inside the 5 mm margin of obstacle 'holder'"``), for a fault's message."""
        body, clearance = self.closest(state)
        return body, (
            f"{-clearance * 1e3:.4g} mm inside the {self.safety_distance * 1e3:g} mm margin of "
            f"obstacle {self.obstacle_name!r}"
        )
