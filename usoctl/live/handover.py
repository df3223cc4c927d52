"""The latest tick row, handed from the control loop to a reader thread without a lock.

The loop calls :meth:`LatestRow.append` once per tick (from ``ControlLoop._finish_row``, next
to the log writer): it copies the row into the slot the reader is not told about, then
publishes it by bumping a sequence number. Nothing is allocated, nothing waits: the tick never
blocks on the reader. The reader (:meth:`LatestRow.latest`) copies the published slot and
checks that nothing was published meanwhile (a seqlock over two slots: right after the next
publication the writer starts overwriting the slot just read), retrying if it was.
"""

from __future__ import annotations

import numpy as np


class LatestRow:
    """Latest-value buffer of one row of ``width`` floats.

    Args:
        width: Row width (the tick log's column count).

    Attributes:
        seq: Number of rows published so far (0: none yet).
    """

    def __init__(self, width: int):
        self._slots = np.full((2, width), np.nan)
        self.seq = 0

    def append(self, values: np.ndarray) -> None:
        """Publish a row (width,): copy into the free slot, then bump :attr:`seq` (writer)."""
        self._slots[(self.seq + 1) & 1] = values
        self.seq += 1  # one store: a reader sees the old or the new row, never half of one

    def latest(self, out: np.ndarray) -> int:
        """Copy the latest published row into ``out`` (width,); return its sequence number.

        Returns:
            The :attr:`seq` of the copied row (0: nothing published yet; ``out`` untouched).
        """
        while True:
            seq = self.seq
            if seq == 0:
                return 0
            out[:] = self._slots[seq & 1]
            if self.seq == seq:  # the writer did not come round to this slot during the copy
                return seq
