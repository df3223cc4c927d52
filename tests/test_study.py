"""usoctl study: the study file, seeded cases, the audit, the results table, the report, Dask.

The default set runs cases in this process (as a worker does) and the command line's
``--case N``; the slow set runs a 24-case study on the default local cluster (killed half way
with SIGKILL, interrupted with SIGINT, resumed) and on a separately started ``dask scheduler``
and ``dask worker`` on 127.0.0.1, and holds the tables equal.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from usoctl.cli import main
from usoctl.errors import ConfigError
from usoctl.study import audit
from usoctl.study.cases import draw_case
from usoctl.study.engine import Progress
from usoctl.study.report import wilson, write_report
from usoctl.study.runner import TIMING_COLUMNS, columns, run_case
from usoctl.study.spec import FAULTS, default_study_file, load_study
from usoctl.study.store import ResultStore, deterministic, read_results

#: Edits of the shipped default for quick cases: short lines, one shallow pass, little
#: rotation on the approach.
QUICK = {
    r"^runs = .*": "runs = 24",
    r"^length_mm = .*": "length_mm = [7.0, 9.0]",
    r"^depth_mm = .*": "depth_mm = [0.3, 0.6]",
    r"^passes = .*": "passes = [1, 1]",
    r"^cutting_mm_s = .*": "cutting_mm_s = [6.0, 10.0]",
    r"^heading_deg = .*": "heading_deg = [-3.0, 3.0]",
    r"^tilt_deg = .*": "tilt_deg = [0.0, 2.0]",
    r"^offset_mm = .*": "offset_mm = [-2.0, 2.0]",
}


def study_file(folder: Path, name: str = "study.toml", **edits: str) -> Path:
    """A copy of the shipped default study with the quick edits and ``edits`` (regex of a
    whole line -> its replacement)."""
    text = default_study_file().read_text()
    for pattern, line in {**QUICK, **edits}.items():
        text, n = re.subn(pattern, line, text, count=1, flags=re.M)
        assert n == 1, pattern
    path = folder / name
    path.write_text(text)
    return path


# -- the study file ---------------------------------------------------------------------------


def test_the_shipped_default_study_loads_and_is_package_data():
    study = load_study()
    assert study.runs >= 100 and math.isclose(study.tick_s, 4e-3)
    text = (Path(__file__).parents[1] / "pyproject.toml").read_text()
    assert '"usoctl.study" = ["*.toml"]' in text and '"usoctl.study",' in text


@pytest.mark.parametrize(
    ("pattern", "line", "key", "words"),
    [
        (r"^runs = .*", "runs = -3", "study.runs", "whole number in [1,"),
        (r"^seed = .*", "seed = 2.5", "study.seed", "whole number"),
        (r"^depth_mm = .*", "depth_mm = [2.0, 1.0]", "plan.depth_mm", "empty"),
        (r"^length_mm = .*", "length_mm = [0.0, 5.0]", "plan.length_mm", "> 0"),
        (r"^passes = .*", "passes = [1, 9]", "plan.passes", "out of bounds"),
        (r"^shapes = .*", "shapes = []", "plan.shapes", "non-empty list"),
        (r"^kinds = .*", 'kinds = ["rigid"]', "cell.kinds", "'kinematic', 'elastic'"),
        (
            r"^tick_ms = .*",
            "tick_ms = 4.0\nticks_per_case = 3",
            "study.ticks_per_case",
            "unknown key",
        ),
        (r"^pause_s = .*", "pause_s = [0.2, 1.0]\n[extra]", "extra", "unknown table"),
        (r"^none = .*", "none = -1.0", "faults.none", ">= 0"),
        (r"^bench_cell = .*", 'bench_cell = "nope.toml"', "cell.bench_cell", "'stress'] or a"),
        (r"^tick_ms = .*", "tick_s = 0.004", "study.tick_s", "write 'tick_ms'"),
    ],
)
def test_bad_study_files_are_refused_naming_file_key_and_what_is_allowed(
    tmp_path, capsys, pattern, line, key, words
):
    path = study_file(tmp_path, **{pattern: line})
    with pytest.raises(ConfigError) as e:
        load_study(path)
    text = str(e.value)
    assert str(path) in text and f"[{key}]" in text and words in text, text
    assert main(["study", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"[{key}]" in err, err


def test_all_fault_weights_zero_is_refused(tmp_path):
    edits = {rf"^{name} = .*": f"{name} = 0.0" for name in FAULTS}
    with pytest.raises(ConfigError, match=r"\[faults.none\].*at least one > 0"):
        load_study(study_file(tmp_path, **edits))


# -- cases ------------------------------------------------------------------------------------


def test_a_case_is_a_pure_function_of_seed_and_index(tmp_path):
    study = load_study(study_file(tmp_path))
    forward = [draw_case(study, i) for i in range(study.runs)]
    backward = [draw_case(study, i) for i in reversed(range(study.runs))][::-1]
    assert forward == backward
    other = load_study(study_file(tmp_path, "other.toml", **{r"^seed = .*": "seed = 7"}))
    assert [draw_case(other, i) for i in range(study.runs)] != forward
    # The draws cover the distributions: both shapes and cells, several faults.
    assert {c.shape for c in forward} == {"straight", "curved"}
    assert {c.cell for c in forward} == {"kinematic", "elastic"}
    assert len({c.injection for c in forward}) >= 4
    with pytest.raises(IndexError):
        draw_case(study, study.runs)


# -- one case, its audit, and --case N --------------------------------------------------------


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """A study of the ideal robot with every driver fault (cases in this process)."""
    folder = tmp_path_factory.mktemp("quick")
    weights = {
        r"^none = .*": "none = 1.0",
        r"^stiff_spot = .*": "stiff_spot = 0.0",
        r"^kinds = .*": 'kinds = ["kinematic"]',
    }
    return load_study(study_file(folder, **weights)), folder


#: Cases of the quick study with each fault of the ideal robot: a curved cut with command
#: loss, packet loss, a lost connection, late ticks, a command delay, the operator's pause and
#: abort.
QUICK_CASES = (0, 1, 2, 6, 11, 8, 5)


@pytest.fixture(scope="module")
def quick_rows(quick):
    study, folder = quick
    return [run_case(study, i, folder / f"case_{i}") for i in QUICK_CASES]


def test_cases_run_through_the_public_api_and_the_audit_agrees(quick, quick_rows):
    _, folder = quick
    assert [r["injection"] for r in quick_rows] == [
        "command_loss",
        "packet_loss",
        "connection_lost",
        "late_ticks",
        "command_delay",
        "operator_pause",
        "operator_abort",
    ]
    assert quick_rows[0]["shape"] == "curved"
    for r in quick_rows:
        if r["injection"] == "connection_lost":
            # The robot stopped answering: the run holds (a driver fault), never completes.
            assert r["status"] == "fault" and r["fault"] == "driver_error", r["message"]
            assert r["audit_ticks"] < math.ceil(r["duration_s"] / 4e-3)
        elif r["injection"] == "operator_abort":
            # Retracted out of the kerf, then held: stopped, never completed.
            assert r["status"] == "fault" and r["fault"] == "operator_abort", r["message"]
        else:
            assert r["status"] == "completed", (r["index"], r["message"])
            assert r["rmse_mm"] < 0.01 and abs(r["depth_error_mm"]) < 0.06
        assert r["audit_agrees"] and r["disagreement"] == "", r["disagreement"]
        assert r["audit_ticks"] == r["ticks"] > 100
        assert not any(r[f"violation_{k}_cmd"] for k in audit.KINDS)
        assert not (folder / f"case_{r['index']}").exists()  # the log went with the audit
    lossy = [r for r in quick_rows if r["injection"] in ("packet_loss", "command_loss")]
    assert all(r["injected_ticks"] > 0 for r in lossy)
    # The pause made the program longer than planned (the cut went on after the resume).
    (paused,) = [r for r in quick_rows if r["injection"] == "operator_pause"]
    assert paused["ticks"] * 4e-3 > paused["duration_s"] + 0.5 * paused["pause_s"]


def test_case_n_on_the_command_line_reproduces_an_elastic_cells_row(tmp_path, capsys):
    """A case on the bench cell's elastic plant with the tracker in the loop: the row of
    ``--case 3`` equals the one a worker computes, the simulated true blade is audited too."""
    path = study_file(tmp_path, **{r"^kinds = .*": 'kinds = ["elastic"]'})
    study = load_study(path)
    case = draw_case(study, 3)
    assert (case.cell, case.compensation, case.injection) == ("elastic", "tracker", "packet_loss")
    row = run_case(study, 3, tmp_path / "worker")
    assert row["status"] == "completed" and row["audit_agrees"], row["disagreement"]
    assert 0.0 < row["true_rmse_mm"] < 0.2 and row["true_rmse_mm"] != row["rmse_mm"]
    assert row["audit_keep_out_sim_mm"] is not None
    assert main(["study", str(path), "--out", str(tmp_path), "--case", "3"]) == 0
    printed = json.loads(capsys.readouterr().out)
    folder = tmp_path / "case_3"
    assert (folder / "run" / "ticks.bin").is_file() and (folder / "plan.toml").is_file()
    assert (folder / "case_side.png").is_file() and (folder / "case_top.png").is_file()
    again = {k: v for k, v in printed.items() if k not in TIMING_COLUMNS}
    assert again == {k: v for k, v in row.items() if k not in TIMING_COLUMNS}
    assert main(["study", str(path), "--out", str(tmp_path), "--case", "24"]) == 2
    assert "allowed: 0 to 23" in capsys.readouterr().err


def test_the_audit_is_independent_of_the_run_and_can_fail(quick, tmp_path):
    """The audit of a real log against a plan whose floor is shallower than the one the run
    kept finds the floor crossed, and disagrees with the run's summary."""
    study, _ = quick
    row = run_case(study, 9, tmp_path / "case", keep_log=True)
    assert row["status"] == "completed"
    import usoctl

    plan = usoctl.load_plan(tmp_path / "case" / "plan.toml")
    summary = json.loads((tmp_path / "case" / "run" / "summary.json").read_text())
    cell = usoctl.load_cell()
    found = audit.audit_log(plan, cell, tmp_path / "case" / "run", compensated=False)
    assert audit.compare(found, summary, False) == []
    shallow = dataclasses.replace(
        plan, target_depth=plan.target_depth / 2, pass_depth=plan.target_depth / 2
    )
    crossed = audit.audit_log(shallow, cell, tmp_path / "case" / "run", compensated=False)
    assert crossed["violation_floor_cmd"]
    depth_mm = plan.target_depth * 1e3
    assert crossed["audit_floor_cmd_mm"] == pytest.approx(depth_mm / 2, abs=0.06)
    assert any("audit_floor_cmd_mm" in d for d in audit.compare(crossed, summary, False))
    assert any("completed although" in d for d in audit.compare(crossed, summary, False))


# -- results table, report, progress ----------------------------------------------------------


def test_the_table_skips_done_cases_and_refuses_another_study(quick, tmp_path):
    study, _ = quick
    store = ResultStore(tmp_path, study)
    row = dict.fromkeys(columns())
    row.update(index=3, status="completed", audit_agrees=True, rmse_mm=0.01, wall_s=1.0)
    store.append(row)
    store.close()
    again = ResultStore(tmp_path, study)
    assert again.done() == {3}
    again.close()
    (rows,) = read_results(tmp_path)
    assert rows["rmse_mm"] == 0.01 and rows["audit_agrees"] == 1
    assert "wall_s" not in deterministic([rows])[0]
    other = dataclasses.replace(study, digest="0" * 64)
    with pytest.raises(ConfigError, match="another study file"):
        ResultStore(tmp_path, other)


def test_wilson_interval():
    # 0 of N: the interval is [0, z^2 / (N + z^2)] (the rule of three's neighbour).
    z2 = 1.959963984540054**2
    assert wilson(0, 100) == (0.0, pytest.approx(z2 / (100 + z2)))
    lo, hi = wilson(5, 20)
    assert lo < 5 / 20 < hi
    # Symmetry: k of n and n - k of n mirror about one half.
    lo2, hi2 = wilson(15, 20)
    assert (lo2, hi2) == (pytest.approx(1 - hi), pytest.approx(1 - lo))
    # A textbook value: 1 of 10 -> 0.0179 to 0.4042 (Wilson score, 95 %).
    assert wilson(1, 10) == (pytest.approx(0.01787, abs=1e-4), pytest.approx(0.40415, abs=1e-4))


def _row(index: int, status: str, **values) -> dict:
    """A row of the table with the values of a case that moved (nothing past a limit)."""
    row = dict.fromkeys(columns())
    flags = {f"violation_{k}_{b}": False for k in audit.KINDS for b in ("cmd", "true")}
    row.update(
        index=index,
        status=status,
        cell="kinematic",
        shape="straight",
        injection="none",
        target_depth_mm=1.0,
        audit_agrees=True,
        disagreement="",
        **flags,
    )
    row.update(values)
    return row


def test_report_counts_violations_faults_and_refusals(quick, tmp_path):
    study, _ = quick
    store = ResultStore(tmp_path, study)
    rows = [
        _row(i, "completed", rmse_mm=0.01 * i, depth_mm=1.0 + 0.001 * i, max_depth_mm=1.01)
        for i in range(5)
    ]
    rows[1]["tolerance_breaches"] = "lateral (estimated true); keep_out (estimated true)"
    rows[2]["tolerance_breaches"] = "lateral (estimated true)"
    rows += [
        _row(
            5,
            "fault",
            fault="fixture_violation",
            violation_keep_out_true=True,
            audit_keep_out_true_mm=0.12,
            injection="stiff_spot",
        ),
        _row(6, "fault", fault="driver_error", injection="connection_lost"),
        _row(7, "refused", fault="plan_refused", reason="plan_refused: joint limit"),
        _row(8, "invalid", reason="invalid plan: line.end_mm"),
        _row(
            9,
            "fault",
            fault="fixture_violation",
            violation_keep_out_true=True,
            audit_keep_out_true_mm=0.15,
            audit_agrees=False,
            disagreement="a finding",
        ),
    ]
    for row in rows:
        store.append(row)
    store.close()
    text = write_report(tmp_path, "quick.toml").read_text()
    # 8 cases moved: 0 of 8 commanded (upper bound 32.44 %), 2 of 8 true blades past the
    # keep-out (Wilson 7.15 % to 59.07 %).
    assert "| commanded | floor | 0 of 8 | 0.00 % | 0.00 % to 32.44 % |" in text
    lo, hi = wilson(2, 8)
    assert f"| keep_out | 2 of 8 | 25.00 % | {100 * lo:.2f} % to {100 * hi:.2f} % |" in text
    assert "| fixture_violation | 2 |" in text and "| driver_error | 1 |" in text
    assert (
        "| plan_refused: joint limit | 1 |" in text and "| invalid plan: line.end_mm | 1 |" in text
    )
    assert "disagrees with the run's own summary in 1 of 8" in text and "case 9: a finding" in text
    assert "2 of 5 completed cases left a tolerance" in text
    assert "| lateral (estimated true) | 2 |" in text
    assert "| keep_out (estimated true) | 1 |" in text
    # The worst case first, with the command that reruns it.
    worst = text.split("## Worst cases")[1].splitlines()[4]
    assert (
        worst.startswith("| 9 | 0.1500 | fault |") and "`usoctl study quick.toml --case 9`" in worst
    )
    assert (tmp_path / "accuracy.png").stat().st_size > 1000


def test_progress_line_is_one_line_per_update_off_a_terminal(tmp_path):
    out = (tmp_path / "progress.txt").open("w")
    progress = Progress(total=4, done=1, out=out, every_s=0.0)
    progress.case_done()
    progress.case_done()
    progress.update(final=True)
    out.close()
    lines = (tmp_path / "progress.txt").read_text().splitlines()
    assert len(lines) == 3 and "\r" not in "".join(lines)
    assert lines[0].startswith("study: 2/4 cases,") and "s left" in lines[0]
    assert lines[-1].startswith("study: 3/4 cases,")


# -- Dask: local cluster (killed, interrupted, resumed) and a separate scheduler --------------


def _rows(folder: Path) -> int:
    path = folder / "results.sqlite"
    if not path.is_file():
        return 0
    try:
        with sqlite3.connect(path, timeout=5.0) as db:
            return int(db.execute("SELECT COUNT(*) FROM cases").fetchone()[0])
    except sqlite3.Error:
        return 0


def _study_process(args: list[str]) -> subprocess.Popen:
    """``usoctl study ARGS`` in its own process group, with SIGINT as a terminal gives it."""
    return subprocess.Popen(
        [sys.executable, "-m", "usoctl", "study", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _stop_when(proc: subprocess.Popen, folder: Path, rows: int, sig: int) -> None:
    deadline = time.monotonic() + 240
    while _rows(folder) < rows:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.2)
    os.killpg(proc.pid, sig)


@pytest.fixture(scope="module")
def dask_scheduler(tmp_path_factory):
    """A separately started ``dask scheduler`` and ``dask worker`` (2 processes) on
    127.0.0.1; yields the scheduler's address and the worker command's process id."""
    folder = tmp_path_factory.mktemp("dask")
    file = folder / "scheduler.json"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    scheduler = subprocess.Popen(
        [
            *dask,
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--no-dashboard",
            "--scheduler-file",
            str(file),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not file.is_file():
            assert time.monotonic() < deadline and scheduler.poll() is None
            time.sleep(0.2)
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_worker",
                address,
                "--nworkers",
                "2",
                "--nthreads",
                "1",
                "--host",
                "127.0.0.1",
                "--no-dashboard",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        yield address, worker.pid
    finally:
        for proc in (worker, scheduler):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.slow
def test_killed_and_resumed_study_equals_one_on_a_separate_dask_cluster(tmp_path, dask_scheduler):
    # The ideal robot with every driver fault (the elastic cell's determinism: --case above).
    path = study_file(tmp_path, **{r"^kinds = .*": 'kinds = ["kinematic"]'})
    remote, local = tmp_path / "remote", tmp_path / "local"
    # The separate cluster loses a worker process a quarter way (its nanny starts another;
    # Dask runs the lost worker's case again).
    address, worker_pid = dask_scheduler
    remote_run = _study_process([str(path), "--out", str(remote), "--scheduler", address])
    deadline = time.monotonic() + 240
    while _rows(remote) < 6:
        assert remote_run.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    workers = psutil.Process(worker_pid).children(recursive=True)
    busy = [p for p in workers if "multiprocessing" in " ".join(p.cmdline())]
    assert busy, [p.cmdline() for p in workers]
    busy[0].kill()
    _, err = remote_run.communicate(timeout=600)
    assert remote_run.returncode == 0, err[-2000:]
    assert "24 cases run, 0 already done, of 24" in err
    # The local cluster: killed (SIGKILL, the whole process group) a quarter way, then
    # interrupted (SIGINT, as Ctrl-C) half way, then resumed to the end.
    first = _study_process([str(path), "--out", str(local)])
    _stop_when(first, local, 6, signal.SIGKILL)
    first.communicate(timeout=60)
    killed_at = _rows(local)
    second = _study_process([str(path), "--out", str(local)])
    _stop_when(second, local, 12, signal.SIGINT)
    _, err = second.communicate(timeout=120)
    assert second.returncode == 1 and "interrupted; rerun the same command" in err, err
    interrupted_at = _rows(local)
    assert 6 <= killed_at and 12 <= interrupted_at < 24
    last = subprocess.run(
        [sys.executable, "-m", "usoctl", "study", str(path), "--out", str(local)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert last.returncode == 0, last.stderr[-2000:]
    assert "already done, of 24" in last.stderr
    assert f"{24 - interrupted_at} cases run, {interrupted_at} already done" in last.stderr
    a, b = read_results(remote), read_results(local)
    assert [r["index"] for r in a] == list(range(24))
    assert deterministic(a) == deterministic(b)
    assert all(r["audit_agrees"] for r in a), [r["disagreement"] for r in a]
    assert {r["worker"].rsplit(":", 1)[0] for r in a} and len({r["worker"] for r in b}) >= 2
    assert (local / "report.md").is_file() and (remote / "report.md").is_file()


@pytest.mark.parametrize(
    ("kwargs", "key", "flags", "words"),
    [
        ({"workers": 0}, "workers", ["--workers", "0"], "0 not allowed"),
        (
            {"workers": 2, "scheduler": "tcp://127.0.0.1:1"},
            "workers",
            ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
            "a scheduler has its own workers",
        ),
        (
            {"scheduler": "tcp://127.0.0.1:1", "scheduler_file": "s.json"},
            "scheduler_file",
            None,  # argparse refuses the pair before the study (a mutually exclusive group)
            "exclude each other",
        ),
    ],
)
def test_bad_cluster_arguments_are_refused_in_the_studys_words_and_the_cli_names_the_flag(
    tmp_path, capsys, kwargs, key, flags, words
):
    from usoctl.study.engine import make_client

    with pytest.raises(ConfigError) as info:
        make_client(**kwargs)
    assert info.value.key == key and words in str(info.value)
    assert "--" not in str(info.value)  # the library's words, not the command line's
    if flags is not None:
        code = main(["study", "--out", str(tmp_path / "out"), *flags])
        err = capsys.readouterr().err
        assert code == 2 and "error: --workers: " in err and words in err
