"""Runtime: a cut assembled from a plan and run, on every entry point.

- :mod:`.cut`: plan + cell -> fixtures, controller, program, driver.
- :mod:`.run`: :func:`~.run.run_cut`: real-time request, timing preflight, loop, summary.
- :mod:`.envelope`: the rehearsal of the whole program before motion.
- :mod:`.preflight`: the FRI timing preflight before the first command.
- :mod:`.stepper`: :class:`~.stepper.CutController`, the public stepped controller.
- :mod:`.facade`: :class:`~.facade.Cut`, the public API's cut.
- :mod:`.warmup`: compiling the kernels before a run.

The tick itself is :mod:`usoctl.engine`; supervision :mod:`usoctl.safety`; the true blade
:mod:`usoctl.estimation`; the run's records :mod:`usoctl.records`.
"""
