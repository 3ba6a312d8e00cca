"""MuJoCo models of the ALOHA bimanual scenes, loaded from gym-aloha's MJCF files, and a fast offscreen renderer.

The MJCF files and meshes are gym-aloha's (installed as a dependency), untouched: the physics is the physics that
LeRobot's ACT sim checkpoints were trained and evaluated in. Only the *visual* quality settings (shadows,
reflections, multisampling) are changed, and only when a renderer is built: they do not affect dynamics.
"""

from __future__ import annotations

import copy
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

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


def load_model(mjcf: str) -> mujoco.MjModel:
    """Compile one of gym-aloha's MJCF files (a `TaskSpec.mjcf`, e.g. 'bimanual_viperx_transfer_cube.xml')."""
    path = gym_aloha_assets_dir() / mjcf
    if not path.is_file():
        raise FileNotFoundError(f"gym-aloha has no MJCF file {mjcf!r} (looked in {path.parent})")
    return mujoco.MjModel.from_xml_path(str(path))


@dataclass(frozen=True)
class RenderSettings:
    """Visual quality of offscreen frames, tuned by default for software rendering (Mesa EGL).

    Attributes:
        shadows, reflections, multisampling: off by default (each costs a software rasterizer a lot per frame).
        mesh_cell: vertex-clustering cell (m) of the render-only mesh simplification; 0 renders the full meshes.
            Software rasterizers pay per triangle; the default cell removes most of the arms' triangles with no
            visible change to the frames.
    """

    shadows: bool = False
    reflections: bool = False
    multisampling: bool = False
    mesh_cell: float = 0.003

    def __post_init__(self):
        if not self.mesh_cell >= 0:
            raise ValueError(f"mesh_cell must be >= 0 (metres), got {self.mesh_cell}")


def simplify_render_meshes(model: mujoco.MjModel, cell: float) -> mujoco.MjModel:
    """A copy of `model` whose meshes have fewer faces, for rendering only (dynamics never use it).

    Vertex clustering: vertices in one `cell`-sized grid cube collapse onto the first of them; faces that
    degenerate are dropped. Faces keep referring to existing vertices, so only the face tables shrink.
    """
    model = copy.deepcopy(model)
    if cell <= 0:
        return model
    for i in range(model.nmesh):
        va, vn = model.mesh_vertadr[i], model.mesh_vertnum[i]
        fa, fn = model.mesh_faceadr[i], model.mesh_facenum[i]
        keys = np.floor(model.mesh_vert[va : va + vn] / cell).astype(np.int64)
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        representative = first[inverse.ravel()]
        faces = representative[model.mesh_face[fa : fa + fn]]
        keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        n = int(keep.sum())
        model.mesh_face[fa : fa + n] = faces[keep]
        model.mesh_facenormal[fa : fa + n] = model.mesh_facenormal[fa : fa + fn][keep]
        if model.mesh_facetexcoord.size:
            model.mesh_facetexcoord[fa : fa + n] = model.mesh_facetexcoord[fa : fa + fn][keep]
        model.mesh_facenum[i] = n
    return model


class SceneRenderer:
    """Renders named cameras of one model/data pair at one resolution.

    Renders from its own copy of the model (simplified meshes, its own visual settings), so the dynamics model
    is never touched and two renderers never interfere. `data` must belong to a model of the same structure.
    The GL context is created on first use, so an env that is never rendered never opens one.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, settings: RenderSettings = RenderSettings()):
        if height <= 0 or width <= 0:
            raise ValueError(f"Render size must be positive, got {height}x{width}")
        self._model = model
        self.height, self.width = int(height), int(width)
        self.settings = settings
        self._renderer: mujoco.Renderer | None = None

    def _build(self) -> mujoco.Renderer:
        # Visual settings and meshes are read from the model when the GL context is made.
        model = simplify_render_meshes(self._model, self.settings.mesh_cell)
        model.vis.quality.offsamples = 4 if self.settings.multisampling else 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        try:
            renderer = mujoco.Renderer(model, self.height, self.width)
        except mujoco.FatalError as err:
            raise RuntimeError(
                f"Cannot create an OpenGL context for rendering (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}). Without a "
                "display, set MUJOCO_GL=egl in the environment before mujoco is imported (the lerobot-dagger CLI "
                "does this itself when DISPLAY is unset)."
            ) from err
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
