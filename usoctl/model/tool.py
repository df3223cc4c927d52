"""The osteotome: tip-in-flange transform and blade geometry, read from a tool file (TOML)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Table, load_toml
from ..resources import robot_file
from ..transforms import pose_from_rpy

#: [m] The keep-out's slot part of the blade reaches this much above the clearance plane.
IMMERSION_ALLOWANCE = 0.5e-3


@dataclass(frozen=True)
class ToolSpec:
    """The ultrasonic osteotome.

    Attributes:
        name: Human-readable name.
        tip_in_flange: (4, 4) pose of the tip frame in the flange frame [m].
        blade_length: Blade length along the tip z axis [m].
        blade_width: Width of the cutting edge along the tip x axis [m].
        blade_thickness: Thickness along the tip y axis [m].
        handpiece_length: Handpiece length along the flange z axis [m].
        handpiece_radius: Handpiece radius [m].
        handpiece_mass: Handpiece mass [kg].
        source: File the spec was read from.
    """

    name: str
    tip_in_flange: np.ndarray
    blade_length: float
    blade_width: float
    blade_thickness: float
    handpiece_length: float
    handpiece_radius: float
    handpiece_mass: float
    source: str = ""

    def edge_corners(self) -> np.ndarray:
        """The four corners of the cutting edge in the tip frame, (4, 3) [m].

        These are the lowest points of the blade when it points into the bone: the depth floor
        is applied to them, so a tilted blade cannot dip below the floor.
        """
        w, t = self.blade_width / 2, self.blade_thickness / 2
        return np.array([[-w, -t, 0.0], [w, -t, 0.0], [-w, t, 0.0], [w, t, 0.0]])

    def edge_ends(self) -> np.ndarray:
        """The two ends of the cutting edge on the blade's mid-plane, (2, 3) [m]."""
        w = self.blade_width / 2
        return np.array([[-w, 0.0, 0.0], [w, 0.0, 0.0]])

    def immersion_height(self, floor_depth: float, clearance: float, tilt: float) -> float:
        r"""Height from the edge of the blade part that may be below the clearance plane [m].

        With the edge on the floor (depth :math:`D_f`) and the blade axis tilted by at most
        :math:`\theta` from the normal, a blade point at height :math:`h` above the edge is
        at least :math:`h \cos\theta - D_f` above the surface, so everything above
        :math:`H = (D_f + c)/\cos\theta` + :data:`IMMERSION_ALLOWANCE` clears the clearance
        plane :math:`c`.

        Args:
            floor_depth: :math:`D_f` [m]. clearance: :math:`c` [m]. tilt: :math:`\theta` [rad].
        """
        return (floor_depth + clearance) / float(np.cos(tilt)) + IMMERSION_ALLOWANCE

    def blade_vertices(self, height: float | None = None) -> np.ndarray:
        """Vertices of the blade box up to ``height`` [m] from the edge, (8, 3), tip frame.

        Args:
            height: Height of the upper four vertices above the cutting edge along the blade
                [m]; ``None`` for the whole blade length (capped at it).
        """
        h = self.blade_length if height is None else min(height, self.blade_length)
        top = self.edge_corners() - np.array([0.0, 0.0, h])
        return np.vstack([self.edge_corners(), top])


def load_tool(path: str | Path | None = None) -> ToolSpec:
    """Read a tool file; ``None`` reads the shipped ``robots/osteotome.toml``.

    Raises:
        ConfigError: naming the file, key, value and what is allowed.
    """
    path = Path(path) if path is not None else robot_file("osteotome.toml")
    root = Table(load_toml(path), str(path))
    tool = root.table("tool")
    name = tool.string("name")
    tool.finish()
    tif = root.table("tip_in_flange")
    translation = tif.vector("translation_mm", 3) * 1e-3
    rpy = np.deg2rad(tif.vector("rpy_deg", 3))
    tif.finish()
    blade = root.table("blade")
    length = blade.number("length_mm", gt=0.0, le=100.0) * 1e-3
    width = blade.number("width_mm", gt=0.0, le=50.0) * 1e-3
    thickness = blade.number("thickness_mm", gt=0.0, le=10.0) * 1e-3
    blade.finish()
    hp = root.table("handpiece")
    hp_length = hp.number("length_mm", gt=0.0, le=500.0) * 1e-3
    hp_radius = hp.number("radius_mm", gt=0.0, le=100.0) * 1e-3
    hp_mass = hp.number("mass_kg", gt=0.0, le=5.0)
    hp.finish()
    root.finish()
    return ToolSpec(
        name=name,
        tip_in_flange=pose_from_rpy(translation, rpy),
        blade_length=length,
        blade_width=width,
        blade_thickness=thickness,
        handpiece_length=hp_length,
        handpiece_radius=hp_radius,
        handpiece_mass=hp_mass,
        source=str(path),
    )
