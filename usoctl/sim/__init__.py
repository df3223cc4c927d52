"""Simulation: the simulated KUKA controller speaking FRI and the realistic bench cell.

- :mod:`.fri_controller`: the simulated Sunrise controller (``usoctl sim-robot``): FRI session
  states, quality judgement on a wall or virtual clock, fault injection.
- :mod:`.fri_process`: that controller in a subprocess (tests, benchmarks).
- :mod:`.bench_cell`: the bench cell files (``robots/bench_cell_*.toml``), one documented
  parameter set per cell;
- :mod:`.elastic_plant`: a :class:`~usoctl.drivers.base.RobotDriver` on MuJoCo with elastic
  joints (motor-side servo + joint spring), command delay/jitter and the cutting force;
- :mod:`.cutting_force`: the force of the phantom on the blade;
- :mod:`.tracker`: the optical tracker (rate, latency, noise, bias, dropouts, calibration).
- :mod:`.identification_rig`: the elastic plant + tracker as the compliance identification
  rig (``usoctl identify``).
"""

from .bench_cell import BenchCell, load_bench_cell, resolve_bench_cell
from .cutting_force import CuttingForce
from .tracker import OnlineTracker, Tracker

__all__ = [
    "BenchCell",
    "CuttingForce",
    "OnlineTracker",
    "Tracker",
    "load_bench_cell",
    "resolve_bench_cell",
]
