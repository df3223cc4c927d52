"""Cell calibration (paper section 3): hand-eye (AX=YB), pivot, tip and entry registration.

Submodules:
    calibration_file: the cell calibration file (TOML, mm): :func:`load_cell_calibration`.
    io: reading pose rows from CSV files.
    handeye: robot-world hand-eye calibration (Shah 2013 closed form + robust SE(3) refinement).
    pivot: pivot calibration (Yaniv 2015 algebraic one-step + sphere-fit cross-check).
    tip: tip-in-flange calibration with an optical digitizer.
    register: digitised entry point -> constraint set in the robot base frame.
    setup: the calibration setup file and the tracker's measurement volume.
    poses: hand-eye pose planning (joint limits, volume, facing, collisions, expected error).
    capture: driving through planned poses and recording robot and tracker; the simulated cell.
    tracker_sources: NDI (scikit-surgerynditracker) and OpenIGTLink marker sources.
    verify: target registration error of held-out poses and pointer divots.
    compliance: joint compliance from tip loads (MAP fit with a prior at the nominal one).
    compliance_routine: the identification routine behind the ``IdentificationRig`` protocol.
    (the ``usoctl calibrate`` and ``usoctl register`` commands are in :mod:`usoctl.cli.calibrate`)
"""

from __future__ import annotations

from .calibration_file import CellCalibration, load_cell_calibration, save_cell_calibration

__all__ = ["CellCalibration", "load_cell_calibration", "save_cell_calibration"]
