"""Shared objects of the Slicer tests: a known image-to-base transform, markups and files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from usoctl.slicer.markups import markup_object, markups_document
from usoctl.slicer.registration import ImageRegistration, registration_text


def rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation about ``axis`` by ``deg`` (Rodrigues)."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def known_transform() -> np.ndarray:
    """(4, 4) an image (LPS) in base pose: a general rotation and a translation [mm]."""
    T = np.eye(4)
    T[:3, :3] = rotation([0.3, -0.5, 0.8], 137.0)
    T[:3, 3] = [412.0, -33.0, 95.0]
    return T


def to_image(T: np.ndarray, p_base) -> np.ndarray:
    """Base points (N, 3) in the image (LPS) of ``T``."""
    P = np.asarray(p_base, dtype=float).reshape(-1, 3)
    return (P - T[:3, 3]) @ T[:3, :3]


def write_registration(path: Path, T: np.ndarray) -> Path:
    path.write_text(registration_text(ImageRegistration(T)))
    return path


def write_markups(path: Path, *markups: dict) -> Path:
    path.write_text(json.dumps(markups_document(list(markups))))
    return path


def ras_markup(kind: str, points_lps: np.ndarray, name: str) -> dict:
    """A markup written in RAS (as Slicer users see it) from LPS points."""
    m = markup_object(kind, points_lps, name=name)
    m["coordinateSystem"] = "RAS"
    for cp in m["controlPoints"]:
        cp["position"] = [-cp["position"][0], -cp["position"][1], cp["position"][2]]
    return m


def arc_control_points(centre, radius_mm: float, length_mm: float, count: int) -> np.ndarray:
    """``count`` points of a circular arc in the plane z = centre z, from the point
    ``centre - radius x`` along +y, ``length_mm`` of arc long [mm] (count, 3)."""
    phi = np.linspace(0.0, length_mm / radius_mm, count)
    c = np.asarray(centre, dtype=float)
    return np.column_stack(
        [c[0] - radius_mm * np.cos(phi), c[1] + radius_mm * np.sin(phi), np.full(count, c[2])]
    )


def curve_template(path: Path) -> Path:
    """The quick test template with the lateral tolerance of a curved path (0.25 mm: bends of
    40.9 mm and more for the shipped blade)."""
    from scenes import write_short_constraint_set

    write_short_constraint_set(path)
    text = path.read_text().replace("lateral_mm = 0.05", "lateral_mm = 0.25")
    path.write_text(text)
    return path
