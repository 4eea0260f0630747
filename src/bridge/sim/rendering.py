"""Camera images of the sim and the look of the two devices (robot gripper vs handheld gripper).

The device colours matter to image policies: the paper's handheld and robot grippers look
different, so a wrist camera tells which one is in use.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from bridge.sim import model as M


def device_colours(model, geom_is_gripper: np.ndarray) -> dict[str, np.ndarray]:
    """``geom_rgba`` tables of the whole model with the gripper painted as each device."""
    out = {}
    gripper_geoms = np.nonzero(geom_is_gripper)[0]
    for dev, table in (("robot", M.ROBOT_RGBA), ("handheld", M.HANDHELD_RGBA)):
        rgba = model.geom_rgba.copy()
        for g in gripper_geoms:
            gname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g)) or ""
            key = next((k for k in ("pad", "finger", "handle") if gname.startswith(k)), "body")
            rgba[g] = [float(v) for v in table[key].split()]
        out[dev] = rgba
    return out


class CameraRenderer:
    """An offscreen renderer made on first use and remade when the image size changes."""

    def __init__(self, model):
        self.model = model
        self._renderer = None

    def render(self, data, camera: str, size: int) -> np.ndarray:
        s = int(size)
        if self._renderer is None or self._renderer.height != s:
            if self._renderer is not None:
                self._renderer.close()
            os.environ.setdefault("MUJOCO_GL", "egl")
            self._renderer = mujoco.Renderer(self.model, s, s)
        self._renderer.update_scene(data, camera=camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
