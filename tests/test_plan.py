"""Tests of usoctl.plan: constraint-set loading, validation, passes and overrides."""

from __future__ import annotations

import dataclasses
import json
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from usoctl.errors import ConfigError
from usoctl.model.tool import load_tool
from usoctl.plan import Plan, load_plan
from usoctl.resources import constraints_dir, default_constraint_set

DEFAULT_TEXT = default_constraint_set().read_text()


@cache
def default_plan() -> Plan:
    return load_plan()


def write(tmp_path: Path, name: str, old: str, new: str) -> Path:
    """The default constraint set with ``old`` replaced by ``new``, written to ``name``."""
    assert old in DEFAULT_TEXT, old
    path = tmp_path / name
    path.write_text(DEFAULT_TEXT.replace(old, new, 1))
    return path


def test_default_set_is_the_paper_task():
    plan = default_plan()
    assert plan.source == str(default_constraint_set())
    assert plan.length == pytest.approx(0.100)
    assert plan.target_depth == pytest.approx(0.004)
    assert plan.pass_depth == pytest.approx(0.004)
    assert plan.speeds.cutting == pytest.approx(0.003)
    assert plan.passes == 1
    np.testing.assert_allclose(plan.pass_depths(), [0.004])
    assert plan.pass_depths()[-1] == plan.target_depth
    assert plan.floor_depth == pytest.approx(0.00405)
    assert plan.approach_height == pytest.approx(0.010)
    assert plan.tolerances.lateral == pytest.approx(50e-6)
    assert plan.tolerances.orientation == pytest.approx(math.radians(1.0))
    assert plan.speeds.max_jerk == pytest.approx(0.5)
    np.testing.assert_allclose(plan.entry, [0.55, -0.05, 0.15])
    np.testing.assert_allclose(plan.end, [0.55, 0.05, 0.15])
    frame = plan.plan_frame
    np.testing.assert_allclose(frame[:3, 0], [0, 1, 0], atol=1e-12)  # x along the line
    np.testing.assert_allclose(frame[:3, 2], [0, 0, 1], atol=1e-12)  # z the normal
    np.testing.assert_allclose(frame[:3, 3], plan.entry)


def test_8mm_set_gives_two_passes():
    plan = load_plan(constraints_dir() / "sacral_transverse_8mm.toml")
    assert plan.passes == 2
    np.testing.assert_allclose(plan.pass_depths() * 1e3, [4.0, 8.0])
    assert plan.pass_depths()[-1] == plan.target_depth
    assert plan.speeds.cutting == pytest.approx(0.003)


def test_summary_dict_is_json_in_surgeon_units():
    summary = json.loads(json.dumps(default_plan().summary_dict()))
    assert summary["length_mm"] == 100.0
    assert summary["target_depth_mm"] == 4.0
    assert summary["passes"] == 1
    assert summary["speeds"]["cutting_mm_s"] == 3.0
    assert summary["tolerances"]["orientation_deg"] == 1.0


def test_direction_and_length_equal_end_form(tmp_path):
    path = write(
        tmp_path,
        "direction.toml",
        "end_mm = [550.0, 50.0, 150.0]",
        "direction = [0.0, 2.0, 0.0]\nlength_mm = 100.0",
    )
    plan, ref = load_plan(path), default_plan()
    np.testing.assert_allclose(plan.end, ref.end, atol=1e-12)
    np.testing.assert_allclose(plan.plan_frame, ref.plan_frame, atol=1e-12)
    assert plan.length == pytest.approx(ref.length)
    a, b = plan.summary_dict(), ref.summary_dict()
    a.pop("source"), b.pop("source")
    assert a == b


def test_normal_is_normalised(tmp_path):
    path = write(tmp_path, "n.toml", "normal = [0.0, 0.0, 1.0]", "normal = [0.0, 0.0, 5.0]")
    np.testing.assert_allclose(load_plan(path).normal, [0.0, 0.0, 1.0])


def test_overrides():
    plan = default_plan()
    deeper = plan.with_overrides(target_depth_mm=8.0)
    assert deeper.passes == 2  # the file's per_pass_mm (4 mm) is kept
    np.testing.assert_allclose(deeper.pass_depths(), [0.004, 0.008])
    faster = plan.with_overrides(cutting_speed_mm_s=5.0, pass_depth_mm=1.0)
    assert faster.speeds.cutting == pytest.approx(0.005)
    assert faster.speeds.insertion == plan.speeds.insertion
    assert faster.passes == 4
    assert faster.target_depth == plan.target_depth
    assert plan.speeds.cutting == pytest.approx(0.003)  # the original is unchanged


@pytest.mark.parametrize(
    ("overrides", "key", "value"),
    [
        ({"target_depth_mm": 25.0}, "depth.target_mm", "25"),
        ({"target_depth_mm": 19.96}, "depth.target_mm", "19.96"),  # + 0.05 mm > 20 mm blade
        ({"target_depth_mm": -1.0}, "depth.target_mm", "-1"),
        ({"cutting_speed_mm_s": 0.0}, "speeds.cutting_mm_s", "0"),
        ({"cutting_speed_mm_s": 25.0}, "speeds.cutting_mm_s", "25"),
        ({"pass_depth_mm": 0.0}, "depth.per_pass_mm", "0"),
        ({"pass_depth_mm": math.nan}, "depth.per_pass_mm", "nan"),
    ],
)
def test_overrides_are_validated_in_the_constraint_sets_words(overrides, key, value):
    # The library names the constraint set's key (the command line maps it to its flag).
    with pytest.raises(ConfigError) as info:
        default_plan().with_overrides(**overrides)
    assert info.value.key == key
    assert info.value.path is None
    assert value in str(info.value)
    assert "--" not in str(info.value)


def test_short_blade_is_refused():
    short = dataclasses.replace(load_tool(), blade_length=0.003)
    with pytest.raises(ConfigError, match=r"depth\.target_mm.*blade length 3 mm"):
        load_plan(tool=short)
    with pytest.raises(ConfigError, match=r"depth\.target_mm.*blade length 3 mm"):
        default_plan().with_overrides(tool=short)
    assert default_plan().with_overrides(target_depth_mm=1.5, tool=short).passes == 1


BAD_FILES = [
    # (file name, text to replace, replacement, substrings the message must contain)
    ("missing_key", "retraction_mm_s = 5.0", "", ["speeds.retraction_mm_s", "missing"]),
    (
        "wrong_unit",
        "cutting_mm_s = 3.0",
        "cutting_m_s = 0.003",
        ["speeds.cutting_m_s", "0.003", "cutting_mm_s", "wrong unit"],
    ),
    (
        "wrong_unit_extra",
        "cutting_mm_s = 3.0",
        "cutting_mm_s = 3.0\ncutting_m_s = 0.003",
        ["speeds.cutting_m_s", "0.003", "cutting_mm_s", "wrong unit"],
    ),
    ("negative_speed", "insertion_mm_s = 1.0", "insertion_mm_s = -1.5", ["insertion_mm_s", "-1.5"]),
    ("too_fast", "cutting_mm_s = 3.0", "cutting_mm_s = 30.0", ["cutting_mm_s", "30", "<= 20"]),
    (
        "deeper_than_blade",
        "target_mm = 4.0",
        "target_mm = 25.0",
        ["depth.target_mm", "25", "blade length 20 mm"],
    ),
    (
        "unknown_key",
        "max_jerk_mm_s3 = 500.0",
        "max_jerk_mm_s3 = 500.0\nfeed_rate = 7.5",
        ["speeds.feed_rate", "7.5"],
    ),
    (
        "unknown_table",
        "[tolerances]",
        "[extra]\nfoo = 12.5\n[tolerances]",
        ["[extra]", "unknown table"],
    ),
    ("wrong_type", "target_mm = 4.0", 'target_mm = "4 mm"', ["depth.target_mm", "'4 mm'"]),
    (
        "wrong_vector",
        "entry_mm = [550.0, -50.0, 150.0]",
        "entry_mm = [550.0, -50.0]",
        ["line.entry_mm", "[550.0, -50.0]"],
    ),
    (
        "both_line_forms",
        "end_mm = [550.0, 50.0, 150.0]",
        "end_mm = [550.0, 50.0, 150.0]\ndirection = [0.0, 1.0, 0.0]\nlength_mm = 100.0",
        ["line.end_mm", "direction", "[0.0, 1.0, 0.0]"],
    ),
    (
        "normal_parallel",
        "normal = [0.0, 0.0, 1.0]",
        "normal = [0.0, 1.0, 0.3]",
        ["line.normal", "[0.0, 1.0, 0.3]", "parallel", "16.7 deg", "at most 0.1 mm"],
    ),
    ("zero_normal", "normal = [0.0, 0.0, 1.0]", "normal = [0, 0, 0]", ["line.normal", "[0, 0, 0]"]),
    (
        "zero_length",
        "end_mm = [550.0, 50.0, 150.0]",
        "end_mm = [550.0, -50.0, 150.0]",
        ["line.end_mm", "[550.0, -50.0, 150.0]", "entry_mm"],
    ),
    (
        "too_long",
        "end_mm = [550.0, 50.0, 150.0]",
        "direction = [0.0, 1.0, 0.0]\nlength_mm = 600.0",
        ["line.length_mm", "600", "<= 500"],
    ),
    ("zero_lateral", "lateral_mm = 0.05", "lateral_mm = 0.0", ["lateral_mm", "0"]),
    (
        "tilt",
        "orientation_deg = 1.0",
        "orientation_deg = 45.0",
        ["tolerances.orientation_deg", "45"],
    ),
]


@pytest.mark.parametrize(
    ("name", "old", "new", "expected"), BAD_FILES, ids=[b[0] for b in BAD_FILES]
)
def test_bad_file_is_refused(tmp_path, name, old, new, expected):
    path = write(tmp_path, f"{name}.toml", old, new)
    with pytest.raises(ConfigError) as info:
        load_plan(path)
    message = str(info.value)
    assert f"{name}.toml" in message
    for part in expected:
        assert part in message, (part, message)


def test_toml_syntax_error_names_the_line(tmp_path):
    path = write(tmp_path, "syntax.toml", "target_mm = 4.0", "target_mm = 4.0 mm")
    line = DEFAULT_TEXT.splitlines().index("target_mm = 4.0") + 1
    with pytest.raises(ConfigError) as info:
        load_plan(path)
    assert "syntax.toml" in str(info.value)
    assert f"line {line}" in str(info.value)


def test_missing_file():
    with pytest.raises(ConfigError, match=r"no_such_plan\.toml"):
        load_plan("no_such_plan.toml")


@pytest.mark.parametrize(
    ("target", "step", "n"),
    [(8, 4, 2), (4, 4, 1), (0.3, 0.1, 3), (0.7, 0.1, 7), (12, 5, 3), (1, 4, 1)],
)
def test_passes_exact_ratios(target, step, n):
    plan = dataclasses.replace(default_plan(), target_depth=target / 1000, pass_depth=step / 1000)
    assert plan.passes == n
    assert plan.pass_depths()[-1] == plan.target_depth


def _check_pass_depths(plan: Plan) -> None:
    depths = plan.pass_depths()
    assert depths.shape == (plan.passes,)
    assert depths[-1] == plan.target_depth
    steps = np.diff(np.concatenate([[0.0], depths]))
    assert np.all(steps > 0.0)
    assert np.all(steps <= plan.pass_depth + 1e-12)


@settings(max_examples=300, deadline=None)
@given(
    target=st.floats(min_value=1e-6, max_value=0.0199),
    step=st.floats(min_value=1e-4, max_value=0.1),
)
def test_pass_depths_property(target, step):
    _check_pass_depths(dataclasses.replace(default_plan(), target_depth=target, pass_depth=step))


@settings(max_examples=100, deadline=None)
@given(
    target_mm=st.floats(min_value=0.001, max_value=18.9),
    step_mm=st.floats(min_value=0.1, max_value=100.0),
)
def test_pass_depths_property_via_overrides(target_mm, step_mm):
    _check_pass_depths(
        default_plan().with_overrides(target_depth_mm=target_mm, pass_depth_mm=step_mm)
    )


def test_a_huge_coordinate_is_refused_in_a_short_message(tmp_path):
    # Found by the fuzz test: a 300-digit entry coordinate was echoed whole (596 characters).
    text = (
        default_constraint_set()
        .read_text()
        .replace(
            "entry_mm = [550.0, -50.0, 150.0]", "entry_mm = [1" + "0" * 308 + ", -50.0, 150.0]"
        )
    )
    path = tmp_path / "huge.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"\[line\.entry_mm\].*outside the workspace") as e:
        load_plan(path)
    assert len(str(e.value)) <= 400
