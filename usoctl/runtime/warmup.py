"""Compile (or load from numba's cache) every kernel of the tick once, before real work.

The compiled tick (:mod:`usoctl.control.compiled`) and the supervisor's guard kernels
(:mod:`usoctl.safety.guard_kernels`) are compiled on their first call and cached on disk. A
first call in several processes at once (test workers, a run started in a subprocess) compiles
them in each; :func:`compile_kernels` in one process first makes the others load the cache
(about a second).
"""

from __future__ import annotations

import time

import numpy as np

from ..motion import Phase
from ..plan import load_plan
from ..safety.supervisor import Supervisor
from .cut import build_cut, make_driver


def compile_kernels(ticks: int = 3000) -> float:
    """Run the default cut's first ``ticks`` ticks through the compiled tick and the
    supervisor's checks on the kinematic model; returns the time it took [s]."""
    started = time.perf_counter()
    setup = build_cut(load_plan())
    ctrl, robot, program = setup.controller, setup.robot, setup.program
    supervisor = Supervisor(robot, ctrl.limits, ctrl.fixtures, ctrl.dt)
    driver = make_driver("kinematic", setup)
    q_meas = driver.start(setup.cell.home.copy())
    state, state_next = robot.state(setup.cell.home), robot.new_state()
    target, q_next = np.eye(4), np.zeros(robot.nq)
    insertion = int(np.ceil(program.segments[1].t0 / ctrl.dt))
    # The approach's large steps (the nonlinear check), then the insertion (the Taylor proof).
    for k in list(range(ticks // 2)) + list(range(insertion, insertion + ticks // 2)):
        phase, _ = program.sample((k + 1) * ctrl.dt, target)
        ctrl.armed = phase >= Phase.INSERT
        ctrl.update(state, target, q_next, state_next)
        active = ctrl.qp.active_fixtures
        supervisor.check_command(q_next, state_next, active, ctrl.deflection)
        supervisor.check_target(q_next, state_next, target, active, state.q)
        driver.command(q_next, ctrl.dt)
        driver.measured(q_meas)
        supervisor.check_measurement(q_meas, q_next)
        supervisor.check_blade(state_next, q_meas, ctrl.deflection, active)
        state, state_next = state_next, state
    driver.stop()
    return time.perf_counter() - started
