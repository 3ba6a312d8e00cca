"""Gymnasium env of the ALOHA bimanual scenes on the raw `mujoco` bindings.

Dynamically identical to gym-aloha (same MJCF, same 14-D action mapping, same 10 physics substeps of 2 ms per
50 Hz control step, same step/forward sequence as dm_control's legacy stepping), but:

- renders only the cameras asked for, with shadows/reflections/multisampling off unless asked;
- has a `state` observation (joint state, joint velocity, object poses);
- keeps no module-level state (gym-aloha passes the initial pose through a global `BOX_POSE`);
- exposes `get_state()` / `set_state()`: a complete snapshot that restores bit-exactly.

Action (14,): per arm (left then right) 6 absolute joint positions (rad) and a normalized gripper opening
(0 closed, 1 open). Observation `agent_pos` (14,) uses the same layout with measured joint positions.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from lerobot_dagger.envs.aloha.robot import (
    N_ARM_QPOS,
    START_ARM_POSE,
    action_limits,
    action_to_ctrl,
    agent_vector,
    normalize_gripper_position,
    normalize_gripper_velocity,
)
from lerobot_dagger.envs.aloha.scene import CAMERAS, RenderSettings, SceneRenderer, load_model
from lerobot_dagger.envs.aloha.sim_state import STATE_SPEC, SimState
from lerobot_dagger.envs.aloha.tasks import MAX_REWARD_STAGE
from lerobot_dagger.envs.registry import get_task
from lerobot_dagger.errors import SimulationUnstableError
from lerobot_dagger.schema import ACTION_DIM

OBS_TYPES = ("state", "pixels", "pixels_agent_pos")
CONTROL_DT = 0.02  # s, 50 Hz
OUT_OF_RANGE_MODES = ("clip", "error")
# Reset options: ours, plus the flag LeRobot's `lerobot_eval.rollout` passes to every env (a marker for its own
# wrappers; nothing for the env to do).
_RESET_OPTIONS = {"environment_state", "lerobot_new_rollout"}


class AlohaEnv(gym.Env):
    """ALOHA bimanual scene of one registered task (`lerobot_dagger.envs.registry.TASKS`).

    Args:
        task: task name ('transfer_cube', 'insertion'); `self.task` is its `TaskSpec`.
        obs_type: 'state' → {agent_pos (14,), agent_vel (14,), environment_state (7,|14,)};
            'pixels' → {camera: (H, W, 3) uint8}; 'pixels_agent_pos' → {pixels: {camera: ...}, agent_pos}.
            Keys are gym-aloha's, so LeRobot's aloha feature map applies.
        cameras: cameras to render for pixel observations (subset of `CAMERAS`).
        observation_height, observation_width: camera resolution in pixels.
        render_mode: only 'rgb_array' (`render()` returns the first camera's frame).
        out_of_range: 'clip' (default) clips actions to `action_space` (MuJoCo would clamp the controls to the
            same ranges anyway); 'error' raises. NaN/inf actions always raise.
        shadows, reflections, multisampling: render quality; off by default for speed.
        mesh_cell: render-only mesh simplification cell in metres (0: full meshes); see `RenderSettings`.
        effort: add `agent_effort` (14,) to the 'state' and 'pixels_agent_pos' observations: the actuator forces
            after the last physics step in the agent layout (arm joints N·m, the left finger of each gripper N),
            the force input of a residual head (CR-DAgger's force channel).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        task: str = "transfer_cube",
        obs_type: str = "state",
        cameras: Sequence[str] = ("top",),
        observation_height: int = 480,
        observation_width: int = 640,
        render_mode: str | None = "rgb_array",
        out_of_range: str = "clip",
        shadows: bool = False,
        reflections: bool = False,
        multisampling: bool = False,
        mesh_cell: float = RenderSettings.mesh_cell,
        effort: bool = False,
    ):
        super().__init__()
        self.task = get_task(task)
        if obs_type not in OBS_TYPES:
            raise ValueError(f"Unknown obs_type {obs_type!r}; expected one of {OBS_TYPES}")
        if isinstance(cameras, str):
            cameras = (cameras,)
        cameras = tuple(cameras)
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown or not cameras:
            raise ValueError(f"Unknown camera(s) {unknown or cameras!r}; expected a non-empty subset of {CAMERAS}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"Unknown render_mode {render_mode!r}; expected 'rgb_array' or None")
        if out_of_range not in OUT_OF_RANGE_MODES:
            raise ValueError(f"Unknown out_of_range {out_of_range!r}; expected one of {OUT_OF_RANGE_MODES}")
        self.obs_type = obs_type
        self.cameras = cameras
        self.render_mode = render_mode
        self.out_of_range = out_of_range
        self.effort = bool(effort)
        self.observation_height, self.observation_width = int(observation_height), int(observation_width)

        self.model = load_model(self.task.mjcf)
        self.data = mujoco.MjData(self.model)
        self.n_substeps = int(round(CONTROL_DT / self.model.opt.timestep))
        self._renderer = SceneRenderer(
            self.model,
            self.observation_height,
            self.observation_width,
            RenderSettings(shadows=shadows, reflections=reflections, multisampling=multisampling, mesh_cell=mesh_cell),
        )
        self._step_count = 0

        self.action_space = self._make_action_space()
        self.observation_space = self._make_observation_space()

    # ----------------------------------------------------------------------------------------------- spaces
    def _make_action_space(self) -> spaces.Box:
        # The real limits: arm joints from the position actuators' ctrlrange, grippers from the finger actuators'.
        low, high = action_limits(self.model)
        return spaces.Box(low=low.astype(np.float32), high=high.astype(np.float32), dtype=np.float32)

    def _make_observation_space(self) -> spaces.Dict:
        vec = spaces.Box(-np.inf, np.inf, shape=(ACTION_DIM,), dtype=np.float64)
        image = spaces.Box(0, 255, shape=(self.observation_height, self.observation_width, 3), dtype=np.uint8)
        pixels = spaces.Dict(dict.fromkeys(self.cameras, image))
        effort = {"agent_effort": vec} if self.effort else {}
        if self.obs_type == "state":
            env_state = spaces.Box(-np.inf, np.inf, shape=(self.task.env_state_dim,), dtype=np.float64)
            return spaces.Dict({"agent_pos": vec, "agent_vel": vec, "environment_state": env_state, **effort})
        if self.obs_type == "pixels":
            return pixels
        return spaces.Dict({"pixels": pixels, "agent_pos": vec, **effort})

    # ------------------------------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset arms to the start pose and place the objects.

        With `seed`, objects go exactly where gym-aloha's `reset(seed=seed)` puts them (its `RandomState(seed)`
        draws); without, they are drawn from this env's own generator (seeded by the last `seed`).
        `options={"environment_state": array}` places them explicitly ((7,) cube pose or (14,) peg + socket).
        """
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - _RESET_OPTIONS
        if unknown:
            raise ValueError(f"Unknown reset option(s) {sorted(unknown)}; accepted: {sorted(_RESET_OPTIONS)}")
        if "environment_state" in options:
            env_state = self._validate_env_state(options["environment_state"])
        elif seed is not None:
            env_state = self.task.behaviour.sample_env_state(np.random.RandomState(seed))
        else:
            env_state = self.task.behaviour.sample_env_state(self.np_random)

        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:N_ARM_QPOS] = START_ARM_POSE
        self.data.ctrl[:] = START_ARM_POSE
        self.data.qpos[N_ARM_QPOS:] = env_state
        mujoco.mj_forward(self.model, self.data)
        self._step_count = 0
        return self._observation(), self._info()

    def step(self, action):
        # The gripper mapping runs in the action's own precision, as gym-aloha's does (a float32 action gives
        # float32 finger targets there): with float64 arithmetic here, contacts would amplify the 1e-9 difference.
        dtype = np.float32 if np.asarray(action).dtype == np.float32 else np.float64
        action = self._validate_action(action)
        self.data.ctrl[:] = action_to_ctrl(action.astype(dtype))
        # dm_control's legacy stepping (what gym-aloha runs): the data is kept "step1-fresh" (positions,
        # contacts and velocities up to date for the current qpos), so the first substep only needs mj_step2 and
        # a final mj_step1 refreshes contacts/sites for the reward and the observation.
        mujoco.mj_step2(self.model, self.data)
        if self.n_substeps > 1:
            mujoco.mj_step(self.model, self.data, self.n_substeps - 1)
        mujoco.mj_step1(self.model, self.data)
        self._check_physics()
        self._step_count += 1
        info = self._info()
        reward = float(info["reward_stage"])
        terminated = bool(info["is_success"])
        return self._observation(), reward, terminated, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._renderer.render(self.data, self.cameras[0])

    def close(self):
        self._renderer.close()

    # -------------------------------------------------------------------------------------- state snapshots
    def get_state(self) -> SimState:
        """A complete snapshot of the simulation (see `SimState`)."""
        physics = np.empty(mujoco.mj_stateSize(self.model, STATE_SPEC))
        mujoco.mj_getState(self.model, self.data, physics, STATE_SPEC)
        return SimState(self.task.name, self._step_count, self.data.qpos, self.data.qvel, physics)

    def set_state(self, state: SimState) -> dict:
        """Restore a snapshot from `get_state()`; returns the observation of that state."""
        if not isinstance(state, SimState):
            raise TypeError(f"set_state expects a SimState from get_state(), got {type(state).__name__}")
        if state.task != self.task.name:
            raise ValueError(f"State is of task {state.task!r}, this env is {self.task.name!r}")
        expected = mujoco.mj_stateSize(self.model, STATE_SPEC)
        if state.physics.shape != (expected,):
            raise ValueError(f"State physics vector has shape {state.physics.shape}, expected ({expected},)")
        mujoco.mj_setState(self.model, self.data, state.physics, STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        self._step_count = state.step
        return self._observation()

    # ------------------------------------------------------------------------------------------ internals
    def _validate_action(self, action) -> np.ndarray:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"Action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            bad = np.flatnonzero(~np.isfinite(action)).tolist()
            raise ValueError(f"Action has non-finite values at indices {bad}: {action[bad]}")
        low, high = self.action_space.low, self.action_space.high
        outside = (action < low) | (action > high)
        if outside.any():
            if self.out_of_range == "error":
                idx = np.flatnonzero(outside).tolist()
                raise ValueError(
                    f"Action out of range at indices {idx}: {action[idx]} not within [{low[idx]}, {high[idx]}]"
                )
            action = np.clip(action, low, high)
        return action

    def _validate_env_state(self, value) -> np.ndarray:
        value = np.asarray(value, dtype=np.float64)
        dim = self.task.env_state_dim
        if value.shape != (dim,) or not np.all(np.isfinite(value)):
            raise ValueError(
                f"environment_state for {self.task.name!r} must be {dim} finite values (7 per object: "
                f"x, y, z, qw, qx, qy, qz), got shape {value.shape}: {value}"
            )
        value = value.copy()
        for i in range(0, dim, 7):
            norm = np.linalg.norm(value[i + 3 : i + 7])
            if norm < 1e-9:
                raise ValueError(f"environment_state quaternion at [{i + 3}:{i + 7}] is zero")
            value[i + 3 : i + 7] /= norm
        return value

    def _check_physics(self) -> None:
        # MuJoCo resets the data and sets a warning on NaN/instability instead of raising: never let that pass.
        if self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0:
            raise SimulationUnstableError(
                f"MuJoCo simulation became unstable (bad qacc) at step {self._step_count} of {self.task.name!r}"
            )

    def _info(self) -> dict:
        stage = self.task.behaviour.reward_stage(self.model, self.data)
        return {"is_success": stage == MAX_REWARD_STAGE, "reward_stage": stage}

    def _agent_pos(self) -> np.ndarray:
        return agent_vector(self.data.qpos, normalize_gripper_position)

    def _pixels(self) -> dict[str, np.ndarray]:
        return {cam: self._renderer.render(self.data, cam) for cam in self.cameras}

    def _observation(self) -> dict:
        effort = {"agent_effort": agent_vector(self.data.actuator_force, float)} if self.effort else {}
        if self.obs_type == "state":
            return {
                "agent_pos": self._agent_pos(),
                "agent_vel": agent_vector(self.data.qvel, normalize_gripper_velocity),
                "environment_state": self.data.qpos[N_ARM_QPOS:].copy(),
                **effort,
            }
        if self.obs_type == "pixels":
            return self._pixels()
        return {"pixels": self._pixels(), "agent_pos": self._agent_pos(), **effort}
