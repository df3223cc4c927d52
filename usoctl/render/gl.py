"""The offscreen OpenGL context MuJoCo renders into: EGL (default) or OSMesa (``MUJOCO_GL``).

PyOpenGL binds one platform per process on its first use, so the backend is chosen once:
``MUJOCO_GL`` if it names ``egl`` or ``osmesa``, else EGL (headless, no display needed; on
Debian the packages ``libegl1`` and ``libgl1-mesa-dri`` provide a software one). A machine
without a working backend gets a :class:`RenderError` saying what was tried and what to install.
"""

from __future__ import annotations

import os

from ..errors import UsoctlError

BACKENDS = ("egl", "osmesa")
INSTALL_HINT = (
    "install an offscreen OpenGL backend: EGL (Debian: apt-get install libegl1 "
    "libgl1-mesa-dri) or OSMesa (apt-get install libosmesa6, then set MUJOCO_GL=osmesa)"
)


class RenderError(UsoctlError, RuntimeError):
    """No offscreen OpenGL context could be made, or the video cannot be written."""


def backend_name() -> str:
    """The backend to use: ``MUJOCO_GL`` (``egl`` or ``osmesa``), else ``egl``.

    Raises:
        RenderError: ``MUJOCO_GL`` names another backend (a window system: not offscreen).
    """
    name = os.environ.get("MUJOCO_GL", "").strip().lower() or "egl"
    if name not in BACKENDS:
        raise RenderError(
            f"MUJOCO_GL={name!r} is no offscreen backend; allowed: {list(BACKENDS)} (or unset: egl)"
        )
    return name


def gl_context(width: int, height: int):
    """A current offscreen GL context of at least ``width`` x ``height`` pixels.

    Returns:
        The context (``free()`` it when done).

    Raises:
        RenderError: the backend's library is missing or cannot make a context.
    """
    name = backend_name()
    try:
        if name == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.osmesa import GLContext
        ctx = GLContext(width, height)
        ctx.make_current()
    except Exception as e:  # ImportError, OSError, PyOpenGL's and EGL's own errors
        reason = " ".join(str(e).split())[:200] or type(e).__name__
        raise RenderError(
            f"no offscreen OpenGL ({name}): {type(e).__name__}: {reason}; {INSTALL_HINT}"
        ) from e
    return ctx
