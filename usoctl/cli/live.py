"""The ``--igtl`` options of ``usoctl run``: stream the run over OpenIGTLink (for 3D Slicer).

Not a subcommand: :func:`add_live_arguments` adds the options to ``run``, :func:`open_stream`
starts the server before the run and :class:`LiveStream` closes it with the run's outcome.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from .common import number_in, port_number

#: Allowed ``--igtl-rate`` [Hz].
RATE_HZ_RANGE = (1.0, 200.0)
#: Allowed ``--igtl-wait`` [s].
WAIT_S_RANGE = (0.0, 600.0)


def igtl_address(text: str) -> tuple[str, int]:
    """An argparse type: ``[HOST:]PORT`` -> (host, port); the host defaults to every
    interface (``0.0.0.0``)."""
    host, _, port = text.rpartition(":")
    try:
        number = port_number(port)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e}; allowed: [HOST:]PORT") from None
    return (host or "0.0.0.0", number)


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``--igtl``, ``--igtl-rate``, ``--igtl-wait`` and ``--registration``."""
    g = p.add_argument_group("live OpenIGTLink stream (3D Slicer's OpenIGTLinkIF)")
    g.add_argument(
        "--igtl",
        type=igtl_address,
        metavar="[HOST:]PORT",
        help="serve the blade tip (TRANSFORM UsoctlTip, base frame) and the status (STRING "
        "UsoctlStatus) over OpenIGTLink on this port (Slicer's default client port: 18944)",
    )
    g.add_argument(
        "--igtl-rate",
        type=number_in(*RATE_HZ_RANGE, "Hz"),
        default=30.0,
        metavar="HZ",
        help="stream rate [Hz] (30)",
    )
    g.add_argument(
        "--igtl-wait",
        type=number_in(*WAIT_S_RANGE, "s"),
        default=0.0,
        metavar="S",
        help="wait up to S seconds for a client to connect before the run starts (0)",
    )
    g.add_argument(
        "--registration",
        metavar="REG",
        help="image registration (usoctl register-image): also stream UsoctlTipImage, the "
        "tip in the image frame (LPS)",
    )


@dataclass
class LiveStream:
    """A started stream: ``tap`` goes to the loop, :meth:`close` ends it."""

    tap: object
    streamer: object

    def close(self, summary: dict | None) -> None:
        if summary is None:
            final = "state=ended fault=error"
        elif summary.get("completed"):
            final = "state=done completed"
        else:
            final = f"state=stopped fault={summary.get('fault')}: {summary.get('fault_message')}"
        self.streamer.close(final)  # type: ignore[attr-defined]


def open_stream(args, setup) -> LiveStream | None:
    """Start the OpenIGTLink server of ``--igtl`` (``None`` without it).

    Raises:
        UsageError: ``--registration`` without ``--igtl``, or the port cannot be listened on.
    """
    if args.igtl is None:
        if args.registration is not None:
            raise UsageError("--registration streams the image frame: it needs --igtl")
        return None
    from ..live.handover import LatestRow
    from ..live.igtl import IgtlStreamer, RowReader
    from ..model.kinematics import RobotModel
    from ..motion import Phase
    from ..runtime.procedure import ProcedureState
    from ..runtime.runlog import tick_columns

    image_in_base = None
    if args.registration is not None:
        from ..slicer.registration import load_registration

        image_in_base = load_registration(args.registration).image_in_base
    columns = tick_columns(setup.robot.nq, setup.controller.fixture_names)
    # Its own kinematics: the stream's thread must not share the loop's Pinocchio data.
    robot = RobotModel(setup.cell.urdf, setup.robot.tool, setup.cell)
    reader = RowReader(
        columns,
        lambda q: robot.tip_pose(q)[:3, :3],
        np.array(setup.plan.plan_frame),
        {int(p): p.name.lower() for p in Phase},
        {int(s): s.name.lower() for s in ProcedureState},
    )
    tap = LatestRow(len(columns))
    host, port = args.igtl
    try:
        streamer = IgtlStreamer(host, port, tap, reader, args.igtl_rate, image_in_base)
    except OSError as e:
        raise UsageError(
            f"--igtl {host}:{port}: cannot listen: {e.strerror or e}; allowed: a free TCP port "
            "on an address of this machine"
        ) from e
    if args.igtl_wait > 0 and not streamer.wait_for_client(args.igtl_wait):
        streamer.close("state=ended no client")
        raise UsageError(f"--igtl-wait {args.igtl_wait:g}: no OpenIGTLink client connected")
    return LiveStream(tap, streamer)
