"""The run folder and its tick log: fixed-size binary rows appended by a writer thread.

The loop fills one :class:`TickRecord` per tick (named views into one preallocated row) and
hands it to :meth:`TickLogWriter.append`, which copies it into a preallocated block; full
blocks go to a writer thread that appends them to ``ticks.bin`` and flushes, so no formatting
or file I/O happens in the tick. ``ticks.json`` (written first) names the columns. Rows are
fixed-size float64, so a log cut short by a killed process is still readable up to its last
flushed block; :func:`read_log` ignores a partial last row.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError, RunLogError


def tick_columns(nq: int, fixture_names: list[str]) -> list[str]:
    """Column names of the tick log."""
    cols = ["t_s", "phase", "pass", "status", "tick_us"]
    cols += [f"q_cmd_{i + 1}" for i in range(nq)]
    cols += [f"q_meas_{i + 1}" for i in range(nq)]
    cols += [f"target_{a}_m" for a in "xyz"]
    cols += [f"tip_cmd_{a}_m" for a in "xyz"]
    cols += [f"tip_meas_{a}_m" for a in "xyz"]
    cols += [f"margin_{name}" for name in fixture_names]
    cols += ["floor_margin_meas_m", "state", "generator"]
    return cols


class TickRecord:
    """One tick of the log: named views into one preallocated row (the log's columns).

    The loop writes the fields in place (no allocation per tick) and hands :attr:`values` to
    :meth:`TickLogWriter.append`.

    Args:
        nq: Number of joints.
        fixture_names: Fixture names, in the controller's order.

    Attributes:
        columns: Column names (:func:`tick_columns`).
        values: (width,) the row.
        q_cmd, q_meas: (nq,) commanded / measured joints [rad].
        target: (3,) tip target position [m] (base frame).
        tip_cmd, tip_meas: (3,) commanded / measured (or estimated true) tip position [m].
        margins: (fixtures,) smallest margin of each fixture [m or sin] (NaN while unarmed).
    """

    def __init__(self, nq: int, fixture_names: list[str]):
        self.columns = tick_columns(nq, fixture_names)
        self.values = np.zeros(len(self.columns))
        v, i = self.values, 5
        self.q_cmd = v[i : i + nq]
        self.q_meas = v[i + nq : i + 2 * nq]
        i += 2 * nq
        self.target, self.tip_cmd, self.tip_meas = v[i : i + 3], v[i + 3 : i + 6], v[i + 6 : i + 9]
        i += 9
        self.margins = v[i : i + len(fixture_names)]
        self._floor_index = i + len(fixture_names)
        self._state_index = self._floor_index + 1

    def set_header(
        self, t_s: float, phase: int, pass_index: int, status: int, tick_us: float
    ) -> None:
        """Program time [s], phase, pass, controller status and tick time [us]."""
        v = self.values
        v[0], v[1], v[2], v[3], v[4] = t_s, phase, pass_index, status, tick_us

    def set_procedure(self, state: int, generator_on: bool) -> None:
        """The procedure's state (:class:`~usoctl.engine.procedure.ProcedureState`) and
        whether the ultrasonic generator is on."""
        v = self.values
        v[self._state_index], v[self._state_index + 1] = state, 1.0 if generator_on else 0.0

    def set_floor_margin(self, margin: float) -> None:
        """Measured blade's floor margin [m] (inf without a floor fixture)."""
        self.values[self._floor_index] = margin


class TickLogWriter:
    """Collects tick rows into blocks and writes them from a background thread.

    Args:
        folder: Run folder (created).
        columns: Column names.
        block_rows: Rows per block handed to the writer (100 = every 0.1 s at 1 kHz).
        meta: Extra JSON-able metadata for ``ticks.json``.

    Raises:
        RunLogError: the folder or its files cannot be written.
    """

    def __init__(
        self,
        folder: Path,
        columns: list[str],
        block_rows: int = 100,
        meta: dict[str, Any] | None = None,
    ):
        self.folder = Path(folder)
        self.columns = columns
        self.width = len(columns)
        header = {"format": "float64 rows, little-endian", "columns": columns, **(meta or {})}
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            (self.folder / "ticks.json").write_text(json.dumps(header, indent=1))
            self._file = open(self.folder / "ticks.bin", "wb")
        except OSError as e:
            raise RunLogError(f"cannot write the tick log in {self.folder}: {e}") from e
        self._block_rows = block_rows
        self._block = np.zeros((block_rows, self.width))
        self._fill = 0
        self._queue: queue.Queue[np.ndarray | None] = queue.Queue()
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
        r: np.ndarray = self._block[self._fill]
        self._fill += 1
        return r

    def append(self, values: np.ndarray) -> None:
        """Copy one row (width,) into the log (e.g. a :attr:`TickRecord.values`)."""
        self.row()[:] = values

    def _run(self) -> None:
        # Poll and drain: a sleeping thread wakes on its own (no hand-off through a condition
        # variable that the busy tick loop would have to service), and every wake-up writes
        # all queued blocks in one call.
        done = False
        while not done:
            blocks: list[np.ndarray | None] = []
            while True:
                try:
                    blocks.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            if blocks and blocks[-1] is None:
                blocks.pop()
                done = True
            full = [b for b in blocks if b is not None]
            if full:
                data = b"".join(np.ascontiguousarray(b, dtype="<f8").tobytes() for b in full)
                self._file.write(data)
                self._file.flush()
                self.rows_written += sum(len(b) for b in full)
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
    """Read a run's tick log into a dict column name -> (N,) array.

    A torn last row (a process killed mid-write) is left out; :func:`read_log_checked` also
    says how many bytes it dropped.

    Raises:
        DataError: ``folder`` holds no readable tick log (naming the folder and the file).
    """
    return read_log_checked(folder)[0]


def read_log_checked(folder: str | Path) -> tuple[dict[str, np.ndarray], int]:
    """Read a run's tick log and report a torn tail.

    A process killed with SIGKILL can leave ``ticks.bin`` with a partial last row (a size
    that is not a multiple of the row width); those bytes are dropped.

    Args:
        folder: The run folder (``ticks.json`` and ``ticks.bin``).

    Returns:
        (dict column name -> (N,) array of the whole rows, bytes of a torn last row dropped:
        0 for a whole file).

    Raises:
        DataError: a file is missing or unreadable, or ``ticks.json`` names no columns
            (naming the folder and what is allowed).
    """
    folder = Path(folder)
    try:
        header = json.loads((folder / "ticks.json").read_text(encoding="utf-8"))
        raw = (folder / "ticks.bin").read_bytes()
    except OSError as e:
        raise DataError(f"{folder}: not a usoctl run log: {e}") from e
    except (ValueError, RecursionError) as e:  # not UTF-8, not JSON, nested or long numbers
        if isinstance(e, UnicodeDecodeError):
            reason = f"byte {e.object[e.start : e.start + 1]!r} at offset {e.start} is not UTF-8"
        elif isinstance(e, json.JSONDecodeError):
            reason = str(e)
        elif isinstance(e, RecursionError):
            reason = "arrays or objects nested too deeply"
        else:  # int() of more digits than sys.get_int_max_str_digits()
            import sys

            reason = f"a number of more than {sys.get_int_max_str_digits()} digits"
        raise DataError(
            f"{folder / 'ticks.json'}: not a usoctl run log header: not UTF-8 JSON ({reason}); "
            "allowed: the ticks.json written by usoctl run"
        ) from e
    columns = header.get("columns") if isinstance(header, dict) else None
    if not (
        isinstance(columns, list)
        and columns
        and all(isinstance(c, str) for c in columns)
        and len(set(columns)) == len(columns)
    ):
        raise DataError(
            f"{folder / 'ticks.json'}: not a usoctl run log header; allowed: a JSON object "
            'whose "columns" is a non-empty list of distinct column names'
        )
    width = len(columns) * 8
    dropped = len(raw) % width
    rows = np.frombuffer(raw[: len(raw) - dropped], dtype="<f8").reshape(-1, len(columns))
    return {name: rows[:, i] for i, name in enumerate(columns)}, dropped


def new_run_folder(root: str | Path = "runs") -> Path:
    """A new, unique folder under ``root`` named after the local time.

    Raises:
        RunLogError: no new folder could be made (1000 taken, or not writable).
    """
    root = Path(root)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for i in range(1000):
        folder = root / (stamp if i == 0 else f"{stamp}-{i}")
        try:
            folder.mkdir(parents=True, exist_ok=False)
            return folder
        except FileExistsError:
            continue
        except OSError as e:
            raise RunLogError(f"cannot make a run folder under {root}: {e}") from e
    raise RunLogError(f"cannot make a new run folder under {root}: 1000 names for {stamp} taken")
