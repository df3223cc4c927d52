"""``usoctl sim-robot``: the simulated KUKA Sunrise controller speaking FRI over UDP.

``python -m usoctl.cli.sim_robot sim-robot ...`` runs it without loading the other
subcommands (the subprocess of :class:`usoctl.sim.fri_process.SimRobotProcess`).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from .common import non_negative_float, positive_float, probability

if TYPE_CHECKING:
    from ..sim.fri_controller import SimRobotOptions


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port {port!r} is not a number") from None
    if not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port {p} out of range 1..65535")
    return host, p


def _digital_input(text: str) -> tuple[str, bool]:
    name, sep, value = text.rpartition("=")
    if not sep or value not in ("0", "1"):
        raise argparse.ArgumentTypeError(f"expected NAME=0 or NAME=1, got {text!r}")
    return name, value == "1"


def _non_negative_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n} not allowed; allowed: 0 or more")
    return n


def register(subparsers) -> None:
    """Add the ``sim-robot`` subcommand."""
    from ..sim.fri_controller import SimRobotOptions

    defaults = SimRobotOptions()
    p = subparsers.add_parser(
        "sim-robot",
        help="simulated KUKA controller speaking FRI (for tests and benches)",
        description="Play the KUKA Sunrise side of FRI over UDP: monitoring messages every send "
        "period, the session states, quality from the replies, a plant for the commands.",
    )
    _add_link_options(p, defaults)
    _add_network_fault_options(p)
    _add_session_event_options(p, defaults)
    _add_digital_io_options(p)
    _add_quality_degradation_options(p, defaults)
    _add_process_options(p, defaults)
    p.set_defaults(func=cmd_sim_robot)


def _add_link_options(p: argparse.ArgumentParser, defaults: SimRobotOptions) -> None:
    """The FRI link: the client, the send period and FRI version, the plant and the clock."""
    from ..sim.fri_controller import CLOCKS, SEND_PERIODS_MS

    p.add_argument(
        "--client",
        type=_host_port,
        default=defaults.client,
        metavar="HOST:PORT",
        help="the FRI client to send to (default 127.0.0.1:30200)",
    )
    p.add_argument(
        "--send-period-ms", type=int, choices=SEND_PERIODS_MS, default=defaults.send_period_ms
    )
    p.add_argument("--receive-multiplier", type=int, default=1, choices=range(1, 11), metavar="N")
    p.add_argument("--fri-version", choices=["1.15", "2.5"], default=defaults.fri_version)
    p.add_argument("--plant", choices=["kinematic", "mujoco"], default=defaults.plant)
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default=defaults.clock,
        help="wall: a message every period of the wall clock (a real controller); virtual: "
        "wait for each reply, advance one period (tests; needs --receive-multiplier 1)",
    )
    p.add_argument(
        "--virtual-timeout-s",
        type=positive_float,
        default=defaults.virtual_timeout_s,
        metavar="S",
        help="virtual clock: a reply not there after S wall seconds is missing (default 2)",
    )


def _add_network_fault_options(p: argparse.ArgumentParser) -> None:
    """The faults of the network: lost, duplicated, delayed and jittered packets."""
    p.add_argument(
        "--loss",
        type=probability,
        default=0.0,
        metavar="P",
        help="drop each packet (both directions) with probability P",
    )
    p.add_argument(
        "--duplicate",
        type=probability,
        default=0.0,
        metavar="P",
        help="send each monitoring message twice with probability P",
    )
    p.add_argument(
        "--delay-ms",
        type=non_negative_float,
        default=0.0,
        metavar="D",
        help="delay every monitoring message by D ms",
    )
    p.add_argument(
        "--jitter-ms",
        type=non_negative_float,
        default=0.0,
        metavar="J",
        help="plus a uniform random delay in [0, J] ms (reorders when J > period)",
    )


def _add_session_event_options(p: argparse.ArgumentParser, defaults: SimRobotOptions) -> None:
    """The events of the FRI session: safety stop, fallback, reply window, overlay start, the
    robot program's motion."""
    from ..sim.ipo_motion import IPO_MOTION_FORM

    p.add_argument(
        "--safety-stop-at",
        type=non_negative_float,
        metavar="S",
        help="switch the safety state to STOP1 S seconds after start",
    )
    p.add_argument(
        "--fallback-at",
        type=non_negative_float,
        metavar="S",
        help="end an active session (-> MONITORING_READY) S seconds after start",
    )
    p.add_argument(
        "--reply-window-ms",
        type=non_negative_float,
        metavar="W",
        help="a reply is on time within W ms of its message (default: one send period "
        "plus delay and jitter)",
    )
    p.add_argument(
        "--overlay-after-s",
        type=non_negative_float,
        default=defaults.overlay_after_s,
        metavar="S",
        help="the application starts the motion overlay S seconds after the session is "
        f"MONITORING_READY (default {defaults.overlay_after_s:g})",
    )
    p.add_argument(
        "--idle-preamble",
        type=_non_negative_int,
        default=defaults.idle_preamble,
        metavar="N",
        help="send N IDLE messages before the session opens (default 0: the first message is "
        "MONITORING_WAIT, as on a cell)",
    )
    p.add_argument(
        "--ipo-motion",
        metavar="SPEC",
        help="the robot program's motion under the overlay while COMMANDING_ACTIVE (default: "
        f"hold position): {IPO_MOTION_FORM}",
    )


def _add_digital_io_options(p: argparse.ArgumentParser) -> None:
    """The boolean inputs and outputs of the controller's IO groups."""
    p.add_argument(
        "--digital-output",
        action="append",
        default=[],
        metavar="NAME",
        help="a boolean output Group.Name the client may set over FRI (repeat for several)",
    )
    p.add_argument(
        "--digital-input",
        action="append",
        default=[],
        type=_digital_input,
        metavar="NAME=0|1",
        help="a boolean input Group.Name reported with a fixed value (repeat for several)",
    )
    p.add_argument(
        "--session-off-output",
        action="append",
        default=[],
        metavar="NAME",
        help="a --digital-output the controller switches off itself when the session stops "
        "commanding (as a cell configures its ultrasonic generator's output; repeatable)",
    )


def _add_quality_degradation_options(p: argparse.ArgumentParser, defaults: SimRobotOptions) -> None:
    """A degraded connection quality, and how long the session tolerates it."""
    p.add_argument(
        "--degrade-at",
        type=non_negative_float,
        metavar="S",
        help="from S seconds after start report at most the --degrade-quality",
    )
    p.add_argument("--degrade-quality", choices=("FAIR", "POOR"), default=defaults.degrade_quality)
    p.add_argument(
        "--degrade-s",
        type=non_negative_float,
        default=defaults.degrade_s,
        metavar="S",
        help="for S seconds (default: to the end)",
    )
    p.add_argument(
        "--quality-grace",
        type=_non_negative_int,
        default=defaults.quality_grace,
        metavar="N",
        help="messages below GOOD in COMMANDING_ACTIVE before the session ends "
        f"(default {defaults.quality_grace})",
    )


def _add_process_options(p: argparse.ArgumentParser, defaults: SimRobotOptions) -> None:
    """The process: the cell, when to exit, the local address, seed, priority and output."""
    p.add_argument("--cell", help="cell file (default: the shipped robots/cell.toml)")
    p.add_argument(
        "--duration",
        type=non_negative_float,
        metavar="S",
        help="exit after S seconds (of the virtual clock with --clock virtual)",
    )
    p.add_argument(
        "--client-timeout",
        type=non_negative_float,
        default=defaults.client_timeout_s,
        metavar="S",
        help="exit when a client that answered is silent for S seconds (0: never)",
    )
    p.add_argument(
        "--bind", default=defaults.bind, metavar="HOST", help="local address to send from"
    )
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run with SCHED_FIFO priority N when the OS grants it (0: do not ask)",
    )
    p.add_argument("--stats", metavar="FILE", help="write what the controller saw as JSON at exit")
    p.add_argument("--verbose", action="store_true", help="print state changes on stderr")


def cmd_sim_robot(args) -> int:
    """Run the simulated controller until ``--duration``, the client leaves, or SIGTERM/SIGINT."""
    from ..sim.fri_controller import SimController, SimRobotOptions

    options = SimRobotOptions(
        client=args.client,
        send_period_ms=args.send_period_ms,
        receive_multiplier=args.receive_multiplier,
        fri_version=args.fri_version,
        plant=args.plant,
        clock=args.clock,
        virtual_timeout_s=args.virtual_timeout_s,
        loss=args.loss,
        duplicate=args.duplicate,
        delay_ms=args.delay_ms,
        jitter_ms=args.jitter_ms,
        safety_stop_at_s=args.safety_stop_at,
        fallback_at_s=args.fallback_at,
        reply_window_ms=args.reply_window_ms,
        overlay_after_s=args.overlay_after_s,
        cell=args.cell,
        duration_s=args.duration,
        client_timeout_s=args.client_timeout,
        bind=args.bind,
        seed=args.seed,
        rt_priority=args.rt_priority,
        stats=args.stats,
        verbose=args.verbose,
        idle_preamble=args.idle_preamble,
        ipo_motion=args.ipo_motion,
        digital_outputs=tuple(args.digital_output),
        digital_inputs=tuple(args.digital_input),
        session_off_outputs=tuple(args.session_off_output),
        degrade_at_s=args.degrade_at,
        degrade_quality=args.degrade_quality,
        degrade_s=args.degrade_s,
        quality_grace=args.quality_grace,
    )
    return SimController(options).run()


if __name__ == "__main__":
    import sys

    from . import main

    sys.exit(main(subcommands=("sim_robot",)))
