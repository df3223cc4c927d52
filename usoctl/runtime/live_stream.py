"""The live stream of a run over OpenIGTLink, assembled from a built cut (3D Slicer).

:func:`start_live_stream` starts the server thread (:class:`~usoctl.live.igtl.IgtlStreamer`)
before the run and returns a :class:`LiveStream`, whose ``tap`` the loop writes once per tick
(:class:`~usoctl.live.handover.LatestRow`) and whose :meth:`~LiveStream.close` sends the run's
outcome. ``usoctl run --igtl`` (:mod:`usoctl.cli.live`, which maps the errors to its flags) and
``bench/igtl_latency.py`` use it.

What the server sends each client when it connects: the plan (:func:`plan_messages`: the kerf
volume as POLYDATA :data:`~usoctl.live.igtl.PLAN_KERF_DEVICE` and the path as POINT
:data:`~usoctl.live.igtl.PLAN_PATH_DEVICE`, in the base frame; with a registration also in the
image frame, the device names with ``Image`` appended) and the tool (POLYDATA
:data:`~usoctl.live.igtl.TOOL_DEVICE`: blade and handpiece in the tip frame).

Commands from the connected client reach the run through the operator's controls
(:class:`usoctl.engine.operator.OperatorControls`) that ``run_cut`` installs:
:func:`operator_command` calls their pause, resume and abort (the state machine of SIGUSR1 and
SIGTERM: a second abort holds at once; the summary's reason "OpenIGTLink abort"), after
checking the procedure's state so that ``pause`` only pauses and ``resume`` only resumes.
"""

from __future__ import annotations

import json
import logging
import signal
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..engine.operator import OperatorControls
from ..engine.procedure import ProcedureState
from ..errors import StreamError
from ..live.handover import LatestRow
from ..live.igtl import (
    PLAN_KERF_DEVICE,
    PLAN_PATH_DEVICE,
    TOOL_DEVICE,
    IgtlStreamer,
    RowReader,
    points_message,
    polydata_message,
)
from ..model.kinematics import RobotModel
from ..motion import Phase
from ..records.runlog import tick_columns
from .cut import CutSetup

__all__ = ["COMMANDS_FILE", "LiveStream", "operator_command", "plan_messages", "start_live_stream"]

#: The run folder's file of the commands received (:attr:`~usoctl.live.igtl.IgtlStreamer.events`).
COMMANDS_FILE = "igtl_commands.json"


@dataclass
class LiveStream:
    """A started stream: ``tap`` goes to the loop, :meth:`close` ends it."""

    tap: LatestRow
    streamer: IgtlStreamer
    log_handler: logging.Handler | None = None

    def close(self, summary: dict | None) -> None:
        """Send the outcome, stop; write the commands received into the run folder."""
        if summary is None:
            final = "state=ended fault=error"
        elif summary.get("completed"):
            final = "state=done completed"
        else:
            final = f"state=stopped fault={summary.get('fault')}: {summary.get('fault_message')}"
        self.streamer.close(final)
        if self.log_handler is not None:
            logging.getLogger("usoctl.live").removeHandler(self.log_handler)
        events = self.streamer.events
        folder = Path(summary["log"]) if summary and summary.get("log") else None
        if events and folder is not None and folder.is_dir():
            text = json.dumps([asdict(e) for e in events], indent=1)
            (folder / COMMANDS_FILE).write_text(text + "\n", encoding="utf-8")


def operator_command(command: str) -> tuple[bool, str]:
    """Deliver ``pause``, ``resume`` or ``abort`` to the run's operator controls (the module
    docstring); ``(acted on, what was done or why not)``. Called from the stream's thread."""
    S = ProcedureState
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


def plan_messages(setup: CutSetup, image_in_base: np.ndarray | None) -> list:
    """The plan (kerf volume, path) and the tool model as OpenIGTLink messages (module docstring of
    :mod:`usoctl.cli.live`)."""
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


def start_live_stream(
    setup: CutSetup,
    host: str,
    port: int,
    *,
    rate_hz: float = 30.0,
    image_in_base: np.ndarray | None = None,
    models: bool = True,
    wait_s: float = 0.0,
    log_prefix: str = "igtl: ",
) -> LiveStream:
    """Start the OpenIGTLink server of a run (the module docstring).

    Args:
        setup: The built cut (its plan, robot and tick log columns).
        host, port: The address to listen on (``""`` or ``"0.0.0.0"``: every interface).
        rate_hz: Rows streamed per second [Hz].
        image_in_base: (4, 4) image frame in the base frame: also stream in the image frame.
        models: Send the plan's kerf and the tool as POLYDATA to each client that connects.
        wait_s: Wait this long [s] for a client before returning (0: do not wait).
        log_prefix: Prefix of the stream's log lines on stderr (connections, commands).

    Raises:
        StreamError: the port cannot be listened on, or no client connected within
            ``wait_s`` (:attr:`~usoctl.errors.StreamError.no_client`).
    """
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
    greeting = plan_messages(setup, image_in_base) if models else []
    # Connections and commands (accepted or refused) as lines on stderr while the run goes on
    # (attached before the server starts: a client may connect at once).
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter(log_prefix + "%(message)s"))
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
            rate_hz,
            image_in_base,
            on_connect=greeting,
            on_command=operator_command,
        )
    except OSError as e:
        live_log.removeHandler(handler)
        raise StreamError(
            f"cannot listen: {e.strerror or e}; allowed: a free TCP port on an address of this "
            "machine"
        ) from e
    stream = LiveStream(tap, streamer, handler)
    if wait_s > 0 and not streamer.wait_for_client(wait_s):
        streamer.close("state=ended no client")
        live_log.removeHandler(handler)
        raise StreamError(f"no OpenIGTLink client connected within {wait_s:g} s", no_client=True)
    return stream
