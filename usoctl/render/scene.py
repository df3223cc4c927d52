"""Frames of a cut: the arm at the logged joints, the bone, the planned line, the kerf so far.

One frame is two views side by side, rendered offscreen into one buffer: on the left an
overview of the cell, on the right a close view of the blade, looking across the cut plane
(along the plan frame's lateral axis y) so that the blade's depth in the bone shows. Drawn in
addition to the robot model (as scene geoms, nothing is added to the model):

- the bone block under the surface plane (translucent, so the blade shows inside it), the line
  plus 20 mm at each end long, 50 mm wide, 30 mm deep;
- the planned line: a thin green bar on the surface;
- the kerf cut so far: a red box from the first to the last point along the line that the
  blade's edge reached below the surface, as deep as the deepest tip so far, the blade's
  thickness wide.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ..model.mjcf import TIP_SITE
from .gl import RenderError, gl_context

BONE_MARGIN_M, BONE_HALF_WIDTH_M, BONE_DEPTH_M = 0.02, 0.025, 0.03
BONE_RGBA = np.array([0.93, 0.87, 0.72, 0.45])
LINE_RGBA = np.array([0.1, 0.85, 0.2, 1.0])
KERF_RGBA = np.array([0.85, 0.1, 0.1, 1.0])
OVERVIEW_DISTANCE_M, CLOSE_DISTANCE_M = 1.35, 0.09


class CutRenderer:
    """Renders frames of a cut (module docstring).

    Args:
        model: The compiled robot + osteotome model (:func:`usoctl.model.mjcf.build_model`).
        plan_frame: (4, 4) plan frame in the base [m]: origin the entry, x along the line, z
            the outward normal.
        length: Line length [m].
        kerf_width: Width of the kerf across the line (the blade's thickness) [m].
        width, height: Frame size [pixels] (multiples of 16 encode without scaling).

    Raises:
        RenderError: no offscreen OpenGL context (:mod:`.gl`).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        plan_frame: np.ndarray,
        length: float,
        kerf_width: float,
        width: int = 1280,
        height: int = 480,
    ):
        self.width, self.height = width, height
        self.model = model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        # Software OpenGL (Mesa's llvmpipe) spends most of a frame on multisampling and the
        # shadow map: without them a frame takes tens of ms instead of about a second.
        model.vis.quality.offsamples = 0
        model.vis.headlight.ambient[:] = 0.35  # the cell's one light leaves the bone dim
        model.vis.headlight.diffuse[:] = 0.6
        self._ctx = gl_context(width, height)
        try:
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as e:
            self._ctx.free()
            raise RenderError(f"cannot make MuJoCo's render context: {e}") from e
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self.data = mujoco.MjData(model)
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._tip_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TIP_SITE)
        self.plan_frame = np.asarray(plan_frame, dtype=float)
        self._length, self._kerf_width = length, kerf_width
        R = self.plan_frame[:3, :3]
        half = width // 2
        self._views = (
            mujoco.MjrRect(0, 0, half, height),
            mujoco.MjrRect(half, 0, width - half, height),
        )
        mid = self.plan_frame[:3, 3] + R[:, 0] * (length / 2)
        self.overview = mujoco.MjvCamera()
        self.overview.lookat[:] = 0.5 * mid + [0.0, 0.0, 0.25]
        self.overview.distance = OVERVIEW_DISTANCE_M
        self.overview.azimuth, self.overview.elevation = 140.0, -22.0
        self.close = mujoco.MjvCamera()
        self.close.distance = CLOSE_DISTANCE_M
        lateral = R[:, 1]  # look along +y of the plan frame: the cut plane faces the camera
        self.close.azimuth = math.degrees(math.atan2(lateral[1], lateral[0]))
        self.close.elevation = -12.0
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._mat = np.ascontiguousarray(R).ravel()

    def _box(self, center_plan: np.ndarray, half_size: np.ndarray, rgba: np.ndarray) -> None:
        """Add a box given in the plan frame (centre [m], half sizes [m]) to the scene."""
        scn = self._scene
        if scn.ngeom >= scn.maxgeom:
            return
        pos = self.plan_frame[:3, :3] @ center_plan + self.plan_frame[:3, 3]
        mujoco.mjv_initGeom(
            scn.geoms[scn.ngeom],
            mujoco.mjtGeom.mjGEOM_BOX,
            np.asarray(half_size, dtype=float),
            pos,
            self._mat,
            np.asarray(rgba, dtype=np.float32),
        )
        scn.ngeom += 1

    def _add_cell(self, kerf: tuple[float, float, float] | None) -> None:
        L = self._length
        self._box(
            np.array([L / 2, 0.0, -BONE_DEPTH_M / 2]),
            np.array([L / 2 + BONE_MARGIN_M, BONE_HALF_WIDTH_M, BONE_DEPTH_M / 2]),
            BONE_RGBA,
        )
        self._box(np.array([L / 2, 0.0, 2e-4]), np.array([L / 2, 4e-4, 2e-4]), LINE_RGBA)
        if kerf is not None:
            x0, x1, depth = kerf
            if x1 > x0 and depth > 0.0:
                self._box(
                    np.array([(x0 + x1) / 2, 0.0, -depth / 2]),
                    np.array([(x1 - x0) / 2, self._kerf_width / 2 + 1e-4, depth / 2]),
                    KERF_RGBA,
                )

    def frame(
        self,
        q: np.ndarray,
        kerf: tuple[float, float, float] | None = None,
        text: tuple[str, str] = ("", ""),
    ) -> np.ndarray:
        """The frame (height, width, 3) uint8 at joints ``q`` [rad] (a view of a buffer that
        the next call overwrites).

        Args:
            q: (nq,) joint angles [rad].
            kerf: (x start, x end, depth) of the kerf so far in the plan frame [m], or ``None``.
            text: Two overlay lines (left column, right column) for the overview.
        """
        m, d = self.model, self.data
        d.qpos[: q.size] = q
        mujoco.mj_kinematics(m, d)
        self.close.lookat[:] = d.site_xpos[self._tip_site]
        for view, cam in zip(self._views, (self.overview, self.close), strict=True):
            mujoco.mjv_updateScene(
                m, d, self._option, self._perturb, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
            )
            self._add_cell(kerf)
            mujoco.mjr_render(view, self._scene, self._con)
        if text[0] or text[1]:
            mujoco.mjr_overlay(
                mujoco.mjtFont.mjFONT_NORMAL,
                mujoco.mjtGridPos.mjGRID_TOPLEFT,
                self._views[0],
                text[0],
                text[1],
                self._con,
            )
        mujoco.mjr_readPixels(
            self._rgb, None, mujoco.MjrRect(0, 0, self.width, self.height), self._con
        )
        return self._rgb[::-1]  # OpenGL's rows run bottom-up

    def close_context(self) -> None:
        """Free the GL resources."""
        self._con.free()
        self._ctx.free()
