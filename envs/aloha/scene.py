"""MuJoCo models of the ALOHA bimanual scenes, loaded from gym-aloha's MJCF files, and a fast offscreen renderer.

The MJCF files and meshes are gym-aloha's (installed as a dependency), untouched: the physics is the physics that
LeRobot's ACT sim checkpoints were trained and evaluated in. Only the *visual* quality settings (shadows,
reflections, multisampling) are changed, and only when a renderer is built: they do not affect dynamics.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

#: Task name → gym-aloha MJCF file (joint-position control variants).
TASK_XML = {
    "transfer_cube": "bimanual_viperx_transfer_cube.xml",
    "insertion": "bimanual_viperx_insertion.xml",
}

#: Cameras defined by the scenes. `top`, `angle`, `front_close` are fixed; the wrist cameras ride on the grippers.
CAMERAS = ("top", "angle", "front_close", "left_wrist", "right_wrist")


def gym_aloha_assets_dir() -> Path:
    """Folder of gym-aloha's MJCF assets, found without importing gym-aloha (which imports dm_control)."""
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("gym-aloha is not installed; it provides the ALOHA scene assets (pip install gym-aloha)")
    assets = Path(next(iter(spec.submodule_search_locations))) / "assets"
    if not assets.is_dir():
        raise FileNotFoundError(f"gym-aloha's assets folder is missing: {assets}")
    return assets


def load_model(task: str) -> mujoco.MjModel:
    """Compile the MuJoCo model of `task` ('transfer_cube' or 'insertion') from gym-aloha's MJCF."""
    if task not in TASK_XML:
        raise ValueError(f"Unknown task {task!r}; expected one of {sorted(TASK_XML)}")
    return mujoco.MjModel.from_xml_path(str(gym_aloha_assets_dir() / TASK_XML[task]))


@dataclass(frozen=True)
class RenderSettings:
    """Visual quality of offscreen frames. All off by default: ~7x faster with software rendering (Mesa EGL)."""

    shadows: bool = False
    reflections: bool = False
    multisampling: bool = False


class SceneRenderer:
    """Renders named cameras of one model/data pair at one resolution.

    It writes only the model's `vis` fields (never anything the dynamics read). The GL context is created on
    first use, not at construction, so an env that is never rendered never opens one.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, settings: RenderSettings = RenderSettings()):
        if height <= 0 or width <= 0:
            raise ValueError(f"Render size must be positive, got {height}x{width}")
        self._model = model
        self.height, self.width = int(height), int(width)
        self.settings = settings
        self._renderer: mujoco.Renderer | None = None

    def _build(self) -> mujoco.Renderer:
        # Visual settings are read from the model when the GL context is made; only `vis` fields change here.
        model = self._model
        model.vis.quality.offsamples = 4 if self.settings.multisampling else 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        renderer = mujoco.Renderer(model, self.height, self.width)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.settings.shadows
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.settings.reflections
        return renderer

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """Return an (H, W, 3) uint8 RGB frame of `camera`."""
        if self._renderer is None:
            self._renderer = self._build()
        self._renderer.update_scene(data, camera=camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
