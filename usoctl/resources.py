"""Locate the data shipped with usoctl (robot models, tool files, constraint sets).

The folders ``robots/`` and ``constraints/`` at the top of the repository are installed as the
packages ``usoctl.robots`` and ``usoctl.constraints``; they are read with
:mod:`importlib.resources` so that a plain (non-editable) ``pip install .`` finds them.
"""

from __future__ import annotations

import contextlib
import importlib.resources
from pathlib import Path

from .errors import ModelError

_REPO_ROOT = Path(__file__).resolve().parent.parent


def _data_dir(package: str, folder: str) -> Path:
    with contextlib.suppress(ModuleNotFoundError):
        files = importlib.resources.files(package)
        path = Path(str(files))
        if path.is_dir():
            return path
    # Running from a source checkout without installing: the folder next to the package.
    path = _REPO_ROOT / folder
    if path.is_dir():
        return path
    raise ModelError(f"cannot find the data folder {folder!r} (package {package!r})")


def robots_dir() -> Path:
    """Folder with the robot models (URDF, MJCF) and tool/cell files."""
    return _data_dir("usoctl.robots", "robots")


def constraints_dir() -> Path:
    """Folder with the shipped constraint sets."""
    return _data_dir("usoctl.constraints", "constraints")


def robot_file(name: str) -> Path:
    """Path of a file in :func:`robots_dir`, with a clear error when it is missing."""
    path = robots_dir() / name
    if not path.is_file():
        available = sorted(p.name for p in robots_dir().iterdir() if p.is_file())
        raise ModelError(f"robot data file {name!r} not found; available: {available}")
    return path


def default_constraint_set() -> Path:
    """The default constraint set, mirroring the paper's task."""
    return constraints_dir() / "sacral_transverse.toml"
