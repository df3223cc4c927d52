"""Robot drivers behind one interface (:class:`~.base.RobotDriver`).

- :mod:`.kinematic`: the ideal plant (measured = commanded).
- :mod:`.mujoco_plant`: the LBR Med 14 in MuJoCo with per-joint position servos.
- :mod:`.fri`: the KUKA Fast Robot Interface client (our own codec), for a real controller or
  ``usoctl sim-robot``.
"""

from .base import RobotDriver
from .kinematic import KinematicPlant

__all__ = ["KinematicPlant", "RobotDriver"]
