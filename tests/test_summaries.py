"""Honest summaries: the run table puts the kerf cut by the edge beside the tip's executed
length and says what a deadline miss means on its clock, replay explains its empty depth
bins, and progress piped to a file is one short line per step."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from usoctl.analysis.metrics import compute_metrics
from usoctl.analysis.report import bins_beyond_the_tip
from usoctl.cli import main
from usoctl.cli.progress import Progress

ROOT = Path(__file__).resolve().parent.parent
SHORT_CUT = ROOT / "examples" / "short_cut.toml"


@pytest.fixture(scope="module")
def piped_run(tmp_path_factory) -> tuple[Path, str, str]:
    """``usoctl run examples/short_cut.toml --tick-ms 5`` with stdout and stderr piped:
    (the run folder, stdout, stderr)."""
    folder = tmp_path_factory.mktemp("summaries") / "run"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["run", str(SHORT_CUT), "--log", str(folder), "--tick-ms", "5"])
    assert code == 0
    return folder, out.getvalue(), err.getvalue()


def test_piped_progress_is_one_short_line_per_phase(piped_run):
    _, _, err = piped_run
    assert "\r" not in err
    lines = err.splitlines()
    assert all(len(line) <= 200 for line in lines), max(map(len, lines))
    phases = [line.split()[-1] for line in lines if line.startswith("[")]
    assert phases == ["approach", "insert", "cut", "retract"]


def test_the_run_table_gives_the_kerf_beside_the_executed_length(piped_run):
    folder, out, _ = piped_run
    summary = json.loads((folder / "summary.json").read_text())
    rows = dict(line.split("  ", 1) for line in out.splitlines() if "  " in line)
    rows = {k.strip(): v.strip() for k, v in rows.items()}
    assert rows["executed length (tip, in the bone)"] == f"{summary['length_mm']:.2f} mm"
    assert rows["kerf length (blade edge)"].startswith(f"{summary['kerf_length_mm']:.2f} mm (")
    misses = rows["deadline misses"]
    assert misses.startswith(f"{summary['deadline_misses']} of {summary['ticks']} ticks")
    if summary["deadline_misses"]:
        assert "simulated clock" in misses


def test_replay_explains_the_empty_bins_near_the_line_ends(piped_run, capsys):
    folder, _, _ = piped_run
    assert main(["replay", str(folder), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)["metrics"]
    # 10 mm line, 1 mm bins, the tip 3.2 mm (half the 6.4 mm edge) inside each end.
    assert (m["bins"], m["empty_bins"]) == (10, 6)
    assert (m["empty_bins_beyond_the_tip"], m["empty_bins_within_reach"]) == (6, 0)
    assert main(["replay", str(folder)]) == 0
    text = capsys.readouterr().out
    assert "4 of 10 depth bins hold a tip sample; the 6 empty ones lie within 3.2 mm" in text
    assert "gap" not in text


def test_a_gap_within_the_tips_reach_is_counted_as_one():
    x = np.r_[np.linspace(3.2, 40.0, 400), np.linspace(43.0, 96.8, 600)]
    p = np.c_[x, np.zeros_like(x), np.full_like(x, -4.0)]
    m = compute_metrics(np.arange(x.size) * 0.01, p, np.eye(4), 100.0, 4.0)
    assert bins_beyond_the_tip(m, 6.4) == (6, 2)  # bins 40-41 and 41-42 hold no sample
    assert bins_beyond_the_tip(m, 6.4, end_overrun_mm=1.0) == (4, 4)


def test_progress_on_a_terminal_redraws_one_line():
    tty, pipe = io.StringIO(), io.StringIO()
    for stream, terminal in ((tty, True), (pipe, False)):
        bar = Progress(stream, terminal=terminal)
        for k in range(1000):
            bar.update(k / 999, f"{k}", k // 250)
        bar.close()
    assert tty.getvalue().count("\r") == 1000 and tty.getvalue().count("\n") == 1
    assert "\r" not in pipe.getvalue() and len(pipe.getvalue().splitlines()) == 4
