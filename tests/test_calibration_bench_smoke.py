"""Smoke test of bench/calibration_accuracy.py without OpenCV: both cell families run, the
JSON has every usoctl method per row, and the expected error is reported next to the errors."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

from usoctl.calibration import setup

BENCH = Path(__file__).resolve().parent.parent / "bench" / "calibration_accuracy.py"


def test_bench_runs_both_families_without_opencv(tmp_path, monkeypatch, capsys):
    spec = importlib.util.spec_from_file_location("calibration_accuracy", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["calibration_accuracy"] = module
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, "SIGMAS", (0.1,))
    monkeypatch.setattr(module, "NS", (10,))
    monkeypatch.setattr(module, "NS_PLANNED", (8,))
    shipped = setup.load_setup()  # fewer candidates: a quicker plan
    monkeypatch.setattr(setup, "load_setup", lambda: dataclasses.replace(shipped, candidates=800))
    out = tmp_path / "cal.json"
    assert module.main(["--trials", "2", "--no-opencv", "--save", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [(r["cells"], r["n"]) for r in doc["hand_eye"]] == [("random", 10), ("planned", 8)]
    for row in doc["hand_eye"]:
        assert set(row["methods"]) == {"usoctl", "usoctl_expected", "usoctl_closed_form"}
        assert row["ratios"] is None  # no OpenCV, no ratios
        err = row["methods"]["usoctl"]["tracker_in_base_trans_mm"]["median"]
        expected = row["methods"]["usoctl_expected"]["tracker_in_base_trans_mm"]["median"]
        assert 0 < err < 10 * expected
    assert "| planned | 0.1 | 8 | usoctl |" in capsys.readouterr().out
