"""Smoke test of bench/speed_sweep.py: its smallest mode writes the JSON with the issue's keys."""

from __future__ import annotations

import json

import pytest
from scenes import load_speed_sweep

KEYS = {
    "speed_mm_s",
    "target_depth_mm",
    "cell",
    "compensation",
    "trials",
    "rmse_true_mm",
    "depth_true_mm",
    "rmse_tracked_mm",
    "depth_tracked_mm",
    "max_depth_true_mm",
    "floor_violation_cmd_mm",
    "floor_violation_true_mm",
    "length_mm",
    "time_s",
}


@pytest.mark.slow  # a minute of elastic-plant simulation on a slow machine
def test_smoke_writes_json(tmp_path, capsys):
    module = load_speed_sweep()
    out, md = tmp_path / "sweep.json", tmp_path / "sweep.md"
    assert module.main(["--smoke", "--jobs", "1", "--save", str(out), "--markdown", str(md)]) == 0
    doc = json.loads(out.read_text())
    assert {r["compensation"] for r in doc["rows"]} == {"off", "torque", "tracker"}
    for row in doc["rows"]:
        assert KEYS <= set(row)
        assert row["cell"] == "default" and row["trials"] == 1
        assert abs(row["depth_true_mm"] - 4.0) < 0.1
    assert doc["cells"]["default"]["fri"]["period_ms"] == 5.0
    assert "R3" in capsys.readouterr().out  # the paper's rows beside ours
    # The README's tables, in the markdown file and again from the saved JSON.
    tables = md.read_text()
    assert (
        "| R3 | 4 | 3 | 0.10 +- 0.01 |" in tables
        and "| | | | | | | | default, torque | 1/1 |" in tables
    )
    assert "| default, tracker, 4 mm |" in tables and "| 3 mm/s |" in tables
    assert module.main(["--tables-from", str(out)]) == 0
    assert capsys.readouterr().out.strip() in tables
