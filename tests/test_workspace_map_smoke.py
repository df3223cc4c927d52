"""Smoke test of bench/workspace_map.py: two plans, preflight and run, the JSON and the map."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench" / "workspace_map.py"


@pytest.mark.slow  # a few seconds of rehearsal and kinematic runs
def test_smoke_writes_json_and_map(tmp_path):
    spec = importlib.util.spec_from_file_location("workspace_map", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["workspace_map"] = module  # dataclasses need the module registered
    spec.loader.exec_module(module)
    out, png = tmp_path / "wm.json", tmp_path / "wm.png"
    argv = ["--x-mm=550,650", "--y-mm=-50,-50", "--step-mm=100", "--directions=90"]
    assert module.main([*argv, "--save", str(out), "--plot", str(png)]) == 0
    doc = json.loads(out.read_text())
    summary = doc["summary"]
    assert summary["plans"] == 2
    assert summary["accepted"] >= 1  # the default entry and direction are cuttable
    assert summary["completed"] == summary["ran"] == summary["accepted"]
    assert summary["violation_pass"]
    assert summary["deepest_violation_m"] >= -module.VIOLATION_TOL_M
    for row in doc["plans"]:
        assert {"accepted", "refusal", "preflight_ms", "cost_ratio"} <= set(row)
    assert png.stat().st_size > 10_000
    assert module.refusal_group("joint A4 reaches its limit (-1 deg), ... [joint_limit]") == (
        "[joint_limit] joint A4 reaches its limit"
    )
