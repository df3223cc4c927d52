"""The MP4 of a run log: one frame per ``1 / fps`` of program time, through imageio-ffmpeg.

Each frame shows the logged measured joints (the commanded ones where no measurement came) of
the tick nearest to its time, and the kerf cut up to then: along the line, from the first to
the last tip sample below the surface within the line's ends, widened by half the blade's edge
on each side (the tip is the edge's centre) and clipped to the line; as deep as the deepest of
those samples (:mod:`.scene`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .gl import RenderError
from .scene import CutRenderer

DEFAULT_FPS = 30.0
PHASE_NAMES = ("approach", "insert", "cut", "retract", "return")


def kerf_so_far(
    tip_m: np.ndarray, plan_frame: np.ndarray, length: float, edge_width: float
) -> np.ndarray:
    """(N, 3) the kerf (x start, x end, depth) [m] after each tick, plan frame.

    Args:
        tip_m: (N, 3) tip positions in the base [m] (NaN rows are skipped).
        plan_frame: (4, 4) plan frame in the base [m].
        length: Line length L [m].
        edge_width: Width of the blade's edge along the line [m].

    Returns:
        Per tick: x start, x end (equal while nothing is cut) and the depth so far [m].
    """
    p = (tip_m - plan_frame[:3, 3]) @ plan_frame[:3, :3]
    inside = np.isfinite(p).all(axis=1) & (p[:, 2] < 0.0) & (p[:, 0] >= 0.0) & (p[:, 0] <= length)
    x = np.where(inside, p[:, 0], np.nan)
    x0 = np.fmin.accumulate(np.where(inside, x, np.inf))
    x1 = np.fmax.accumulate(np.where(inside, x, -np.inf))
    depth = np.fmax.accumulate(np.where(inside, -p[:, 2], 0.0))
    cut = np.isfinite(x0)
    start = np.where(cut, np.clip(x0 - edge_width / 2, 0.0, length), 0.0)
    end = np.where(cut, np.clip(x1 + edge_width / 2, 0.0, length), 0.0)
    return np.column_stack([start, end, depth])


def render_frames(
    renderer: CutRenderer,
    ticks: dict[str, np.ndarray],
    length: float,
    edge_width: float,
    fps: float = DEFAULT_FPS,
    max_frames: int | None = None,
):
    """Yield ``(index, count, frame)`` for the frames of a tick log (module docstring).

    Args:
        renderer: The renderer (its plan frame is the log's plan's).
        ticks: The tick log (:func:`usoctl.records.runlog.read_log`).
        length: Line length [m].
        edge_width: Blade edge width [m].
        fps: Frames per second of program time.
        max_frames: Stop after this many frames (``None``: the whole run).
    """
    t = ticks["t_s"]
    nq = sum(1 for c in ticks if c.startswith("q_meas_"))
    q = np.column_stack([ticks[f"q_meas_{i + 1}"] for i in range(nq)])
    q_cmd = np.column_stack([ticks[f"q_cmd_{i + 1}"] for i in range(nq)])
    q = np.where(np.isfinite(q), q, q_cmd)
    tip = np.column_stack([ticks[f"tip_meas_{a}_m"] for a in "xyz"])
    kerf = kerf_so_far(tip, renderer.plan_frame, length, edge_width)
    times = np.arange(0.0, float(t[-1]) + 1e-9, 1.0 / fps) if t.size else np.zeros(0)
    if max_frames is not None:
        times = times[:max_frames]
    rows = np.clip(np.searchsorted(t, times), 0, max(t.size - 1, 0))
    for i, k in enumerate(rows):
        phase = int(ticks["phase"][k])
        name = PHASE_NAMES[phase] if 0 <= phase < len(PHASE_NAMES) else str(phase)
        x0, x1, depth = kerf[k]
        text = (
            f"t {t[k]:6.2f} s\n{name}",
            f"kerf {max(x1 - x0, 0) * 1e3:5.1f} mm\ndepth {depth * 1e3:4.2f} mm",
        )
        yield i, len(rows), renderer.frame(q[k], (x0, x1, depth), text)


def progress_bar(i: int, n: int) -> None:
    """Rendering progress on stderr."""
    width = 30
    done = int(width * (i + 1) / n) if n else width
    sys.stderr.write(f"\rvideo [{'#' * done}{'.' * (width - done)}] {i + 1}/{n} frames")
    if i + 1 == n:
        sys.stderr.write("\n")
    sys.stderr.flush()


def write_mp4(
    path: str | Path,
    frames,
    size: tuple[int, int],
    fps: float = DEFAULT_FPS,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Encode ``(index, count, frame)`` items into an H.264 MP4; return the frame count.

    Raises:
        RenderError: imageio-ffmpeg is missing or ffmpeg fails (naming the file).
    """
    try:
        import imageio_ffmpeg
    except ImportError as e:
        raise RenderError(
            "the video needs imageio-ffmpeg: pip install 'usoctl[video]' (or imageio-ffmpeg)"
        ) from e
    path = Path(path)
    writer = imageio_ffmpeg.write_frames(
        str(path), size, fps=fps, codec="libx264", pix_fmt_out="yuv420p", quality=7
    )
    count = 0
    try:
        writer.send(None)
        for i, n, frame in frames:
            writer.send(np.ascontiguousarray(frame).tobytes())
            count += 1
            if progress is not None:
                progress(i, n)
    except (OSError, RuntimeError) as e:
        raise RenderError(f"{path}: cannot write the video: {e}") from e
    finally:
        writer.close()
    return count
