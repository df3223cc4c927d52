"""usoctl: control software of an autonomous robotic ultrasonic osteotomy cell.

A KUKA LBR Med 14 holds an ultrasonic osteotome; usoctl cuts a planned osteotomy in passes
(insert, cut, retract) while hard virtual fixtures keep the blade on the planned line and above
the depth floor.
"""

from .errors import UsoctlError

__version__ = "0.1.0"
__all__ = ["UsoctlError", "__version__"]
