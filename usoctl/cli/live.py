"""The ``--igtl`` options of ``usoctl run``: the run over OpenIGTLink, both ways (3D Slicer).

Not a subcommand: :func:`add_live_arguments` adds the options to ``run``, :func:`open_stream`
starts the server before the run and its :class:`~usoctl.runtime.live_stream.LiveStream`
closes it with the run's outcome.

The stream itself (what it sends, the commands it takes) is the library's:
:mod:`usoctl.runtime.live_stream`; this module maps its errors to the flags. With
``--igtl-wait`` the client is connected before the approach, so it has the plan before the blade
moves. ``--no-igtl-models`` leaves the models out (pyigtl 0.3.4's own client cannot decode
POLYDATA); the tool model goes under the ``UsoctlTip`` transform.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from ..errors import StreamError, UsageError
from .common import number_in, port_number

if TYPE_CHECKING:
    from ..runtime.live_stream import LiveStream

#: Addresses that listen on every interface (``--igtl 0.0.0.0:PORT``).
EVERY_INTERFACE = ("", "0.0.0.0")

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


def open_stream(args, setup) -> LiveStream | None:
    """Start the OpenIGTLink server of ``--igtl`` (``None`` without it).

    Raises:
        UsageError: ``--registration`` without ``--igtl``, the port cannot be listened on, or
            no client connected within ``--igtl-wait``.
    """
    if args.igtl is None:
        if args.registration is not None:
            raise UsageError("--registration streams the image frame: it needs --igtl")
        return None
    from ..runtime.live_stream import start_live_stream

    image_in_base = None
    if args.registration is not None:
        from ..slicer.registration import load_registration

        image_in_base = load_registration(args.registration).image_in_base
    host, port = args.igtl
    warning = listen_warning(host, port)
    if warning:
        print(f"usoctl run: warning: {warning}", file=sys.stderr)
    try:
        return start_live_stream(
            setup,
            host,
            port,
            rate_hz=args.igtl_rate,
            image_in_base=image_in_base,
            models=args.igtl_models,
            wait_s=args.igtl_wait,
            log_prefix="usoctl run: igtl: ",
        )
    except StreamError as e:
        flag = f"--igtl-wait {args.igtl_wait:g}" if e.no_client else f"--igtl {host}:{port}"
        raise UsageError(f"{flag}: {e}") from e
