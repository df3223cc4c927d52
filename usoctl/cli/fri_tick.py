"""The control tick from the robot: ``--robot fri`` without ``--tick-ms`` runs at the robot's
FRI cycle, ``sendPeriod x receiveMultiplier``, learnt from its first monitoring message.

(``run`` and ``check`` build the cut at the default tick first, since the driver is made from
it; after the first contact the cut is rebuilt at the robot's cycle when that differs. An
explicit ``--tick-ms`` is kept as given: one that disagrees with the robot is refused by the
driver at the first command, as before.)
"""

from __future__ import annotations

from ..errors import UsageError


def tick_from_robot(args, setup, driver, allowed_ms: tuple[float, float]):
    """The cut to run: ``setup``, or ``setup`` rebuilt at the robot's FRI cycle.

    Args:
        args: The parsed ``run`` / ``check`` arguments (``robot``, ``tick_ms``, ``backend``,
            ``solver``).
        setup: The cut built at the default tick (:func:`usoctl.cli.run.load_setup`).
        driver: The robot driver made from ``setup``.
        allowed_ms: The allowed control periods (low, high) [ms].

    Returns:
        The :class:`~usoctl.runtime.cut.CutSetup` to run (``driver.limits`` follows it).

    Raises:
        DriverFault: The robot sent no message telling its cycle in time.
        UsageError: The robot's cycle is outside the allowed control periods.
    """
    if args.robot != "fri" or getattr(args, "tick_ms", None) is not None:
        return setup
    from ..runtime.cut import build_cut

    tick_s = driver.wait_for_cycle()
    low, high = allowed_ms
    if not low <= tick_s * 1e3 <= high:
        driver.stop()
        raise UsageError(
            f"the robot's FRI cycle {tick_s * 1e3:g} ms (sendPeriod x receiveMultiplier) is not "
            f"an allowed control period; allowed: {low:g} to {high:g} ms"
        )
    if abs(tick_s - setup.controller.dt) < 1e-9:
        return setup
    new = build_cut(
        setup.plan,
        setup.cell,
        tick_s,
        backend=args.backend,
        robot=setup.robot,
        solver=args.solver,
    )
    driver.limits = new.controller.limits
    return new
