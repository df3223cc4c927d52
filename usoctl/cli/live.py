"""The ``--igtl`` options of ``usoctl run``: the run over OpenIGTLink, both ways (3D Slicer).

Not a subcommand: :func:`add_live_arguments` adds the options to ``run``, :func:`open_stream`
starts the server before the run and :class:`LiveStream` closes it with the run's outcome.

What the server sends each client when it connects: the plan (:func:`plan_messages`: the kerf
volume as POLYDATA :data:`~usoctl.live.igtl.PLAN_KERF_DEVICE` and the path as POINT
:data:`~usoctl.live.igtl.PLAN_PATH_DEVICE`, in the base frame; with ``--registration`` also in
the image frame, the device names with ``Image`` appended) and the tool (POLYDATA
:data:`~usoctl.live.igtl.TOOL_DEVICE`: blade and handpiece in the tip frame: put it under the
``UsoctlTip`` transform). With ``--igtl-wait`` the client is connected before the approach, so
it has the plan before the blade moves. ``--no-igtl-models`` leaves them out (pyigtl 0.3.4's
own client cannot decode POLYDATA).

Commands from the connected client (:mod:`usoctl.live.igtl`) reach the run through the
operator's controls (:class:`usoctl.engine.operator.OperatorControls`) that ``run_cut``
installs: :func:`operator_command` calls their pause, resume and abort (the state machine of
SIGUSR1 and SIGTERM: a second abort holds at once; the summary's reason "OpenIGTLink abort"),
after checking the procedure's state so that ``pause`` only pauses and ``resume`` only resumes.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import UsageError
from .common import number_in, port_number

#: Addresses that listen on every interface (``--igtl 0.0.0.0:PORT``).
EVERY_INTERFACE = ("", "0.0.0.0")
#: The run folder's file of the commands received (:attr:`~usoctl.live.igtl.IgtlStreamer.events`).
COMMANDS_FILE = "igtl_commands.json"

#: Allowed ``--igtl-rate`` [Hz].
RATE_HZ_RANGE = (1.0, 200.0)
#: Allowed ``--igtl-wait`` [s].
WAIT_S_RANGE = (0.0, 600.0)


def igtl_address(text: str) -> tuple[str, int]:
    """An argparse type: ``[HOST:]PORT`` -> (host, port); the host defaults to this machine
    only (``127.0.0.1``)."""
    host, _, port = text.rpartition(":")
    try:
        number = port_number(port)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e}; allowed: [HOST:]PORT") from None
    return (host or "127.0.0.1", number)


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``--igtl``, ``--igtl-rate``, ``--igtl-wait`` and ``--registration``."""
    g = p.add_argument_group("live OpenIGTLink stream (3D Slicer's OpenIGTLinkIF)")
    g.add_argument(
        "--igtl",
        type=igtl_address,
        metavar="[HOST:]PORT",
        help="serve the blade tip (TRANSFORM UsoctlTip, base frame), the status (STRING "
        "UsoctlStatus), the plan and the tool model over OpenIGTLink on this port (Slicer's "
        "default client port: 18944), and take pause, resume and abort (STRING to "
        "UsoctlCommand) from the connected client; HOST defaults to 127.0.0.1 (this machine "
        "only); 0.0.0.0 listens on every interface, with no authentication",
    )
    g.add_argument(
        "--igtl-models",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="send the plan (POLYDATA kerf, POINT path) and the tool model to each client "
        "when it connects (default: yes)",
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
    log_handler: logging.Handler | None = None

    def close(self, summary: dict | None) -> None:
        """Send the outcome, stop; write the commands received into the run folder."""
        if summary is None:
            final = "state=ended fault=error"
        elif summary.get("completed"):
            final = "state=done completed"
        else:
            final = f"state=stopped fault={summary.get('fault')}: {summary.get('fault_message')}"
        self.streamer.close(final)  # type: ignore[attr-defined]
        if self.log_handler is not None:
            logging.getLogger("usoctl.live").removeHandler(self.log_handler)
        events = self.streamer.events  # type: ignore[attr-defined]
        folder = Path(summary["log"]) if summary and summary.get("log") else None
        if events and folder is not None and folder.is_dir():
            text = json.dumps([asdict(e) for e in events], indent=1)
            (folder / COMMANDS_FILE).write_text(text + "\n", encoding="utf-8")


def listen_warning(host: str, port: int) -> str:
    """The warning for an address that other machines can reach (``""`` for 127.0.0.1)."""
    if host.startswith("127.") or host == "localhost":
        return ""
    where = "every network interface" if host in EVERY_INTERFACE else f"{host}"
    return (
        f"--igtl {host or '0.0.0.0'}:{port} listens on {where} and OpenIGTLink has no "
        "authentication: anyone who reaches this port sees the stream, and the first client "
        "to connect can pause and abort the cut"
    )


def operator_command(command: str) -> tuple[bool, str]:
    """Deliver ``pause``, ``resume`` or ``abort`` to the run's operator controls (module
    docstring); ``(acted on, what was done or why not)``. Called from the stream's thread."""
    from ..engine.operator import OperatorControls
    from ..engine.procedure import ProcedureState as S

    handler = signal.getsignal(signal.SIGUSR1)
    controls = getattr(handler, "__self__", None)
    if not isinstance(controls, OperatorControls) or not callable(handler):
        return False, "no cut is running (the operator's controls are not installed)"
    state = controls.procedure.state
    name = state.name.lower()
    if command == "abort":
        if state in (S.HELD, S.DONE):
            return False, f"the run is over ({name})"
        controls.abort("OpenIGTLink abort")  # as SIGTERM: slow to rest, retract, hold
        return True, f"aborting from {name}: slow to rest, retract along the normal, hold"
    pausing = command == "pause"
    if state in ((S.PAUSED, S.PAUSING) if pausing else (S.RUNNING, S.RESUMING)):
        return True, f"already {name}"
    if state not in ((S.RUNNING, S.RESUMING) if pausing else (S.PAUSED, S.PAUSING)):
        return False, f"cannot {command} while {name}"
    if pausing:
        controls.pause()
    else:
        controls.resume()
    return True, ("pausing" if pausing else "resuming") + f" from {name}"


def plan_messages(setup, image_in_base: np.ndarray | None) -> list:
    """The plan (kerf volume, path) and the tool model as OpenIGTLink messages (module
    docstring)."""
    from ..live.igtl import (
        PLAN_KERF_DEVICE,
        PLAN_PATH_DEVICE,
        TOOL_DEVICE,
        points_message,
        polydata_message,
    )
    from ..slicer.export import plan_preview, tool_model
    from ..slicer.registration import ImageRegistration

    tool = setup.robot.tool
    frames = [("", np.eye(4))]
    if image_in_base is not None:
        frames.append(("Image", ImageRegistration(image_in_base).base_in_image()))
    out = []
    for suffix, to_frame in frames:
        preview = plan_preview(setup.plan, to_frame, kerf_width_mm=tool.blade_thickness * 1e3)
        out.append(
            polydata_message(preview.kerf_vertices, preview.kerf_faces, PLAN_KERF_DEVICE + suffix)
        )
        out.append(points_message(preview.path, PLAN_PATH_DEVICE + suffix))
    out.append(polydata_message(*tool_model(tool), TOOL_DEVICE))
    return out


def open_stream(args, setup) -> LiveStream | None:
    """Start the OpenIGTLink server of ``--igtl`` (``None`` without it).

    Raises:
        UsageError: ``--registration`` without ``--igtl``, or the port cannot be listened on.
    """
    if args.igtl is None:
        if args.registration is not None:
            raise UsageError("--registration streams the image frame: it needs --igtl")
        return None
    from ..engine.procedure import ProcedureState
    from ..live.handover import LatestRow
    from ..live.igtl import IgtlStreamer, RowReader
    from ..model.kinematics import RobotModel
    from ..motion import Phase
    from ..records.runlog import tick_columns

    image_in_base = None
    if args.registration is not None:
        from ..slicer.registration import load_registration

        image_in_base = load_registration(args.registration).image_in_base
    columns = tick_columns(setup.robot.nq, setup.controller.fixture_names)
    # Its own kinematics: the stream's thread must not share the loop's Pinocchio data.
    robot = RobotModel(setup.cell.urdf, setup.robot.tool, setup.cell)
    path = setup.plan.path
    reader = RowReader(
        columns,
        lambda q: robot.tip_pose(q)[:3, :3],
        np.array(setup.plan.plan_frame),
        {int(p): p.name.lower() for p in Phase},
        {int(s): s.name.lower() for s in ProcedureState},
        depth_of=None if path is None else lambda p: -float(path.locate(p[None]).coords[0, 2]),
    )
    tap = LatestRow(len(columns))
    host, port = args.igtl
    warning = listen_warning(host, port)
    if warning:
        print(f"usoctl run: warning: {warning}", file=sys.stderr)
    greeting = plan_messages(setup, image_in_base) if args.igtl_models else []
    # Connections and commands (accepted or refused) as lines on stderr while the run goes on
    # (attached before the server starts: a client may connect at once).
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("usoctl run: igtl: %(message)s"))
    live_log = logging.getLogger("usoctl.live")
    live_log.setLevel(logging.INFO)
    live_log.propagate = False
    live_log.addHandler(handler)
    try:
        streamer = IgtlStreamer(
            host,
            port,
            tap,
            reader,
            args.igtl_rate,
            image_in_base,
            on_connect=greeting,
            on_command=operator_command,
        )
    except OSError as e:
        live_log.removeHandler(handler)
        raise UsageError(
            f"--igtl {host}:{port}: cannot listen: {e.strerror or e}; allowed: a free TCP port "
            "on an address of this machine"
        ) from e
    stream = LiveStream(tap, streamer, handler)
    if args.igtl_wait > 0 and not streamer.wait_for_client(args.igtl_wait):
        streamer.close("state=ended no client")
        live_log.removeHandler(handler)
        raise UsageError(f"--igtl-wait {args.igtl_wait:g}: no OpenIGTLink client connected")
    return stream
