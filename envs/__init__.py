"""Simulated scenes of lerobot-dagger, installed as `lerobot_dagger.envs`.

Importing this package registers the Gymnasium ids `lerobot_dagger/TransferCube-v0` and
`lerobot_dagger/Insertion-v0` (cheap: no model is compiled until an env is made) and LeRobot's `EnvConfig`
type `aloha_dagger` (so `--env.type=aloha_dagger --env.discover_packages_path=lerobot_dagger.envs` works with
`lerobot-eval` / `lerobot-train`).
"""

from __future__ import annotations

import difflib

import gymnasium as gym

from lerobot_dagger.envs.lerobot_env import AlohaDaggerEnvConfig

__all__ = ["AlohaDaggerEnvConfig", "EPISODE_LENGTH", "GYM_IDS", "make_env"]

#: Control steps per episode (8 s at 50 Hz), as LeRobot's aloha config.
EPISODE_LENGTH = 400
#: Task name → registered Gymnasium id.
GYM_IDS = {"transfer_cube": "lerobot_dagger/TransferCube-v0", "insertion": "lerobot_dagger/Insertion-v0"}

for _task, _gym_id in GYM_IDS.items():
    if _gym_id not in gym.registry:
        gym.register(
            id=_gym_id,
            entry_point="lerobot_dagger.envs.aloha.env:AlohaEnv",
            max_episode_steps=EPISODE_LENGTH,
            kwargs={"task": _task},
        )


def make_env(task: str, obs_type: str = "state", *, max_episode_steps: int = EPISODE_LENGTH, **options) -> gym.Env:
    """Make a scene by task name ('transfer_cube' / 'insertion'), wrapped in a `TimeLimit`.

    `options` go to `AlohaEnv` (cameras, observation_height/width, out_of_range, shadows, ...).
    """
    if task not in GYM_IDS:
        hint = difflib.get_close_matches(task, GYM_IDS, n=1)
        raise ValueError(
            f"Unknown task {task!r}; expected one of {sorted(GYM_IDS)}" + (f". Did you mean {hint[0]!r}?" if hint else "")
        )
    return gym.make(GYM_IDS[task], obs_type=obs_type, max_episode_steps=max_episode_steps, **options)
