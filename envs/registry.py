"""The task registry: every per-task fact of the ALOHA scenes, in one table.

Each task is one `TaskSpec` in `TASKS`: its Gymnasium id, its LeRobot `--env.task` value, its MJCF file, its
object-state size, its dataset instruction, its behaviour (initial-state sampling and reward stages) and its
scripted expert. The Gymnasium registration, the LeRobot `EnvConfig`, the env and the experts all read it here.

Importing this module registers the Gymnasium ids (cheap: no model is compiled until an env is made).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from dataclasses import dataclass

import gymnasium as gym

from lerobot_dagger.envs.aloha.experts import Expert, InsertionExpert, TransferCubeExpert
from lerobot_dagger.envs.aloha.tasks import AlohaTask, InsertionTask, TransferCubeTask

#: Control steps per episode (8 s at 50 Hz), as LeRobot's aloha config.
EPISODE_LENGTH = 400
#: Entry point of every registered Gymnasium id (its `task` kwarg is the `TaskSpec.name`).
GYM_ENTRY_POINT = "lerobot_dagger.envs.aloha.env:AlohaEnv"


@dataclass(frozen=True)
class TaskSpec:
    """One ALOHA task.

    Attributes:
        name: task name, as `make_env` / `make_expert` / the CLI take it ('transfer_cube').
        lerobot_task: its `--env.task` value of LeRobot's `--env.type=aloha_dagger` ('TransferCube-v0').
        mjcf: gym-aloha's MJCF file of the scene (joint-position control variant).
        env_state_dim: size of `environment_state`, the object part of qpos (7 per free object).
        instruction: short instruction, stored as the LeRobot dataset task string.
        behaviour: initial-state sampling and contact-based reward stages (`tasks.AlohaTask`).
        expert: the closed-loop scripted expert class (`make_expert` builds it).
    """

    name: str
    lerobot_task: str
    mjcf: str
    env_state_dim: int
    instruction: str
    behaviour: AlohaTask
    expert: type[Expert]

    @property
    def gym_id(self) -> str:
        """Its registered Gymnasium id ('lerobot_dagger/TransferCube-v0'): the LeRobot task under this package."""
        return f"lerobot_dagger/{self.lerobot_task}"


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            name="transfer_cube",
            lerobot_task="TransferCube-v0",
            mjcf="bimanual_viperx_transfer_cube.xml",
            env_state_dim=7,
            instruction="Transfer the cube from the right gripper to the left",
            behaviour=TransferCubeTask(),
            expert=TransferCubeExpert,
        ),
        TaskSpec(
            name="insertion",
            lerobot_task="Insertion-v0",
            mjcf="bimanual_viperx_insertion.xml",
            env_state_dim=14,
            instruction="Insert the peg into the socket",
            behaviour=InsertionTask(),
            expert=InsertionExpert,
        ),
    )
}


def _unknown(what: str, value, choices: Iterable[str]) -> ValueError:
    """The error for a name that is not one of `choices`: the value, the choices and the closest one."""
    choices = sorted(choices)
    hint = difflib.get_close_matches(value, choices, n=1) if isinstance(value, str) else []
    extra = f" Did you mean {hint[0]!r}?" if hint else ""
    return ValueError(f"Unknown {what} {value!r}; expected one of {choices}.{extra}")


def get_task(name: str) -> TaskSpec:
    """The `TaskSpec` of task `name` ('transfer_cube', 'insertion')."""
    if name not in TASKS:
        raise _unknown("task", name, TASKS)
    return TASKS[name]


def task_for_lerobot(lerobot_task: str) -> TaskSpec:
    """The `TaskSpec` whose `lerobot_task` (LeRobot's `--env.task` value) is `lerobot_task`."""
    by_lerobot_task = {spec.lerobot_task: spec for spec in TASKS.values()}
    if lerobot_task not in by_lerobot_task:
        raise _unknown("--env.task", lerobot_task, by_lerobot_task)
    return by_lerobot_task[lerobot_task]


def make_env(task: str, obs_type: str = "state", *, max_episode_steps: int = EPISODE_LENGTH, **options) -> gym.Env:
    """Make the scene of task `task` ('transfer_cube' / 'insertion'), wrapped in a `TimeLimit`.

    `options` go to `AlohaEnv` (cameras, observation_height/width, out_of_range, shadows, ...).
    """
    return gym.make(get_task(task).gym_id, obs_type=obs_type, max_episode_steps=max_episode_steps, **options)


def make_expert(
    task: str, *, noise_std: float = 0.0, delay_steps: int = 0, skill: float = 1.0, seed: int | None = None,
    break_friction: bool = False, grasp_hysteresis: bool = False,
) -> Expert:
    """The closed-loop scripted expert of task `task` ('transfer_cube' / 'insertion'); see `Expert` for the options."""
    spec = get_task(task)
    return spec.expert(spec, noise_std=noise_std, delay_steps=delay_steps, skill=skill, seed=seed,
                       break_friction=break_friction, grasp_hysteresis=grasp_hysteresis)


def _register_gym_ids() -> None:
    for spec in TASKS.values():
        if spec.gym_id not in gym.registry:
            gym.register(
                id=spec.gym_id,
                entry_point=GYM_ENTRY_POINT,
                max_episode_steps=EPISODE_LENGTH,
                kwargs={"task": spec.name},
            )


_register_gym_ids()
