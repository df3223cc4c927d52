"""``usoctl replay LOG`` (a completed, a stopped, a killed run; bad input), the torn tail of a
tick log (``read_log_checked``) and ``usoctl analyze`` of a run folder."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scenes import write_short_constraint_set

from usoctl.cli import main
from usoctl.drivers import KinematicPlant
from usoctl.engine.loop import ControlLoop
from usoctl.errors import DataError
from usoctl.motion import Phase
from usoctl.plan import load_plan
from usoctl.records.runlog import TickLogWriter, read_log, read_log_checked, tick_columns
from usoctl.records.summary import summarize
from usoctl.runtime.cut import CutSetup, build_cut
from usoctl.sim.fri_process import child_env

TICK_S = 5e-3


@pytest.fixture(scope="module")
def completed_run(tmp_path_factory) -> tuple[Path, dict]:
    """A short cut run by ``usoctl run --json --tick-ms 5``: (its run folder, its summary)."""
    root = tmp_path_factory.mktemp("completed")
    plan = root / "short.toml"
    write_short_constraint_set(plan)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["run", str(plan), "--log", str(root / "log"), "--json", "--tick-ms", "5"])
    assert code == 0
    return root / "log", json.loads(out.getvalue())


def replay_json(capsys, *args: str) -> tuple[int, dict]:
    code = main(["replay", *args, "--json"])
    out = capsys.readouterr().out
    return code, json.loads(out)


def events_of(report: dict, kind: str) -> list[tuple[float, str]]:
    return [(e["t_s"], e["value"]) for e in report["timeline"]["events"] if e["kind"] == kind]


def killed_copy(folder: Path, dest: Path, rows: int, extra: int) -> Path:
    """A copy of a run folder as a SIGKILL leaves it: no summary.json, ``rows`` whole rows and
    ``extra`` bytes of a torn last row."""
    shutil.copytree(folder, dest)
    (dest / "summary.json").unlink()
    width = len(json.loads((dest / "ticks.json").read_text())["columns"]) * 8
    os.truncate(dest / "ticks.bin", rows * width + extra)
    return dest


# -- the torn tail of a tick log ------------------------------------------------------------


def test_read_log_checked_drops_and_counts_a_torn_last_row(tmp_path):
    cols = tick_columns(7, ["depth_floor"])
    rows = np.random.default_rng(3).normal(size=(12, len(cols)))
    writer = TickLogWriter(tmp_path, cols, block_rows=5)
    for r in rows:
        writer.append(r)
    writer.close()
    ticks, dropped = read_log_checked(tmp_path)
    assert dropped == 0 and ticks["t_s"].size == 12
    with open(tmp_path / "ticks.bin", "ab") as f:
        f.write(np.full(len(cols), 7.0).tobytes()[:21])
    ticks, dropped = read_log_checked(tmp_path)
    assert dropped == 21
    for i, name in enumerate(cols):
        np.testing.assert_array_equal(ticks[name], rows[:, i])
        np.testing.assert_array_equal(read_log(tmp_path)[name], rows[:, i])


@pytest.mark.parametrize("header", ['{"columns": []}', '["t_s"]', '{"columns": ["a", "a"]}'])
def test_read_log_refuses_a_header_without_columns(tmp_path, header):
    (tmp_path / "ticks.json").write_text(header)
    (tmp_path / "ticks.bin").write_bytes(b"")
    with pytest.raises(DataError, match=r"ticks\.json: not a usoctl run log.*allowed"):
        read_log_checked(tmp_path)


# -- a completed run ------------------------------------------------------------------------


def test_replay_of_a_completed_run(completed_run, capsys):
    folder, summary = completed_run
    code, r = replay_json(capsys, str(folder))
    assert code == 0
    assert r["status"] == "completed" and r["notes"] == []
    s = r["summary"]
    assert s["source"] == "summary.json" and s["completed"] is True
    for key in ("fault", "fault_message", "rmse_mm", "depth_mm", "length_mm", "kerf_length_mm"):
        assert s[key] == summary[key], key
    assert s["edge_max_depth_mm"] == summary["edge_max_depth_mm"]
    assert s["floor_violation_mm"] == summary["floor_violation_mm"] == 0.0
    assert s["ticks"] == summary["ticks"]
    assert s["duration_s"] == pytest.approx(summary["ticks"] * TICK_S, abs=1e-9)
    # The metrics recomputed from the log equal the run's.
    for key in ("rmse_mm", "max_lateral_mm", "depth_mm", "max_depth_mm", "length_mm", "time_s"):
        assert r["metrics"][key] == pytest.approx(summary[key], abs=1e-9), key
    assert r["plan"] == summary["plan"]
    # The timeline: the phases in program order, the generator on for insertion and cut.
    phases = [v for _, v in events_of(r, "phase")]
    assert phases == ["approach", "insert", "cut", "retract", "done"]
    starts = dict((v, t) for t, v in events_of(r, "phase"))
    assert [e.get("pass") for e in r["timeline"]["events"] if e["kind"] == "phase"] == [
        None,
        1,
        1,
        1,
        None,
    ]
    gen = events_of(r, "generator")
    assert [v for _, v in gen] == ["on", "off"]
    assert gen[0][0] == starts["insert"] and gen[1][0] == starts["retract"]
    for (t, v), logged in zip(gen, summary["generator"], strict=True):
        assert v == ("on" if logged["on"] else "off")
        assert t == pytest.approx(logged["t_s"], abs=TICK_S + 1e-9)
    events = r["timeline"]["events"]
    states = [(e["value"], e.get("reason")) for e in events if e["kind"] == "state"]
    assert states == [("running", None), ("done", "program end")]
    assert r["timeline"]["pauses"] == []
    end = r["timeline"]["events"][-1]
    assert end["kind"] == "end" and end["value"] == "completed"
    assert end["t_s"] == pytest.approx(s["duration_s"])


def test_replay_text_of_a_completed_run(completed_run, capsys):
    folder, summary = completed_run
    assert main(["replay", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "status                     completed" in out
    assert "figures from               summary.json" in out
    assert f"ticks                      {summary['ticks']}" in out
    assert "generator on" in out and "phase cut (pass 1)" in out and "end completed" in out
    assert "metrics (recomputed from the logged tip track)" in out


def test_replay_plot_writes_the_plots_of_run(completed_run, tmp_path, capsys):
    folder, _ = completed_run
    code, r = replay_json(capsys, str(folder), "--plot", str(tmp_path / "plots"))
    assert code == 0
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["cut_side.png", "cut_top.png"]  # the names usoctl run --plot writes
    assert sorted(Path(p).name for p in r["plots"]) == names
    for p in r["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Not into a file; nothing is read before the flag is checked.
    file = tmp_path / "file.png"
    file.write_text("")
    assert main(["replay", str(folder), "--plot", str(file)]) == 2
    assert "--plot" in capsys.readouterr().err


# -- a stopped run --------------------------------------------------------------------------


def run_paused_then_aborted(folder: Path, plan_path: Path) -> tuple[CutSetup, dict]:
    """A short cut on the kinematic plant, logged as ``run_cut`` logs it: paused 20 ticks into
    the cut, resumed 80 ticks later, aborted 80 ticks after that. Returns (setup, summary)."""
    plan = load_plan(plan_path)
    setup = build_cut(plan, tick_s=TICK_S)
    ctrl = setup.controller
    meta = {"plan": plan.summary_dict(), "tick_s": ctrl.dt, "robot": "kinematic"}
    log = TickLogWriter(folder, tick_columns(setup.robot.nq, ctrl.fixture_names), meta=meta)
    loop = ControlLoop(setup.robot, ctrl, KinematicPlant(), setup.program, log)
    seg = next(s for s in setup.program.segments if s.phase == Phase.CUT)
    cut = round(seg.t0 / ctrl.dt)
    requests = {
        cut + 20: lambda: loop.procedure.request_pause(),
        cut + 100: lambda: loop.procedure.request_resume(),
        cut + 180: lambda: loop.procedure.request_abort("test abort"),
    }
    loop.before_tick = lambda k: requests[k]() if k in requests else None
    try:
        result = loop.run(setup.cell.home)
    finally:
        log.close()
    summary = summarize(plan, setup.program, ctrl.dt, result, folder, setup.robot)
    (folder / "summary.json").write_text(json.dumps(summary, indent=1))
    return setup, summary


def test_replay_of_a_paused_then_aborted_run(tmp_path, capsys):
    plan_path = tmp_path / "short.toml"
    write_short_constraint_set(plan_path, length_mm=12.0)
    folder = tmp_path / "log"
    _, summary = run_paused_then_aborted(folder, plan_path)
    assert not summary["completed"] and "test abort" in summary["fault_message"]
    code, r = replay_json(capsys, str(folder))
    assert code == 1
    assert r["status"] == "stopped"
    s = r["summary"]
    assert s["completed"] is False and s["fault"] == summary["fault"]
    assert s["fault_message"] == summary["fault_message"]
    states = [e for e in r["timeline"]["events"] if e["kind"] == "state"]
    assert [e["value"] for e in states] == [
        "running",
        "pausing",
        "paused",
        "resuming",
        "running",
        "aborting",
        "retracting",
        "held",
    ]
    # Every change after the start carries the reason of summary.json's transition.
    assert [e.get("reason") for e in states[1:]] == [p["reason"] for p in summary["procedure"]]
    for e, p in zip(states[1:], summary["procedure"], strict=True):
        assert e["t_s"] == pytest.approx(p["t_s"], abs=1e-9)
    pauses = r["timeline"]["pauses"]
    assert len(pauses) == 1
    assert pauses[0]["start_s"] == states[1]["t_s"] and pauses[0]["end_s"] == states[3]["t_s"]
    assert pauses[0]["duration_s"] == pytest.approx(80 * TICK_S, abs=1e-9)
    # The generator: off during the pause, on again after the resume, off at the abort.
    gen = events_of(r, "generator")
    assert [v for _, v in gen] == ["on", "off", "on", "off"]
    assert gen[1][0] == states[1]["t_s"] and gen[2][0] == states[3]["t_s"]
    assert gen[3][0] == states[5]["t_s"]
    end = r["timeline"]["events"][-1]
    assert (end["kind"], end["value"]) == ("end", summary["fault"])
    assert end["t_s"] == states[-1]["t_s"]  # held: the loop ended on it (no tick logged)
    assert "test abort" in end["reason"]
    # As text.
    assert main(["replay", str(folder)]) == 1
    out = capsys.readouterr().out
    assert f"STOPPED: {summary['fault']}" in out
    assert "state aborting: test abort" in out and "pauses:" in out


# -- a killed run ---------------------------------------------------------------------------


def test_replay_of_a_killed_run_with_a_torn_last_row(completed_run, tmp_path, capsys):
    folder, summary = completed_run
    killed = killed_copy(folder, tmp_path / "killed", rows=600, extra=37)
    code, r = replay_json(capsys, str(killed))
    assert code == 1
    assert r["status"] == "killed"
    note = "killed: no summary; log readable up to t = 3.000 s"
    note += "; a torn last row (37 bytes) was dropped"
    assert r["notes"] == [note]
    s = r["summary"]
    assert s["source"] == "log (killed: no summary)"
    assert s["completed"] is False and s["fault"] is None
    assert s["ticks"] == 600 and s["duration_s"] == pytest.approx(600 * TICK_S)
    assert s["kerf_length_mm"] is None and s["edge_max_depth_mm"] is None
    assert s["floor_violation_mm"] == 0.0
    # The metrics of the part of the cut the log holds (the cut was under way at 3 s).
    assert s["rmse_mm"] == r["metrics"]["rmse_mm"] and s["rmse_mm"] <= 1e-3
    assert 0.0 < r["metrics"]["length_mm"] < summary["length_mm"]
    end = r["timeline"]["events"][-1]
    assert (end["t_s"], end["kind"], end["value"]) == (pytest.approx(3.0), "end", "killed")
    assert [v for _, v in events_of(r, "phase")] == ["approach", "insert", "cut"]
    assert main(["replay", str(killed)]) == 1
    out = capsys.readouterr().out
    assert note in out and "KILLED" in out and "kerf length (blade edge)   n/a" in out


def test_replay_of_a_killed_run_without_a_row(completed_run, tmp_path, capsys):
    folder, _ = completed_run
    killed = killed_copy(folder, tmp_path / "killed", rows=0, extra=0)
    code, r = replay_json(capsys, str(killed))
    assert code == 1
    assert r["notes"] == ["killed: no summary; no tick in the log"]
    assert r["summary"]["ticks"] == 0 and r["timeline"]["events"][-1]["t_s"] is None


#: ``usoctl run`` of a short cut, paced to the wall clock (4 s), logging to argv[2].
RUN_CHILD = """
import sys
from usoctl.cli import main
sys.exit(main(["run", sys.argv[1], "--log", sys.argv[2], "--quiet", "--realtime",
               "--tick-ms", "5"]))
"""


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_replay_after_sigkill_of_usoctl_run(tmp_path, capsys):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    folder = tmp_path / "log"
    proc = subprocess.Popen(
        [sys.executable, "-c", RUN_CHILD, str(plan), str(folder)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
    )
    try:
        deadline = time.monotonic() + 120.0
        rows = 0
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
            if (folder / "ticks.bin").exists() and (folder / "ticks.json").exists():
                rows = read_log(folder)["t_s"].size
                if rows >= 200:
                    break
        assert proc.poll() is None and rows >= 200, "the run ended (or never logged) first"
        proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, err
    assert not (folder / "summary.json").exists()
    ticks, dropped = read_log_checked(folder)
    n = ticks["t_s"].size
    width = len(ticks) * 8
    assert n * width + dropped == (folder / "ticks.bin").stat().st_size
    code, r = replay_json(capsys, str(folder))
    assert code == 1 and r["status"] == "killed"
    note = f"killed: no summary; log readable up to t = {n * TICK_S:.3f} s"
    if dropped:
        note += f"; a torn last row ({dropped} bytes) was dropped"
    assert r["notes"] == [note]
    assert r["summary"]["ticks"] == n
    np.testing.assert_allclose(ticks["t_s"], TICK_S * np.arange(1, n + 1), atol=1e-9)


# -- bad input ------------------------------------------------------------------------------


def _plan_header(folder: Path, **changes) -> None:
    header = json.loads((folder / "ticks.json").read_text())
    header["plan"].update(changes)
    (folder / "ticks.json").write_text(json.dumps(header))


@pytest.mark.parametrize(
    ("make", "names"),
    [
        (lambda d: d / "missing", ["missing", "does not exist", "allowed"]),
        (lambda d: d / "summary.json", ["summary.json", "not a folder", "allowed"]),
        (lambda d: d / "empty", ["empty", "no ticks.json", "allowed"]),
        (lambda d: d / "nobin", ["nobin", "no ticks.bin", "allowed"]),
        (lambda d: d / "badjson", ["ticks.json", "allowed"]),
        (lambda d: d / "noplan", ["ticks.json", "no plan", "allowed"]),
        (lambda d: d / "badnormal", ["ticks.json", "normal", "make no line", "allowed"]),
        (lambda d: d / "baddepth", ["ticks.json", "target_depth_mm", "-1", "> 0"]),
        (lambda d: d / "badsummary", ["summary.json", "not a JSON object", "allowed"]),
    ],
    ids=[
        "missing",
        "file",
        "empty",
        "no-bin",
        "bad-json",
        "no-plan",
        "bad-normal",
        "bad-depth",
        "bad-summary",
    ],
)
def test_bad_log_exits_2_with_one_line(completed_run, tmp_path, capsys, make, names):
    folder, _ = completed_run
    shutil.copy(folder / "summary.json", tmp_path / "summary.json")
    (tmp_path / "empty").mkdir()
    for name in ("nobin", "badjson", "noplan", "badnormal", "baddepth", "badsummary"):
        shutil.copytree(folder, tmp_path / name)
    (tmp_path / "nobin" / "ticks.bin").unlink()
    (tmp_path / "badjson" / "ticks.json").write_text("{oops")
    header = json.loads((folder / "ticks.json").read_text())
    del header["plan"]
    (tmp_path / "noplan" / "ticks.json").write_text(json.dumps(header))
    _plan_header(tmp_path / "badnormal", normal=[0.0, 0.0, 0.0])
    _plan_header(tmp_path / "baddepth", target_depth_mm=-1)
    (tmp_path / "badsummary" / "summary.json").write_text("[1, 2]")
    path = make(tmp_path)
    assert main(["replay", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    err = captured.err
    assert err.count("\n") == 1 and err.startswith("usoctl replay: error: ")
    assert "Traceback" not in err
    for name in names:
        assert name in err, (name, err)


def test_bad_log_from_the_console_has_no_traceback(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "usoctl", "replay", str(tmp_path)],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "no ticks.json" in out.stderr
    assert "Traceback" not in out.stderr


# -- usoctl analyze of a run folder ---------------------------------------------------------


def test_analyze_reads_a_run_folder_with_its_plan(completed_run, capsys):
    folder, summary = completed_run
    assert main(["analyze", str(folder), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["name"] == "log" and "usoctl run log" in m["source"]
    assert m["samples"] == summary["ticks"]
    for key in ("rmse_mm", "depth_mm", "max_depth_mm", "length_mm", "time_s"):
        assert m[key] == pytest.approx(summary[key], abs=1e-9), key


def test_analyze_run_folder_with_the_plan_on_the_command_line(completed_run, tmp_path, capsys):
    folder, summary = completed_run
    plan = summary["plan"]
    line = ["--start", ",".join(map(str, plan["entry_mm"])), "--end"]
    line += [",".join(map(str, plan["end_mm"])), "--normal", ",".join(map(str, plan["normal"]))]
    killed = killed_copy(folder, tmp_path / "killed", rows=600, extra=11)
    argv = ["analyze", str(folder), str(killed), *line, "--target-depth", "1", "--json"]
    assert main([*argv, "--plot", str(tmp_path / "plots")]) == 0
    r = json.loads(capsys.readouterr().out)
    full, part = r["trials"]
    assert full["rmse_mm"] == pytest.approx(summary["rmse_mm"], abs=1e-9)
    assert part["samples"] == 600 and "a torn last row (11 bytes) was dropped" in part["source"]
    assert {p.name for p in (tmp_path / "plots").iterdir()} >= {"log_side.png", "killed_top.png"}


def test_analyze_still_refuses_a_folder_that_is_no_run_log(tmp_path, capsys):
    line = ["--start", "0,0,0", "--end", "10,0,0", "--normal", "0,0,1", "--target-depth", "1"]
    assert main(["analyze", str(tmp_path), *line]) == 2
    assert str(tmp_path) in capsys.readouterr().err
