"""Headless multi-camera rendering of a Meta-World scene (MuJoCo + EGL, fast settings).

`MUJOCO_GL=egl` must be set before `mujoco` is first imported; `ensure_headless_gl()` does
that (generate.py calls it at import). Fast settings: no shadows, no reflections, no skybox,
no MSAA (`offsamples = 0`): ~7 ms per 64-128 px frame on llvmpipe, dominated by the robot's
67k mesh faces, so image size barely matters. The `corner*` cameras of Meta-World come out
rotated by 180 degrees; `CameraRig` returns them upright (`img[::-1, ::-1]`).
"""

from __future__ import annotations

import os

import numpy as np

DEFAULT_CAMERAS: tuple[str, ...] = ("corner", "corner4", "behindGripper")
KNOWN_CAMERAS: tuple[str, ...] = (
    "topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
ROTATED_CAMERAS = frozenset(c for c in KNOWN_CAMERAS if c.startswith("corner"))


def ensure_headless_gl() -> None:
    """Selects EGL for MuJoCo unless the user chose a backend."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def check_cameras(cameras: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    cameras = tuple(cameras)
    unknown = [c for c in cameras if c not in KNOWN_CAMERAS]
    if unknown or not cameras or len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras {cameras}: need distinct names from {KNOWN_CAMERAS}")
    return cameras


class CameraRig:
    """Renders the current state of one MuJoCo model from several cameras.

    Args:
      model, data: the environment's `mujoco.MjModel` / `MjData`.
      cameras: camera names (see KNOWN_CAMERAS).
      image_size: square output size in pixels.
    """

    def __init__(self, model, data, cameras: tuple[str, ...], image_size: int):
        import mujoco  # optional ([sim] extra), and MUJOCO_GL must be set (ensure_headless_gl) first

        self._mujoco = mujoco
        self.cameras = check_cameras(cameras)
        self._data = data
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, image_size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, image_size)
        self._renderer = mujoco.Renderer(model, image_size, image_size)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self._renderer.scene.flags[flag] = False

    def render(self) -> dict[str, np.ndarray]:
        """Returns camera -> uint8 [H, W, 3] upright image of the current state."""
        return {camera: self._render_upright(camera) for camera in self.cameras}

    def render_segmentation(self) -> dict[str, np.ndarray]:
        """Returns camera -> int32 [H, W] geom id per pixel (-1 = none), oriented as `render`."""
        self._renderer.enable_segmentation_rendering()
        try:
            return {camera: self._render_upright(camera)[..., 0].astype(np.int32)
                    for camera in self.cameras}
        finally:
            self._renderer.disable_segmentation_rendering()

    def _render_upright(self, camera: str) -> np.ndarray:
        self._renderer.update_scene(self._data, camera=camera)
        image = self._renderer.render()
        if camera in ROTATED_CAMERAS:
            image = image[::-1, ::-1]
        return np.ascontiguousarray(image)

    def close(self) -> None:
        self._renderer.close()
