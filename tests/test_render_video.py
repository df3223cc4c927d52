"""``--video``: a short cut rendered offscreen; frames not blank, changing as the blade moves."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scenes import write_short_constraint_set

from usoctl.cli import main
from usoctl.model.cell import load_cell
from usoctl.model.mjcf import build_model
from usoctl.model.tool import load_tool
from usoctl.plan import load_plan
from usoctl.records.runlog import read_log
from usoctl.render.gl import RenderError, gl_context

imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")


def _gl_reason() -> str | None:
    try:
        gl_context(16, 16).free()
    except RenderError as e:
        return str(e)
    return None


NO_GL = _gl_reason()
needs_gl = pytest.mark.skipif(NO_GL is not None, reason=f"no offscreen OpenGL: {NO_GL}")


def read_mp4(path) -> list[np.ndarray]:
    frames = imageio_ffmpeg.read_frames(str(path))
    meta = next(frames)
    w, h = meta["size"]
    return [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in frames]


@pytest.fixture(scope="module")
def video_run(tmp_path_factory):  # the slow set: a run and its video, about 7 s
    """A short cut run with ``--video`` at 2 frames per second: (folder, plan file)."""
    if NO_GL is not None:
        pytest.skip(f"no offscreen OpenGL: {NO_GL}")
    tmp = tmp_path_factory.mktemp("video")
    plan = tmp / "short.toml"
    write_short_constraint_set(plan)
    argv = ["run", str(plan), "--log", str(tmp / "log"), "--quiet", "--json"]
    assert main([*argv, "--video", str(tmp / "cut.mp4"), "--video-fps", "2"]) == 0
    return tmp, plan


@pytest.mark.slow
@needs_gl
def test_run_video_frames_are_not_blank_and_show_the_blade_entering(video_run):
    tmp, _ = video_run
    frames = read_mp4(tmp / "cut.mp4")
    duration = float(read_log(tmp / "log")["t_s"][-1])
    assert len(frames) == int(duration * 2) + 1
    assert all(f.shape == (480, 1280, 3) for f in frames)
    assert min(float(f.std()) for f in frames) > 10.0  # not blank
    close = [f[:, 640:].astype(float) for f in frames]  # the close view of the blade
    changes = [np.abs(b - a).mean() for a, b in itertools.pairwise(close)]
    assert max(changes) > 2.0 and np.count_nonzero(np.array(changes) > 0.5) >= len(changes) // 2


@pytest.mark.slow
@needs_gl
def test_the_kerf_appears_once_the_blade_is_in_the_bone(video_run):
    from usoctl.render.scene import CutRenderer
    from usoctl.render.video import kerf_so_far

    tmp, plan_path = video_run
    plan = load_plan(plan_path)
    ticks = read_log(tmp / "log")
    cell = load_cell(None)
    tool = load_tool(cell.tool)
    model = build_model(cell.mjcf, tool)
    tip = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"])
    q = np.column_stack([ticks[f"q_meas_{i + 1}"] for i in range(7)])
    kerf = kerf_so_far(tip, plan.plan_frame, plan.length, tool.blade_width)
    depth = -((tip - plan.entry) @ plan.normal)
    k_in = int(np.argmax(depth > 1e-4))
    ticks_before = [0, k_in // 2, k_in - 5]
    ticks_after = [k_in + 300, len(depth) // 2 + k_in // 2, int(np.argmax(depth))]
    renderer = CutRenderer(model, plan.plan_frame, plan.length, tool.blade_thickness, 640, 256)
    drawn = []
    try:
        for k in ticks_before + ticks_after:
            with_kerf = renderer.frame(q[k], tuple(kerf[k])).astype(int)
            without = renderer.frame(q[k], None).astype(int)
            drawn.append(int(np.count_nonzero(np.abs(with_kerf - without).max(axis=2) > 30)))
    finally:
        renderer.close_context()
    assert drawn[:3] == [0, 0, 0]  # no kerf before the blade entered the bone
    assert min(drawn[3:]) > 20, drawn  # then a kerf, seen in the close view at least
    # The kerf grows along the line and reaches the target depth (1 mm) in the bone.
    assert kerf[ticks_after[1], 1] > kerf[ticks_after[0], 1]
    assert kerf[-1, 2] == pytest.approx(1e-3, abs=1e-5)


@pytest.mark.slow
@needs_gl
def test_replay_renders_the_same_run(video_run, tmp_path, capsys):
    tmp, _ = video_run
    out = tmp_path / "replay.mp4"
    capsys.readouterr()
    assert (
        main(["replay", str(tmp / "log"), "--json", "--video", str(out), "--video-fps", "1"]) == 0
    )
    assert json.loads(capsys.readouterr().out)["video"] == str(out)
    assert len(read_mp4(out)) >= 3


@needs_gl
def test_frames_are_not_blank_and_follow_the_joints():
    """Two frames of the shipped cell at home and with the wrist turned (fast)."""
    from usoctl.render.scene import CutRenderer

    plan = load_plan()
    cell = load_cell(None)
    tool = load_tool(cell.tool)
    model = build_model(cell.mjcf, tool)
    renderer = CutRenderer(model, plan.plan_frame, plan.length, tool.blade_thickness, 320, 128)
    try:
        home = renderer.frame(cell.home).astype(int)
        turned = renderer.frame(cell.home + np.deg2rad([0, 0, 0, 0, 0, 20, 0])).astype(int)
        again = renderer.frame(cell.home).astype(int)
    finally:
        renderer.close_context()
    assert home.shape == (128, 320, 3) and home.std() > 10.0
    assert np.abs(turned - home).mean() > 0.5 and np.array_equal(again, home)


def test_no_offscreen_backend_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    plan = tmp_path / "short.toml"
    write_short_constraint_set(plan)
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    argv = ["run", str(plan), "--log", str(tmp_path / "log"), "--video", str(tmp_path / "v.mp4")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "MUJOCO_GL='glfw' is no offscreen backend" in err and err.count("\n") == 1
    assert not (tmp_path / "log" / "ticks.json").exists()
