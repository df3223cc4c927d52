"""The simulated robot program's own motion: what ``ipoData.jointPosition`` reports.

On a Sunrise controller the FRI overlay rides on a motion of the robot application (a position
hold, or a path); the interpolator position is that motion's, without the client's overlay.
``usoctl sim-robot`` holds position by default; ``--ipo-motion sine:A4:0.05rad:10s`` moves one
joint on a slow sine instead, to exercise clients that command "interpolator position + offset".
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from ..errors import ConfigError

#: The form of ``--ipo-motion``.
IPO_MOTION_FORM = "sine:A<joint>:<amplitude>rad|deg:<period>s|ms, e.g. sine:A4:0.05rad:10s"

_SPEC = re.compile(
    r"^sine:A(?P<joint>\d+):(?P<amp>[0-9.eE+-]+)(?P<amp_unit>rad|deg):"
    r"(?P<period>[0-9.eE+-]+)(?P<period_unit>s|ms)$"
)


@dataclass(frozen=True)
class SineMotion:
    """One joint of the interpolator on ``q = q_start + amplitude sin(2 pi t / period)``.

    Attributes:
        joint: Joint index (0 for A1).
        amplitude_rad: Amplitude [rad].
        period_s: Period [s].
        text: The specification it was parsed from.
    """

    joint: int
    amplitude_rad: float
    period_s: float
    text: str = ""

    def offset(self, t: float) -> float:
        """The joint's offset from its start position at time ``t`` [s] of the motion [rad]."""
        return self.amplitude_rad * math.sin(2.0 * math.pi * t / self.period_s)

    @property
    def peak_velocity(self) -> float:
        """Largest joint velocity of the motion [rad/s]."""
        return 2.0 * math.pi * self.amplitude_rad / self.period_s


def parse_ipo_motion(text: str, n_joints: int = 7) -> SineMotion:
    """Parse ``--ipo-motion`` (:data:`IPO_MOTION_FORM`).

    Args:
        text: The specification.
        n_joints: Joints of the robot.

    Raises:
        ConfigError: Not of the form, a joint outside A1..An, an amplitude or period not > 0.
    """
    m = _SPEC.match(text.strip())
    if m is None:
        raise ConfigError(f"--ipo-motion {text!r} not understood; allowed: {IPO_MOTION_FORM}")
    joint = int(m["joint"])
    if not 1 <= joint <= n_joints:
        raise ConfigError(f"--ipo-motion {text!r}: joint A{joint}; allowed: A1 to A{n_joints}")
    try:
        amp = float(m["amp"])
        period = float(m["period"])
    except ValueError:
        raise ConfigError(
            f"--ipo-motion {text!r}: amplitude or period not a number; allowed: {IPO_MOTION_FORM}"
        ) from None
    if m["amp_unit"] == "deg":
        amp = math.radians(amp)
    if m["period_unit"] == "ms":
        period *= 1e-3
    if not (math.isfinite(amp) and amp > 0.0):
        raise ConfigError(f"--ipo-motion {text!r}: amplitude must be > 0 and finite")
    if not (math.isfinite(period) and period > 0.0):
        raise ConfigError(f"--ipo-motion {text!r}: period must be > 0 s and finite")
    return SineMotion(joint - 1, amp, period, text)
