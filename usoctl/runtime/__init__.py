"""Runtime: building a cut from a plan, the control loop, its supervisor, the run log.

- :mod:`.cut`: plan + cell -> fixtures, controller, program, driver.
- :mod:`.run`: :func:`~.run.run_cut`: real-time request, timing preflight, loop, summary.
- :mod:`.loop`: :class:`~.loop.ControlLoop`, the tick sequence.
- :mod:`.supervisor`: faults, thresholds, and the checks (start, command, measurement).
- :mod:`.runlog`: the run folder and its tick log (binary rows, written by a thread).
- :mod:`.summary`: the run summary (the paper's metrics, timing, the worst ticks).
- :mod:`.compensation`: blade deflection from the external joint torques (off by default).
- :mod:`.preflight`: the FRI timing preflight before the first command.
"""
