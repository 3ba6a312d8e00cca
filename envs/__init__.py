"""Simulated scenes of lerobot-dagger, installed as `lerobot_dagger.envs`.

The tasks and everything that varies by task are in `registry.TASKS` (one `TaskSpec` per task). Importing this
package registers each task's Gymnasium id (`TaskSpec.gym_id`, e.g. `lerobot_dagger/TransferCube-v0`; cheap: no
model is compiled until an env is made) and LeRobot's `EnvConfig` type `aloha_dagger` (so
`--env.type=aloha_dagger --env.discover_packages_path=lerobot_dagger.envs` works with `lerobot-eval` /
`lerobot-train`).
"""

from __future__ import annotations

from lerobot_dagger.envs.aloha.scene import CAMERAS
from lerobot_dagger.envs.lerobot_env import AlohaDaggerEnvConfig, observation_settings
from lerobot_dagger.envs.registry import EPISODE_LENGTH, TASKS, TaskSpec, get_task, make_env, make_expert

__all__ = [
    "AlohaDaggerEnvConfig",
    "CAMERAS",
    "EPISODE_LENGTH",
    "TASKS",
    "TaskSpec",
    "get_task",
    "make_env",
    "make_expert",
    "observation_settings",
]
