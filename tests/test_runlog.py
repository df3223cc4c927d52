"""The run log (usoctl.records.runlog): the binary tick log, its reader, a log cut by SIGKILL."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from usoctl.errors import DataError
from usoctl.records.runlog import TickLogWriter, read_log, tick_columns
from usoctl.sim.fri_process import child_env

FIXTURES = ["bone_keep_out", "line_corridor", "depth_floor", "blade_orientation"]


def write_rows(writer: TickLogWriter, rows: np.ndarray) -> None:
    """Fill ``rows`` (N, width) into the writer, one :meth:`TickLogWriter.row` at a time."""
    for values in rows:
        writer.row()[:] = values


def random_rows(n: int, width: int, seed: int = 0) -> np.ndarray:
    """Distinct test rows (N, width): column 0 is an increasing time, the rest random."""
    rows = np.random.default_rng(seed).normal(size=(n, width))
    rows[:, 0] = 1e-3 * np.arange(1, n + 1)
    return rows


def test_tick_columns():
    cols = tick_columns(7, FIXTURES)
    assert cols[:5] == ["t_s", "phase", "pass", "status", "tick_us"]
    assert cols[5] == "q_cmd_1" and cols[11] == "q_cmd_7"
    assert cols[12] == "q_meas_1" and cols[18] == "q_meas_7"
    assert cols[19:22] == ["target_x_m", "target_y_m", "target_z_m"]
    assert [c for c in cols if c.startswith("margin_")] == [f"margin_{f}" for f in FIXTURES]
    assert cols[-3:] == ["floor_margin_meas_m", "state", "generator"]
    assert len(cols) == len(set(cols)) == 5 + 14 + 9 + len(FIXTURES) + 3


@pytest.mark.parametrize(("n", "block"), [(23, 7), (21, 7), (0, 7), (1, 100), (250, 100)])
def test_round_trip(tmp_path: Path, n: int, block: int):
    cols = tick_columns(7, FIXTURES)
    rows = random_rows(n, len(cols))
    writer = TickLogWriter(tmp_path / "run", cols, block_rows=block, meta={"tick_s": 1e-3})
    write_rows(writer, rows)
    writer.close()
    assert writer.rows_written == n
    header = json.loads((tmp_path / "run" / "ticks.json").read_text())
    assert header["columns"] == cols
    assert header["tick_s"] == 1e-3
    assert "little-endian" in header["format"]
    assert (tmp_path / "run" / "ticks.bin").stat().st_size == n * len(cols) * 8
    log = read_log(tmp_path / "run")
    assert list(log) == cols
    for i, name in enumerate(cols):
        assert log[name].shape == (n,)
        np.testing.assert_array_equal(log[name], rows[:, i])


def test_rows_are_little_endian_float64(tmp_path: Path):
    cols = ["a", "b"]
    writer = TickLogWriter(tmp_path, cols, block_rows=2)
    write_rows(writer, np.array([[1.0, -2.5], [3.0, 1e300]]))
    writer.close()
    raw = (tmp_path / "ticks.bin").read_bytes()
    np.testing.assert_array_equal(np.frombuffer(raw, dtype="<f8"), [1.0, -2.5, 3.0, 1e300])


@pytest.mark.parametrize("extra", [1, 8, 13, 8 * 33 - 1])
def test_partial_last_row_is_ignored(tmp_path: Path, extra: int):
    cols = tick_columns(7, FIXTURES)
    assert extra < len(cols) * 8
    rows = random_rows(30, len(cols), seed=1)
    writer = TickLogWriter(tmp_path, cols, block_rows=8)
    write_rows(writer, rows)
    writer.close()
    # A row cut short mid-write (a killed process): ``extra`` bytes of the next row.
    partial = np.full(len(cols), 99.0).astype("<f8").tobytes()[:extra]
    with open(tmp_path / "ticks.bin", "ab") as f:
        f.write(partial)
    log = read_log(tmp_path)
    assert log["t_s"].size == 30
    for i, name in enumerate(cols):
        np.testing.assert_array_equal(log[name], rows[:, i])


def test_full_blocks_are_on_disk_before_close(tmp_path: Path):
    cols = ["t_s", "x"]
    block = 10
    writer = TickLogWriter(tmp_path, cols, block_rows=block)
    rows = random_rows(2 * block + 3, 2)
    write_rows(writer, rows)
    # The 21st row() call handed the 2nd block to the writer; wait for the thread.
    deadline = time.monotonic() + 5.0
    while writer.rows_written < block and time.monotonic() < deadline:
        time.sleep(0.005)
    assert writer.rows_written >= block
    log = read_log(tmp_path)
    n = log["t_s"].size
    assert n in (block, 2 * block)  # whole blocks only, flushed without close()
    np.testing.assert_array_equal(log["x"], rows[:n, 1])
    writer.close()
    np.testing.assert_array_equal(read_log(tmp_path)["x"], rows[:, 1])


def test_read_log_errors(tmp_path: Path):
    with pytest.raises(DataError, match="not a usoctl run log"):
        read_log(tmp_path / "missing")
    (tmp_path / "ticks.json").write_text("{not json")
    (tmp_path / "ticks.bin").write_bytes(b"")
    with pytest.raises(DataError, match="not a usoctl run log"):
        read_log(tmp_path)


#: Runs the default cut (55k ticks, ~15-20 s) on the kinematic plant, logging to argv[1],
#: printing "start" before the loop and the program time at every progress call.
CHILD = """
import sys
from pathlib import Path
from usoctl.plan import load_plan
from usoctl.runtime.cut import build_cut, make_driver
from usoctl.runtime.run import run_cut
setup = build_cut(load_plan())
driver = make_driver("kinematic", setup)
print("start", flush=True)
run_cut(setup, driver, Path(sys.argv[1]),
        progress=lambda t, duration, phase: print(f"{t:.6f}", flush=True))
print("done", flush=True)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_log_survives_sigkill(tmp_path: Path):
    folder = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(folder)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env=child_env(),
    )
    guard = threading.Timer(180.0, proc.kill)  # never leave a child behind
    guard.start()
    try:
        first = proc.stdout.readline()
        assert first.strip() == "start", (first, proc.stderr.read() if proc.poll() else "")
        time.sleep(1.5)
        bin_path = folder / "ticks.bin"
        width = len(json.loads((folder / "ticks.json").read_text())["columns"]) * 8
        # The envelope preflight rehearses the whole program first (~10-30 s); on a loaded
        # machine, wait (at most 90 s more) for a few blocks to be written.
        deadline = time.monotonic() + 90.0
        while bin_path.stat().st_size < 300 * width and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "the child ended before the kill"
        size_before = bin_path.stat().st_size
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate(timeout=30)
    finally:
        guard.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    lines = out.split()
    assert "done" not in lines
    assert not (folder / "summary.json").exists()
    progress_t = [float(x) for x in lines]
    assert progress_t, "no progress printed"

    header = json.loads((folder / "ticks.json").read_text())
    assert header["columns"] == tick_columns(7, FIXTURES)
    assert header["tick_s"] == 1e-3
    log = read_log(folder)
    t = log["t_s"]
    assert t.size >= 300
    assert t.size >= size_before // width  # nothing lost that was on disk before the kill
    assert t.size * width <= bin_path.stat().st_size
    # Ticks in order, none missing, none repeated: t = (k + 1) dt.
    np.testing.assert_allclose(t, 1e-3 * np.arange(1, t.size + 1), rtol=0, atol=1e-9)
    assert np.all(np.diff(t) > 0)
    # Up to near the kill: at most a block (0.1 s) plus the writer's lag behind the last
    # progress line the child printed (the loop runs ~10x faster than real time here, so
    # 1.5 s of program time is ~0.15 s of wall time).
    assert t[-1] >= max(progress_t) - 1.5
    assert np.all(np.isfinite(log["q_cmd_1"]))
    assert set(np.unique(log["phase"])) <= {0.0, 1.0, 2.0, 3.0, 4.0, 5.0}
