"""``usoctl report``: one self-contained HTML file of a run folder or of a tracked trial
(every image inline, no external URL, the metrics and their verdicts present)."""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import io
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from usoctl.analysis.report import ReportInput, render_report, tolerance_checks
from usoctl.cli import main
from usoctl.records.runlog import read_log

ROOT = Path(__file__).resolve().parent.parent
SHORT_CUT = ROOT / "examples" / "short_cut.toml"


class Page(HTMLParser):
    """The parts of an HTML page the tests look at: images, URLs, table rows, text."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.urls: list[str] = []
        self.rows: list[list[str]] = []
        self.text: list[str] = []
        self._row: list[str] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("src", "href", "action", "data") and value is not None:
                self.urls.append(value)
        if tag == "img":
            self.images.append(dict(attrs).get("src") or "")
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.rows.append(self._row)
            self._row = None

    def handle_data(self, data):
        self.text.append(data)
        if self._cell is not None:
            self._cell.append(data)

    def row(self, first: str) -> list[str]:
        return next(r for r in self.rows if r and r[0] == first)


def parse(path: Path) -> Page:
    page = Page()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    return page


def assert_self_contained(page: Page, html_text: str) -> None:
    assert len(page.images) >= 4
    for src in page.images:
        assert src.startswith("data:image/png;base64,"), src[:40]
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert all(url.startswith("data:") for url in page.urls), page.urls
    assert not re.search(r"https?://", html_text)
    assert "<script" not in html_text and "<link" not in html_text


@pytest.fixture(scope="module")
def short_run(tmp_path_factory) -> tuple[Path, dict]:
    """``usoctl run examples/short_cut.toml --tick-ms 5``: (its run folder, its summary)."""
    folder = tmp_path_factory.mktemp("report") / "run"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["run", str(SHORT_CUT), "--log", str(folder), "--json", "--tick-ms", "5"])
    assert code == 0
    return folder, json.loads(out.getvalue())


def test_the_report_of_a_run_is_one_self_contained_file_with_the_metrics(short_run, capsys):
    folder, summary = short_run
    code = main(["report", str(folder)])
    assert code == 0
    out = folder / "report.html"
    assert capsys.readouterr().out.strip() == f"wrote {out}"
    page = parse(out)
    assert_self_contained(page, out.read_text(encoding="utf-8"))
    lateral = page.row("max lateral error")
    assert lateral[1] == f"{summary['max_lateral_mm']:.4f} mm"
    assert lateral[2] == "<= 0.05 mm" and lateral[3] == "PASS"
    assert page.row("deepest bin")[1] == f"{summary['max_depth_mm']:.4f} mm"
    assert page.row("run completed")[3] == "PASS"
    assert page.row("smallest margin: depth_floor")[3] == "PASS"
    kerf = page.row("kerf length (the bone cut by the blade's edge)")[1]
    assert kerf.startswith(f"{summary['kerf_length_mm']:.2f} mm")
    executed = page.row("executed length (the tip's travel along the line in the bone)")[1]
    assert executed == f"{summary['length_mm']:.2f} mm"
    phases = [r[2] for r in page.rows if len(r) == 4 and r[1] == "phase"]
    assert phases[:3] == ["approach", "insert (pass 1)", "cut (pass 1)"]
    text = "".join(page.text)
    assert f"Made by: usoctl report {folder}" in text
    assert page.row("usoctl")[1]  # a version


def test_a_stopped_run_and_a_metric_out_of_tolerance_fail(short_run, tmp_path, capsys):
    folder, summary = short_run
    stopped = tmp_path / "stopped"
    stopped.mkdir()
    for name in ("ticks.json", "ticks.bin"):
        (stopped / name).write_bytes((folder / name).read_bytes())
    summary = {**summary, "completed": False, "fault": "stalled", "fault_message": "held"}
    (stopped / "summary.json").write_text(json.dumps(summary))
    assert main(["report", str(stopped), "--out", str(tmp_path / "r.html")]) == 0
    page = parse(tmp_path / "r.html")
    assert page.row("run completed")[1:4] == ["no: stalled", "yes", "FAIL"]
    assert "stalled" in "".join(page.text)

    from usoctl.plan import load_plan
    from usoctl.records.summary import trial_metrics

    plan = load_plan(SHORT_CUT)
    _, _, _, metrics = trial_metrics(plan, folder)
    wide = dataclasses.replace(metrics, max_lateral_mm=0.2, max_depth_mm=1.2)
    inp = ReportInput("t", "s", "trial", wide, np.zeros((1, 3)), plan.summary_dict())
    verdicts = {c.name: c.passed for c in tolerance_checks(inp)}
    assert verdicts["max lateral error"] is False and verdicts["deepest bin"] is False
    assert verdicts["lateral RMSE"] is True
    assert "2 outside the plan&#x27;s tolerances: max lateral error, deepest bin" in render_report(
        inp
    )


def test_the_report_of_a_tracked_trial(short_run, tmp_path, capsys):
    """The run's measured tip written as a plain tracked CSV: the same metrics."""
    folder, summary = short_run
    ticks = read_log(folder)
    trial = tmp_path / "R1_1.csv"
    tip = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"]) * 1e3
    rows = np.column_stack([ticks["t_s"], tip])
    np.savetxt(trial, rows, delimiter=",", header="t,x,y,z", comments="", fmt="%.9f")
    code = main(["report", str(trial), "--constraints", str(SHORT_CUT)])
    assert code == 0
    out = tmp_path / "R1_1.html"
    page = parse(out)
    assert_self_contained(page, out.read_text(encoding="utf-8"))
    assert page.row("max lateral error")[1] == f"{summary['max_lateral_mm']:.4f} mm"
    assert page.row("deepest bin")[3] == "PASS"
    assert "tracked trial" in "".join(page.text)
    assert not [r for r in page.rows if r and r[0] == "run completed"]


def test_a_trial_without_its_plan_is_one_line_exit_2(tmp_path, capsys):
    trial = tmp_path / "t.csv"
    trial.write_text("t,x,y,z\n0,550,-50,150\n")
    assert main(["report", str(trial)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--constraints" in err[0]
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "no run folder" in capsys.readouterr().err


def test_every_summary_key_is_in_the_file_formats_page(short_run):
    _, summary = short_run
    page = (ROOT / "docs" / "reference" / "formats.md").read_text(encoding="utf-8")
    missing = [key for key in summary if f"`{key}`" not in page]
    assert not missing, missing
