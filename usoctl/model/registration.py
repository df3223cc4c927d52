"""The image registration file: where the image (CT, LPS [mm]) lies in the robot base.

Written by ``usoctl register-image`` (:mod:`usoctl.slicer.registration`, which fits it);
read by the planning from markups and by a constraint set's image-frame obstacles
(:mod:`usoctl.plan`). Format (TOML, mm)::

    [registration]
    created = "2026-12-16T19:00:00Z"         # optional
    image_in_base = [[...], ...]             # 4x4: p_base = image_in_base @ [p_lps, 1]
    image_coordinate_system = "LPS"
    [registration.residuals]                 # optional numbers (fre_rms_mm, ...)
    [registration.inputs]                    # optional file name -> "sha256:..."
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import Table, load_toml, provenance, rigid_matrix


def apply(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Points (N, 3) mapped by a (4, 4) transform."""
    return P @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class ImageRegistration:
    """A registration file.

    Attributes:
        image_in_base: (4, 4) pose of the image (LPS) frame in the base [mm].
        source: File it was read from.
        created: ISO 8601 time or ``None``.
        residuals: Named residuals [unit in the name].
        inputs: Input file name -> ``"sha256:..."``.
    """

    image_in_base: np.ndarray
    source: str = ""
    created: str | None = None
    residuals: dict[str, float] = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)

    def base_in_image(self) -> np.ndarray:
        """(4, 4) inverse of :attr:`image_in_base` [mm]."""
        T = self.image_in_base
        inv = np.eye(4)
        inv[:3, :3] = T[:3, :3].T
        inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
        return inv

    def to_base(self, P_lps: np.ndarray) -> np.ndarray:
        """Image points (N, 3) LPS [mm] in the base frame [mm]."""
        return apply(self.image_in_base, np.asarray(P_lps, dtype=float).reshape(-1, 3))

    def to_image(self, P_base: np.ndarray) -> np.ndarray:
        """Base points (N, 3) [mm] in the image frame, LPS [mm]."""
        return apply(self.base_in_image(), np.asarray(P_base, dtype=float).reshape(-1, 3))


def load_registration(path: str | Path) -> ImageRegistration:
    """Read a registration file (module docstring).

    Raises:
        ConfigError: naming the file, the key, the value and what is allowed.
    """
    path = Path(path)
    root = Table(load_toml(path), str(path))
    reg = root.table("registration")
    created = reg.string("created") if reg.has("created") else None
    reg.allow("created")
    reg.string("image_coordinate_system", choices=("LPS",))
    T = rigid_matrix(reg, "image_in_base")
    residuals, inputs = provenance(reg)
    reg.finish()
    root.finish()
    return ImageRegistration(T, str(path), created, residuals, inputs)
