"""The ``--video`` options of ``usoctl run`` and ``usoctl replay``: the run rendered to an MP4.

Not a subcommand. The video is rendered from the run's log after the run (never during it: the
control loop does no rendering), offscreen with MuJoCo (:mod:`usoctl.render`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .common import number_in, output_file

#: Allowed ``--video-fps`` [1/s].
FPS_RANGE = (1.0, 120.0)


def add_video_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``--video`` and ``--video-fps``."""
    p.add_argument(
        "--video",
        metavar="MP4",
        help="render the run offscreen (MuJoCo, EGL or OSMesa: MUJOCO_GL) into this MP4: an "
        "overview and a close view of the blade, the bone, the planned line and the kerf",
    )
    p.add_argument(
        "--video-fps",
        type=number_in(*FPS_RANGE, "1/s"),
        default=30.0,
        metavar="FPS",
        help="video frames per second of program time (30)",
    )


def check_video(args) -> Path | None:
    """The ``--video`` file, checked before any work: writable, and a GL backend exists.

    Raises:
        UsageError: a bad file name. RenderError: no offscreen OpenGL backend (the reason and
            what to install).
    """
    if not args.video:
        return None
    out = output_file("--video", args.video)
    from ..render.gl import gl_context

    gl_context(16, 16).free()
    return out


def write_video(out: Path, plan, cell, tool, log_folder: Path, fps: float, progress: bool) -> int:
    """Render the run of ``log_folder`` into ``out``; return the number of frames.

    Args:
        out: The MP4 file.
        plan: The run's plan (:class:`usoctl.plan.Plan`).
        cell: The cell (:class:`usoctl.model.cell.CellSpec`): its MJCF.
        tool: The osteotome (:class:`usoctl.model.tool.ToolSpec`).
        log_folder: The run folder.
        fps: Frames per second of program time.
        progress: Show a progress bar on stderr.
    """
    from ..model.mjcf import build_model
    from ..records.runlog import read_log
    from ..render.scene import CutRenderer
    from ..render.video import render_frames, write_mp4
    from .progress import Progress

    bar = Progress()

    def show(i: int, n: int) -> None:  # a line per tenth of the frames when piped
        done = (i + 1) / n if n else 1.0
        bar.update(done, f"video {i + 1}/{n} frames", 10 * (i + 1) // max(n, 1))

    ticks = read_log(log_folder)
    renderer = CutRenderer(
        build_model(cell.mjcf, tool),
        np.array(plan.plan_frame),
        plan.length,
        tool.blade_thickness,
    )
    try:
        frames = render_frames(renderer, ticks, plan.length, tool.blade_width, fps)
        count = write_mp4(
            out,
            frames,
            (renderer.width, renderer.height),
            fps,
            show if progress else None,
        )
    finally:
        renderer.close_context()
        bar.close()
    if progress:
        sys.stderr.write(f"wrote {out} ({count} frames)\n")
    return count
