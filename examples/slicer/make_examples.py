"""Write the Slicer example files of this folder (deterministic; rerun to regenerate).

The example CT frame (LPS [mm]) is placed in the robot base so that the planned line lands on
the paper's default cut (entry (550, -50, 150) mm, end (550, 50, 150) mm, normal +z).

- ``cut.mrk.json``: the planned line (a Line markup) and a third point above the bone (a
  Fiducial markup with one point: the normal's side), in RAS like a Slicer user sees them.
- ``surface.mrk.json``: a Plane markup of the bone surface (another way to give the normal).
- ``curve.mrk.json``: a curved cut (a Curve markup, RAS): 7 control points of a 60 mm arc of
  radius 300 mm on the bone surface, from the default cut's entry (give the normal with
  ``surface.mrk.json``).
- ``fiducials.mrk.json``: six fiducials picked on the CT (LPS).
- ``digitised.csv``: the same six points touched with the tracked pointer (tracker frame, mm,
  0.1 mm noise per axis), ``label, x, y, z``.
- ``cell_calibration.toml``: a cell calibration (tracker_in_base) for the pointer's points.
- ``registration.toml`` is what ``usoctl register-image`` writes from them (see README).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


# Image (LPS) in base: the patient prone, head towards -y of the base, tilted 8 deg.
R_IMAGE = rot("z", 90.0) @ rot("x", 180.0) @ rot("y", 8.0)
ENTRY_LPS = np.array([-31.5, 142.0, -88.0])
ENTRY_BASE, END_BASE, NORMAL_BASE = (
    np.array([550.0, -50.0, 150.0]),
    np.array([550.0, 50.0, 150.0]),
    np.array([0.0, 0.0, 1.0]),
)
T_IMAGE = ENTRY_BASE - R_IMAGE @ ENTRY_LPS
TRACKER_IN_BASE = np.eye(4)
TRACKER_IN_BASE[:3, :3] = rot("z", -35.0) @ rot("x", 110.0)
TRACKER_IN_BASE[:3, 3] = [1400.0, 300.0, 900.0]


def to_image(p_base: np.ndarray) -> np.ndarray:
    return R_IMAGE.T @ (p_base - T_IMAGE)


def ras(p_lps: np.ndarray) -> list[float]:
    return [round(float(v), 6) for v in (-p_lps[0], -p_lps[1], p_lps[2])]


def lps(p: np.ndarray) -> list[float]:
    return [round(float(v), 6) for v in p]


def markup(kind: str, points: list[list[float]], system: str, name: str, **extra) -> dict:
    return {
        "type": kind,
        "name": name,
        "coordinateSystem": system,
        "coordinateUnits": "mm",
        "controlPoints": [
            {
                "id": str(i + 1),
                "label": f"{name}-{i + 1}",
                "position": p,
                "positionStatus": "defined",
            }
            for i, p in enumerate(points)
        ],
        **extra,
    }


def write(name: str, markups: list[dict]) -> None:
    (HERE / name).write_text(json.dumps({"@schema": SCHEMA, "markups": markups}, indent=1) + "\n")


def main() -> None:
    entry, end = to_image(ENTRY_BASE), to_image(END_BASE)
    above = to_image(ENTRY_BASE + 30.0 * NORMAL_BASE + [0.0, 50.0, 0.0])
    write(
        "cut.mrk.json",
        [
            markup("Line", [ras(entry), ras(end)], "RAS", "cut"),
            markup("Fiducial", [ras(above)], "RAS", "above"),
        ],
    )
    phi = np.linspace(0.0, 60.0 / 300.0, 7)
    arc = ENTRY_BASE + np.column_stack(
        [300.0 * (1.0 - np.cos(phi)), 300.0 * np.sin(phi), np.zeros_like(phi)]
    )
    write("curve.mrk.json", [markup("Curve", [ras(to_image(p)) for p in arc], "RAS", "curve")])
    mid = to_image(0.5 * (ENTRY_BASE + END_BASE))
    write(
        "surface.mrk.json",
        [markup("Plane", [lps(mid)], "LPS", "surface", normal=lps(R_IMAGE.T @ NORMAL_BASE))],
    )
    rng = np.random.default_rng(13)
    fid_base = np.array(
        [
            [520.0, -70.0, 140.0],
            [585.0, -65.0, 146.0],
            [515.0, 60.0, 138.0],
            [580.0, 72.0, 152.0],
            [548.0, 0.0, 128.0],
            [552.0, 5.0, 162.0],
        ]
    )
    write(
        "fiducials.mrk.json",
        [markup("Fiducial", [lps(to_image(p)) for p in fid_base], "LPS", "F")],
    )
    inv = np.linalg.inv(TRACKER_IN_BASE)
    rows = ["# the pointer tip in the tracker frame [mm], one row per fiducial", "label,x,y,z"]
    for i, p in enumerate(fid_base):
        q = inv[:3, :3] @ p + inv[:3, 3] + rng.normal(0.0, 0.1, 3)
        rows.append(f"F-{i + 1}," + ",".join(f"{v:.4f}" for v in q))
    (HERE / "digitised.csv").write_text("\n".join(rows) + "\n")
    matrix = ",\n    ".join(
        "[" + ", ".join(repr(float(v)) for v in r) + "]" for r in TRACKER_IN_BASE
    )
    (HERE / "cell_calibration.toml").write_text(
        "# Example cell calibration: the tracker in the robot base (translations in mm).\n"
        "[calibration]\n"
        f"tracker_in_base = [\n    {matrix},\n]\n"
    )


if __name__ == "__main__":
    main()
