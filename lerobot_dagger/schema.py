"""The per-frame schema of lerobot-dagger datasets: LeRobot feature specs, enums and pure observation mapping.

Every DAgger dataset holds, per frame (besides LeRobot's default `timestamp`, `frame_index`, ... columns):

| key                    | dtype   | shape  | meaning                                                              |
|------------------------|---------|--------|----------------------------------------------------------------------|
| observation.state      | float32 | (14,)  | joint state (`agent_pos`)                                            |
| observation.velocity   | float32 | (14,)  | joint velocity (`agent_vel`), only if recorded                       |
| observation.effort     | float32 | (14,)  | actuator forces (`agent_effort`, N·m / N), only if recorded          |
| observation.environment_state | float32 | (7,)/(14,) | object poses, only if recorded                            |
| observation.images.<c> | video   | (H,W,3)| camera `c`, only if recorded                                         |
| action                 | float32 | (14,)  | the training label: expert/human action where given, else executed  |
|                        |         |        | (`cr_dagger`: the learner's action + the expert's bounded push)      |
| intervention           | bool    | (1,)   | True where the expert/human was in control (LeRobot's own name/spec) |
|                        |         |        | or pushed the learner's action (`cr_dagger`)                         |
| control_source         | int64   | (1,)   | `ControlSource` of the executed action                               |
| expert_labeled         | bool    | (1,)   | `action` is an expert label (also when the policy acted, β-DAgger)   |
| policy_action          | float32 | (14,)  | what the learner proposed (NaN where no learner ran, e.g. demos)     |
| expert_action          | float32 | (14,)  | what the expert said (NaN where the expert was not asked)            |
| executed_action        | float32 | (14,)  | what was sent to the robot                                           |
| gate_score             | float32 | (1,)   | the strategy's gate signal (NaN if the strategy has none)            |
| segment                | int64   | (1,)   | `Segment` (none / recovery / correction)                             |
| dagger_round           | int64   | (1,)   | round index (0 = initial demonstrations), constant per episode       |

The custom keys deliberately avoid the `observation.*` / `action*` prefixes: LeRobot classifies features by
prefix, and these must never become policy inputs or outputs.
"""

from __future__ import annotations

import functools
from enum import IntEnum

import numpy as np
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

OBS_VELOCITY = "observation.velocity"
OBS_EFFORT = "observation.effort"

INTERVENTION = "intervention"  # exactly as lerobot-rollout --strategy.type=dagger writes it
CONTROL_SOURCE = "control_source"
EXPERT_LABELED = "expert_labeled"
POLICY_ACTION = "policy_action"
EXPERT_ACTION = "expert_action"
EXECUTED_ACTION = "executed_action"
GATE_SCORE = "gate_score"
SEGMENT = "segment"
DAGGER_ROUND = "dagger_round"
#: LeRobot's per-frame end-of-episode flag of its sim datasets (True on an episode's last frame); the recorder fills
#: it where a dataset has it.
NEXT_DONE = "next.done"
#: Per-frame columns the recorder fills per episode at `save_episode` (a frame may leave them out).
SAVE_FILLED = (DAGGER_ROUND, NEXT_DONE)

ACTION_DIM = 14
#: Names of the 14 action / joint-state dimensions (left arm then right arm), as gym-aloha's.
MOTOR_NAMES = [
    f"{arm}_{joint}"
    for arm in ("left", "right")
    for joint in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
]
#: Indices of the 12 arm joints in a (14,) action / state (everything but the two grippers, 6 and 13).
ARM_JOINT_DIMS = [i for i, name in enumerate(MOTOR_NAMES) if not name.endswith("_gripper")]
GRIPPER_DIMS = tuple(i for i, name in enumerate(MOTOR_NAMES) if name.endswith("_gripper"))
#: The (14,) action's parts by arm: each arm's six joints and its gripper.
ACTION_GROUPS = {"left joints": slice(0, 6), "left gripper": slice(6, 7), "right joints": slice(7, 13),
                 "right gripper": slice(13, 14)}


class ControlSource(IntEnum):
    """Who produced the executed action of a frame."""

    POLICY = 0
    EXPERT = 1
    HUMAN = 2
    #: The expert acted because a β-mixing coin flip chose it (β-DAgger), not because it intervened.
    BETA_EXPERT = 3
    #: Recorded by another tool (a stock LeRobot dataset the plugin adopted, `adoption`): who acted is not known.
    DATASET = 4
    #: The learner's action with the expert's bounded push added (`cr_dagger`): the learner stays in control.
    CORRECTED = 5


class Segment(IntEnum):
    """Where a frame lies relative to an intervention, where the strategy knows it."""

    NONE = 0
    #: The expert has taken over and is bringing the state back on track.
    RECOVERY = 1
    #: The expert is correcting the policy's behaviour (e.g. residual / compliant corrections).
    CORRECTION = 2


def _vector(dim: int, names: list[str] | None = None) -> dict:
    return {"dtype": "float32", "shape": (dim,), "names": names}


def _flag(dtype: str) -> dict:
    return {"dtype": dtype, "shape": (1,), "names": None}


def dagger_features() -> dict[str, dict]:
    """LeRobot feature specs of the DAgger provenance columns (action included)."""
    return {
        ACTION: _vector(ACTION_DIM, list(MOTOR_NAMES)),
        INTERVENTION: _flag("bool"),
        CONTROL_SOURCE: _flag("int64"),
        EXPERT_LABELED: _flag("bool"),
        POLICY_ACTION: _vector(ACTION_DIM, list(MOTOR_NAMES)),
        EXPERT_ACTION: _vector(ACTION_DIM, list(MOTOR_NAMES)),
        EXECUTED_ACTION: _vector(ACTION_DIM, list(MOTOR_NAMES)),
        GATE_SCORE: _flag("float32"),
        SEGMENT: _flag("int64"),
        DAGGER_ROUND: _flag("int64"),
    }


DAGGER_KEYS = tuple(k for k in dagger_features() if k != ACTION)


def observation_features(
    env_state_dim: int | None,
    cameras: dict[str, tuple[int, int]] | None = None,
    *,
    velocity: bool = False,
    effort: bool = False,
    use_videos: bool = True,
) -> dict[str, dict]:
    """LeRobot feature specs of the recorded observations.

    Args:
        env_state_dim: size of `observation.environment_state` (7 cube, 14 peg + socket); None to not record it.
        cameras: camera name → (height, width) of recorded images.
        velocity: also record `observation.velocity`.
        effort: also record `observation.effort` (the env's `agent_effort`).
        use_videos: store images as video (True) or as PNG images inside the parquet files (False).
    """
    features = {OBS_STATE: _vector(ACTION_DIM, list(MOTOR_NAMES))}
    if velocity:
        features[OBS_VELOCITY] = _vector(ACTION_DIM, list(MOTOR_NAMES))
    if effort:
        features[OBS_EFFORT] = _vector(ACTION_DIM, list(MOTOR_NAMES))
    if env_state_dim:
        features[OBS_ENV_STATE] = _vector(env_state_dim)
    for cam, (h, w) in (cameras or {}).items():
        features[f"{OBS_IMAGES}.{cam}"] = {
            "dtype": "video" if use_videos else "image",
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
    return features


_OBS_SOURCES = {OBS_STATE: "agent_pos", OBS_VELOCITY: "agent_vel", OBS_EFFORT: "agent_effort",
                OBS_ENV_STATE: "environment_state"}


@functools.lru_cache(maxsize=64)
def _frame_plan(keys: tuple[str, ...]) -> tuple[tuple[str, str, bool], ...]:
    """(feature key, observation key or camera, is_image) for the observation features among `keys`."""
    plan = []
    for key in keys:
        if key in _OBS_SOURCES:
            plan.append((key, _OBS_SOURCES[key], False))
        elif key.startswith(f"{OBS_IMAGES}."):
            plan.append((key, key[len(OBS_IMAGES) + 1 :], True))
    return tuple(plan)


def observation_to_frame(obs: dict, features: dict[str, dict]) -> dict[str, np.ndarray]:
    """Map one env observation (gym-aloha keys) to the LeRobot frame keys present in `features`.

    `observation.state` ← `agent_pos`, `observation.velocity` ← `agent_vel`, `observation.effort` ←
    `agent_effort`, `observation.environment_state` ←
    `environment_state` (float32), `observation.images.<cam>` ← `pixels[<cam>]` (or `<cam>` for obs_type="pixels";
    uint8 (H, W, 3)). Pure: returns new arrays, never views of `obs`. Keys of `obs` not in `features` are ignored;
    a feature missing from `obs` raises KeyError naming it.
    """
    frame = {}
    for key, source, is_image in _frame_plan(tuple(features)):
        if is_image:
            pixels = obs.get("pixels", obs)
            if source not in pixels:
                cams = sorted(k for k, v in pixels.items() if getattr(v, "ndim", 0) == 3)
                raise KeyError(f"Observation has no camera {source!r} for feature {key!r} (cameras: {cams})")
            frame[key] = np.array(pixels[source], dtype=np.uint8)
        else:
            if source not in obs:
                raise KeyError(f"Observation has no {source!r} for feature {key!r} (keys: {sorted(obs)})")
            frame[key] = np.array(obs[source], dtype=np.float32)  # np.array copies
    return frame
