"""The operator's controls during a run: signals, and keys in an interactive terminal.

- SIGINT (Ctrl-C) or SIGTERM: abort safely (slow to rest, retract along the normal out of the
  kerf, generator off, hold; the log is flushed); a second one holds at once.
- SIGUSR1: pause, or resume when paused.
- In an interactive terminal: ``p`` pauses / resumes, ``a`` or ``q`` aborts.

Handlers only set the procedure's request flags (:class:`~.procedure.Procedure`):
nothing runs in them that could block, and the loop applies the request at its next tick. Other
sources (Slicer's commands over OpenIGTLink) call :meth:`OperatorControls.pause`,
:meth:`~OperatorControls.resume` and :meth:`~OperatorControls.abort` with their own reason: the
same state machine (a second abort, from any source, holds).
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType

from .procedure import Procedure, ProcedureState


class OperatorControls:
    """Routes the operator's signals and keys to a procedure.

    Args:
        procedure: The run's procedure.
        keys: Read keys from stdin when it is an interactive terminal.
    """

    def __init__(self, procedure: Procedure, keys: bool = True):
        self.procedure = procedure
        self.keys = keys
        self._aborts = 0
        self._stop = threading.Event()

    def abort(self, why: str) -> None:
        """Abort for ``why`` (the summary's reason): slow to rest, retract, hold; a second abort
        (from any source) holds at once."""
        self._aborts += 1
        if self._aborts == 1:
            self.procedure.request_abort(why)
        else:
            self.procedure.request_hold(f"second {why}")

    def pause(self) -> None:
        """Slow the target to rest on its path (effective next tick)."""
        self.procedure.request_pause()

    def resume(self) -> None:
        """Go on from where the pause stopped (effective next tick)."""
        self.procedure.request_resume()

    _abort = abort

    def _toggle_pause(self) -> None:
        state = self.procedure.state
        if state in (ProcedureState.PAUSED, ProcedureState.PAUSING):
            self.procedure.request_resume()
        else:
            self.procedure.request_pause()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if signum == getattr(signal, "SIGUSR1", None):
            self._toggle_pause()
        else:
            self._abort(signal.Signals(signum).name)

    def _read_keys(self, fd: int) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.1)
            if not ready:
                continue
            key = os.read(fd, 1).decode(errors="replace").lower()
            if key == "p":
                self._toggle_pause()
            elif key in ("a", "q"):
                self._abort(f"key {key!r}")

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """Install the handlers (main thread only) and the key reader for the block."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        names = ("SIGINT", "SIGTERM", "SIGUSR1")
        numbers = [getattr(signal, n) for n in names if hasattr(signal, n)]
        previous = {s: signal.signal(s, self._on_signal) for s in numbers}
        reader = None
        restore_tty = None
        try:
            if self.keys and sys.stdin is not None and sys.stdin.isatty():
                import termios
                import tty

                fd = sys.stdin.fileno()
                saved = termios.tcgetattr(fd)
                tty.setcbreak(fd)

                def restore_tty() -> None:
                    termios.tcsetattr(fd, termios.TCSADRAIN, saved)

                reader = threading.Thread(
                    target=self._read_keys, args=(fd,), name="usoctl-keys", daemon=True
                )
                reader.start()
            yield
        finally:
            self._stop.set()
            if reader is not None:
                reader.join(timeout=0.5)
            if restore_tty is not None:
                restore_tty()
            for s, handler in previous.items():
                signal.signal(s, handler)


class RunRequests:
    """Pause, resume and abort a run of :meth:`usoctl.Cut.run` from your own code, any thread
    (a GUI, a foot switch, a study's scheduler): ``cut.run(driver, requests=requests)``.

    The same state machine as the operator's signals and keys (:class:`OperatorControls`):
    a pause slows the target to rest on its path, a resume goes on from there, an abort slows
    to rest, retracts along the normal out of the kerf and holds; a second abort holds at
    once. Each request takes effect at the loop's next tick. A request while no run is going
    is not delivered (the method returns False).
    """

    def __init__(self) -> None:
        self._controls: OperatorControls | None = None

    def attach(self, procedure: Procedure) -> None:
        """Deliver the requests to ``procedure`` (a run starts; :func:`~.run.run_cut`)."""
        self._controls = OperatorControls(procedure, keys=False)

    def detach(self) -> None:
        """The run ended: further requests are not delivered."""
        self._controls = None

    @property
    def running(self) -> bool:
        """Whether a run takes the requests now."""
        return self._controls is not None

    def pause(self) -> bool:
        """Pause the run; whether it was delivered."""
        controls = self._controls
        if controls is not None:
            controls.pause()
        return controls is not None

    def resume(self) -> bool:
        """Resume the paused run; whether it was delivered."""
        controls = self._controls
        if controls is not None:
            controls.resume()
        return controls is not None

    def abort(self, why: str = "abort requested") -> bool:
        """Abort the run for ``why`` (the summary's reason); whether it was delivered."""
        controls = self._controls
        if controls is not None:
            controls.abort(why)
        return controls is not None
