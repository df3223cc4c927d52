"""The calibration setup file and the tracker's measurement volume (strict TOML, mm, deg).

The setup (shipped: ``robots/calibration_setup.toml``) says where the tracker stands and where
the marker sits on the flange (nominal: the calibration finds the true ones), how poses are
planned (:mod:`.poses`) and captured (:mod:`.capture`), the acceptance threshold of
:mod:`.verify` and the simulated cell. The volume file (shipped:
``robots/tracker_volume_polaris.toml``) is a pyramid in the tracker's frame (+z the line of
sight, +x right, +y down). Both files are documented line by line where they ship.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Table, load_toml
from ..errors import ConfigError
from ..resources import robot_file
from .calibration_file import check_rigid

DEFAULT_SETUP = "calibration_setup.toml"
DEFAULT_VOLUME = "tracker_volume_polaris.toml"


@dataclass(frozen=True)
class TrackerVolume:
    """A pyramid (frustum) of the tracker's measurement volume, tracker frame [mm].

    Attributes:
        near_mm, far_mm: Distances of the near and far planes along +z [mm].
        near_half: (2,) half-width (x) and half-height (y) at the near plane [mm].
        far_half: (2,) the same at the far plane [mm].
        margin_mm: Distance kept from every face [mm].
        source: File it was read from.
    """

    near_mm: float
    far_mm: float
    near_half: np.ndarray
    far_half: np.ndarray
    margin_mm: float
    source: str = ""

    def depth_margin(self, p: np.ndarray) -> np.ndarray:
        """(N,) smallest distance [mm] of points (N, 3) (tracker frame) inside the volume's
        faces less the margin (along z; across x and y at the point's depth): >= 0 inside."""
        p = np.atleast_2d(np.asarray(p, dtype=float))
        z = p[:, 2]
        s = np.clip((z - self.near_mm) / (self.far_mm - self.near_mm), 0.0, 1.0)
        half = (1.0 - s)[:, None] * self.near_half + s[:, None] * self.far_half
        d = np.column_stack(
            [
                z - self.near_mm,
                self.far_mm - z,
                half[:, 0] - np.abs(p[:, 0]),
                half[:, 1] - np.abs(p[:, 1]),
            ]
        )
        return np.min(d, axis=1) - self.margin_mm

    def contains(self, p: np.ndarray) -> np.ndarray:
        """(N,) whether points (N, 3) [mm] (tracker frame) are inside, margin kept."""
        return self.depth_margin(p) >= 0.0


@dataclass(frozen=True)
class SimulationSpec:
    """The simulated cell of ``[simulation]`` (see the shipped setup file)."""

    seed: int
    tracker_offset_mm: float
    tracker_offset_deg: float
    marker_offset_mm: float
    marker_offset_deg: float
    tracker_noise_mm: float
    tracker_noise_deg: float
    robot_noise_mm: float
    robot_noise_deg: float
    jitter_mm: float
    jitter_deg: float
    rate_hz: float
    hidden_poses: tuple[int, ...]


@dataclass(frozen=True)
class CalibrationSetup:
    """The calibration setup (see the module doc and the shipped file).

    Attributes:
        volume: The tracker's measurement volume.
        tracker_in_base: (4, 4) nominal tracker pose in the base [mm].
        marker_in_flange: (4, 4) nominal marker pose in the flange [mm].
        facing_limit_deg: Largest angle of the marker's +z from the direction to the camera.
        home: (7,) centre of the sampled configurations [rad].
        spread: Half-range of the sampled configurations about ``home`` [rad].
        joint_margin: Margin kept from the joint limits [rad].
        candidates: Number of sampled configurations.
        table_z_mm, clearance_mm, self_clearance_mm: The collision check [mm].
        speed_share: Share of the joint velocity limits for the moves, in (0, 1].
        acceleration: Joint acceleration limit [rad/s^2]; jerk: jerk limit [rad/s^3].
        samples, still_mm, still_timeout_s: The still-marker test.
        tre_mm: Acceptance threshold of verify [mm].
        simulation: The simulated cell.
        source: File it was read from.
    """

    volume: TrackerVolume
    tracker_in_base: np.ndarray
    marker_in_flange: np.ndarray
    facing_limit_deg: float
    home: np.ndarray
    spread: float
    joint_margin: float
    candidates: int
    table_z_mm: float
    clearance_mm: float
    self_clearance_mm: float
    speed_share: float
    acceleration: float
    jerk: float
    samples: int
    still_mm: float
    still_timeout_s: float
    tre_mm: float
    simulation: SimulationSpec
    source: str = ""


def _file(base: Path, name: str) -> Path:
    path = Path(name)
    if not path.is_absolute() and (base / path).is_file():
        return base / path
    if not path.is_absolute() and not (base / path).exists() and path.name == name:
        return robot_file(name)
    return path if path.is_absolute() else base / path


def load_volume(path: str | Path | None = None) -> TrackerVolume:
    """Read a volume file; ``None`` reads the shipped Polaris-class pyramid.

    Raises:
        ConfigError: a missing, unknown or out-of-range key (naming the file and key).
    """
    path = Path(path) if path is not None else robot_file(DEFAULT_VOLUME)
    root = Table(load_toml(path), str(path))
    v = root.table("volume")
    v.string("shape", choices=("pyramid",))
    near = v.number("near_mm", gt=0.0, le=1e4)
    far = v.number("far_mm", gt=near, le=1e4)
    nh = np.array([v.number("near_half_width_mm", gt=0.0), v.number("near_half_height_mm", gt=0.0)])
    fh = np.array([v.number("far_half_width_mm", gt=0.0), v.number("far_half_height_mm", gt=0.0)])
    margin = v.number("margin_mm", 0.0, ge=0.0, le=1000.0)
    v.finish()
    root.finish()
    return TrackerVolume(near, far, nh, fh, margin, str(path))


def look_at(position_mm: np.ndarray, target_mm: np.ndarray) -> np.ndarray:
    """(4, 4) camera pose [mm]: +z from ``position_mm`` to ``target_mm``, +x horizontal.

    Raises:
        ConfigError: the line of sight is vertical or of zero length.
    """
    z = np.asarray(target_mm, float) - np.asarray(position_mm, float)
    n = np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if n < 1e-6 or np.linalg.norm(x) < 1e-6 * n:
        raise ConfigError(
            f"tracker: the line of sight from {position_mm.tolist()} to {target_mm.tolist()} mm "
            "is of zero length or vertical; allowed: a camera that looks at the cell from aside"
        )
    z /= n
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = position_mm
    return T


def _simulation(s: Table) -> SimulationSpec:
    def noise(key: str, limit: float) -> float:
        return s.number(key, ge=0.0, le=limit)

    hidden = s.value("hidden_poses") if s.has("hidden_poses") else []
    if not isinstance(hidden, list) or any(
        isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in hidden
    ):
        raise s.error("hidden_poses", f"expected a list of pose numbers >= 1, got {hidden!r}")
    spec = SimulationSpec(
        seed=int(s.number("seed", ge=0.0, le=2**32)),
        tracker_offset_mm=noise("tracker_offset_mm", 500.0),
        tracker_offset_deg=noise("tracker_offset_deg", 45.0),
        marker_offset_mm=noise("marker_offset_mm", 100.0),
        marker_offset_deg=noise("marker_offset_deg", 45.0),
        tracker_noise_mm=noise("tracker_noise_mm", 10.0),
        tracker_noise_deg=noise("tracker_noise_deg", 10.0),
        robot_noise_mm=noise("robot_noise_mm", 10.0),
        robot_noise_deg=noise("robot_noise_deg", 10.0),
        jitter_mm=noise("jitter_mm", 10.0),
        jitter_deg=noise("jitter_deg", 10.0),
        rate_hz=s.number("rate_hz", gt=0.0, le=1000.0),
        hidden_poses=tuple(int(h) for h in hidden),
    )
    s.allow("hidden_poses")
    s.finish()
    return spec


def load_setup(
    path: str | Path | None = None, volume: str | Path | None = None
) -> CalibrationSetup:
    """Read a calibration setup; ``None`` reads the shipped one.

    Args:
        path: The setup file.
        volume: A volume file that replaces the one the setup names.

    Raises:
        ConfigError: a missing, unknown or out-of-range key (naming the file and key).
    """
    path = Path(path) if path is not None else robot_file(DEFAULT_SETUP)
    root = Table(load_toml(path), str(path))
    tr = root.table("tracker")
    vol = load_volume(volume if volume is not None else _file(path.parent, tr.string("volume")))
    if volume is not None:
        tr.allow("volume")
    position, target = tr.vector("position_mm", 3), tr.vector("target_mm", 3)
    tracker_in_base = look_at(position, target)
    tr.finish()
    mk = root.table("marker")
    try:
        marker = check_rigid(mk.value("in_flange"), f"{path}: marker.in_flange")
    except ValueError as e:
        raise mk.error("in_flange", str(e)) from e
    facing = mk.number("facing_limit_deg", gt=0.0, le=90.0)
    mk.finish()
    pl = root.table("planner")
    home = np.deg2rad(pl.vector("home_deg", 7))
    spread = np.deg2rad(pl.number("spread_deg", gt=0.0, le=180.0))
    margin = np.deg2rad(pl.number("joint_margin_deg", ge=0.0, le=30.0))
    candidates = int(pl.number("candidates", ge=50.0, le=1e6))
    table_z = pl.number("table_z_mm", ge=-2000.0, le=2000.0)
    clearance = pl.number("clearance_mm", ge=0.0, le=1000.0)
    self_clearance = pl.number("self_clearance_mm", ge=0.0, le=1000.0)
    pl.finish()
    cp = root.table("capture")
    speed = cp.number("speed_share", gt=0.0, le=1.0)
    acc = np.deg2rad(cp.number("acceleration_deg_s2", gt=0.0, le=1000.0))
    jerk = np.deg2rad(cp.number("jerk_deg_s3", gt=0.0, le=1e5))
    samples = int(cp.number("samples", ge=1.0, le=1000.0))
    still = cp.number("still_mm", gt=0.0, le=10.0)
    timeout = cp.number("still_timeout_s", gt=0.0, le=600.0)
    cp.finish()
    ac = root.table("acceptance")
    tre = ac.number("tre_mm", gt=0.0, le=100.0)
    ac.finish()
    sim = _simulation(root.table("simulation"))
    root.finish()
    return CalibrationSetup(
        vol, tracker_in_base, marker, facing, home, spread, margin, candidates, table_z,
        clearance, self_clearance, speed, acc, jerk, samples, still, timeout, tre, sim, str(path),
    )  # fmt: skip
