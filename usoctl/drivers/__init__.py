"""Robot drivers behind one interface: simulated plants now, the KUKA FRI client later."""

from .base import RobotDriver
from .kinematic import KinematicPlant

__all__ = ["KinematicPlant", "RobotDriver"]
