"""Progress on stderr: a bar redrawn in place on a terminal, one line per step otherwise.

Piped to a file or a CI log, carriage returns make one endless line; so when the stream is
not a terminal each step (a phase of the cut, a tenth of the work) gets a line of its own.
"""

from __future__ import annotations

import sys
from typing import TextIO

#: Characters of the bar.
WIDTH = 30


def is_terminal(stream: TextIO) -> bool:
    """Whether ``stream`` is an interactive terminal (a closed or odd stream is not)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class Progress:
    """A progress display: :meth:`update` with the fraction done, a text and the step.

    On a terminal the bar is redrawn in place (``\\r``) on every update; elsewhere a line is
    written only when the step changes, so a piped log holds one short line per step.

    Args:
        stream: Where to write (default: ``sys.stderr`` at the time of each write).
        terminal: Force the terminal behaviour on or off (default: ask the stream).
    """

    def __init__(self, stream: TextIO | None = None, terminal: bool | None = None) -> None:
        self._stream = stream
        self.terminal = is_terminal(self.stream) if terminal is None else terminal
        self._step: object = None
        self._open = False

    @property
    def stream(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stderr

    def update(self, fraction: float, text: str, step: object) -> None:
        """Show ``fraction`` (0 to 1) done with ``text``; ``step`` names the current step."""
        done = int(WIDTH * min(max(fraction, 0.0), 1.0))
        line = f"[{'#' * done}{'.' * (WIDTH - done)}] {text}"
        if self.terminal:
            self.stream.write("\r" + line)
            self._open = True
        elif step != self._step:
            self.stream.write(line.rstrip() + "\n")
        else:
            return
        self._step = step
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line on a terminal (nothing to do elsewhere)."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
