"""The tick log of a run: fixed-size binary rows appended by a writer thread.

The tick only copies numbers into a preallocated block; full blocks go to a writer thread that
appends them to ``ticks.bin`` and flushes, so no formatting or file I/O happens in the tick.
``ticks.json`` (written first) names the columns. Rows are fixed-size float64, so a log cut
short by a killed process is still readable up to its last flushed block; :func:`read_log`
ignores a partial last row.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np

from .errors import DataError


def tick_columns(nq: int, fixture_names: list[str]) -> list[str]:
    """Column names of the tick log."""
    cols = ["t_s", "phase", "pass", "status", "tick_us"]
    cols += [f"q_cmd_{i + 1}" for i in range(nq)]
    cols += [f"q_meas_{i + 1}" for i in range(nq)]
    cols += [f"target_{a}_m" for a in "xyz"]
    cols += [f"tip_cmd_{a}_m" for a in "xyz"]
    cols += [f"tip_meas_{a}_m" for a in "xyz"]
    cols += [f"margin_{name}" for name in fixture_names]
    cols += ["floor_margin_meas_m"]
    return cols


class TickLogWriter:
    """Collects tick rows into blocks and writes them from a background thread.

    Args:
        folder: Run folder (created).
        columns: Column names.
        block_rows: Rows per block handed to the writer (100 = every 0.1 s at 1 kHz).
        meta: Extra JSON-able metadata for ``ticks.json``.
    """

    def __init__(self, folder: Path, columns: list[str], block_rows: int = 100, meta=None):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.columns = columns
        self.width = len(columns)
        header = {"format": "float64 rows, little-endian", "columns": columns, **(meta or {})}
        (self.folder / "ticks.json").write_text(json.dumps(header, indent=1))
        self._file = open(self.folder / "ticks.bin", "wb")
        self._block_rows = block_rows
        self._block = np.zeros((block_rows, self.width))
        self._fill = 0
        self._queue: queue.Queue = queue.Queue()
        self.poll_s = 0.005
        self._thread = threading.Thread(target=self._run, name="usoctl-log-writer", daemon=True)
        self._thread.start()
        self.rows_written = 0

    def row(self) -> np.ndarray:
        """The next row to fill in place (a view into the current block)."""
        if self._fill == self._block_rows:
            self._queue.put(self._block)
            self._block = np.zeros((self._block_rows, self.width))
            self._fill = 0
        r = self._block[self._fill]
        self._fill += 1
        return r

    def _run(self) -> None:
        # Poll and drain: a sleeping thread wakes on its own (no hand-off through a condition
        # variable that the busy tick loop would have to service), and every wake-up writes
        # all queued blocks in one call.
        done = False
        while not done:
            blocks = []
            while True:
                try:
                    blocks.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            if blocks and blocks[-1] is None:
                blocks.pop()
                done = True
            if blocks:
                data = b"".join(np.ascontiguousarray(b, dtype="<f8").tobytes() for b in blocks)
                self._file.write(data)
                self._file.flush()
                self.rows_written += sum(len(b) for b in blocks)
            elif not done:
                time.sleep(self.poll_s)

    def close(self) -> None:
        """Write what is left, stop the thread and fsync the file."""
        if self._fill:
            self._queue.put(self._block[: self._fill].copy())
            self._fill = 0
        self._queue.put(None)
        self._thread.join()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def read_log(folder: str | Path) -> dict[str, np.ndarray]:
    """Read a run's tick log into a dict column name -> (N,) array."""
    folder = Path(folder)
    try:
        header = json.loads((folder / "ticks.json").read_text())
        raw = (folder / "ticks.bin").read_bytes()
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{folder}: not a usoctl run log: {e}") from e
    columns = header["columns"]
    width = len(columns) * 8
    usable = len(raw) - len(raw) % width
    rows = np.frombuffer(raw[:usable], dtype="<f8").reshape(-1, len(columns))
    return {name: rows[:, i] for i, name in enumerate(columns)}
